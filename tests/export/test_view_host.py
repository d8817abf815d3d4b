"""A --host this machine cannot listen on is refused with one line before the scene is read: viser takes every
failure to listen for a port in use and tries the next port without end, so a mistyped or foreign --host left
`endo3r view` starting forever, printing nothing."""

from __future__ import annotations

import socket

import pytest

import endo3r.export.view as view
from endo3r.export.view import check_host

FOREIGN = "192.0.2.1"  # TEST-NET-1 (RFC 5737): never an address of a real machine; a number, so no DNS is asked
# (bind fails with EADDRNOTAVAIL at once). The name cases mock the resolver: CI has no network, and a slow resolver
# would stall a real lookup of a name.


_GETADDRINFO = socket.getaddrinfo


def _resolver(monkeypatch, answer):
    """`socket.getaddrinfo` answering every name with `answer` (a list of addresses, or an error to raise)."""

    def getaddrinfo(host, port, *args, **kwargs):
        if isinstance(answer, BaseException):
            raise answer
        return [r for a in answer for r in _GETADDRINFO(a, port, *args, **kwargs)]  # numbers: answered without a lookup

    monkeypatch.setattr(socket, "getaddrinfo", getaddrinfo)


def test_an_address_of_another_machine_is_refused():
    with pytest.raises(ValueError, match=rf"^--host {FOREIGN}: this machine cannot listen on it \("):
        check_host(FOREIGN)


def test_an_unknown_name_is_refused(monkeypatch):
    _resolver(monkeypatch, socket.gaierror(socket.EAI_NONAME, "Name or service not known"))
    with pytest.raises(ValueError, match=r"^--host no-such-host\.invalid: no such address or name \("):
        check_host("no-such-host.invalid")


def test_a_name_of_another_machine_is_refused_and_one_of_this_machine_passes(monkeypatch):
    _resolver(monkeypatch, [FOREIGN])
    with pytest.raises(ValueError, match=r"^--host scope-cart\.lan: this machine cannot listen on it \("):
        check_host("scope-cart.lan")
    _resolver(monkeypatch, [FOREIGN, "127.0.0.1"])  # any one address it can listen on will do
    check_host("scope-cart.lan")


def test_this_machines_own_addresses_pass():
    check_host("127.0.0.1")
    check_host("0.0.0.0")


def test_the_viewer_refuses_it_with_one_line_and_status_2_before_reading_the_folder(tmp_path, capsys):
    pytest.importorskip("viser")
    with pytest.raises(SystemExit) as caught:
        view.main([str(tmp_path / "no_such_run"), "--host", FOREIGN])  # the host is named, not the missing folder
    assert caught.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"python -m endo3r.export.view: error: --host {FOREIGN}: this machine cannot listen on it")
    assert err.count("\n") == 1
