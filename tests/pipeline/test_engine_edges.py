"""Edge branches of the stage engine: spec and registry mistakes, stage graph errors, source files that cannot be
keyed, unit functions returning the wrong thing, file locks refused, command-line mistakes and Ctrl-C, and the
provenance record's git and file handling."""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import re
import subprocess
import sys
import types
from dataclasses import dataclass
from pathlib import Path

import engine_toy
import pytest

import endo3r.provenance as prov
import pipeline.cli as cli
from pipeline.code import code_hashes, module_source
from pipeline.graph import parse_stage_list, select, stage_order
from pipeline.history import history_path
from pipeline.stage import StageSpec, load_registry
from pipeline.store import folder_lock
from pipeline.units import UnitTask, execute_unit, failed_path, record_path


@dataclass
class P:
    """Empty params."""


def _noop(ctx) -> dict:
    return {}


def spec(name: str, inputs=("raw",), **kw) -> StageSpec:
    return StageSpec(name=name, version=1, inputs=inputs, Params=P, run_unit=_noop, **kw)


# ---------------------------------------------------------------- StageSpec / registry


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"name": "Bad-Name"}, r"StageSpec 'Bad-Name': name must be lower_snake_case"),
        ({"name": "raw"}, r"name must be lower_snake_case and not 'raw'"),
        ({"version": -1}, r"version must be an int >= 0, got -1"),
        ({"version": True}, r"version must be an int >= 0, got True"),
        ({"inputs": "raw"}, r"inputs must be a tuple of names, got 'raw'"),
        ({"inputs": ()}, r"inputs is empty"),
        ({"optional_inputs": "count"}, r"optional_inputs must be a tuple of stage names, got 'count'"),
        ({"optional_inputs": ("raw",)}, r"optional_inputs must be stages not already in inputs"),
        ({"inputs": ("count",), "optional_inputs": ("count",)}, r"optional_inputs must be stages not already"),
        ({"inputs": ("s",)}, r"a stage cannot be its own input"),
        ({"Params": dict}, r"Params must be a dataclass type, got <class 'dict'>"),
        ({"Runtime": P()}, r"Runtime must be a dataclass type"),
        ({"run_unit": "run"}, r"run_unit must be callable"),
        ({"hashed_files": ["w.pt"]}, r"hashed_files must be callable or None"),
        ({"code": "pkg.backend"}, r"code must be a tuple of dotted module names"),
        ({"code": ("pkg..backend",)}, r"code must be a tuple of dotted module names"),
    ],
)
def test_stage_spec_refuses_each_mistake_naming_the_field(kw, match):
    args = {"name": "s", "version": 1, "inputs": ("raw",), "Params": P, "run_unit": _noop, **kw}
    with pytest.raises(ValueError, match=match):
        StageSpec(**args)


def test_stage_spec_lists_become_tuples():
    s = spec("s", inputs=["raw"], optional_inputs=["count"], code=["json"])
    assert (s.inputs, s.optional_inputs, s.code) == (("raw",), ("count",), ("json",))
    assert s.code_modules == (__name__, "json")


def test_load_registry_errors_name_the_module_and_what_it_lacks():
    with pytest.raises(ValueError, match=r"config key 'registry': cannot import module 'no_such_registry_xyz'"):
        load_registry("no_such_registry_xyz")
    with pytest.raises(ValueError, match=r"registry 'json' must define STAGES: dict\[str, StageSpec\] and make_source"):
        load_registry("json")
    bad = types.SimpleNamespace(__name__="myreg", STAGES={"other": spec("count")}, make_source=lambda d, c: None)
    with pytest.raises(ValueError, match=r"registry 'myreg': STAGES\['other'\] must be a StageSpec named 'other'"):
        load_registry(bad)
    reg = load_registry("engine_toy")
    assert reg.name == "engine_toy" and reg.STAGES is engine_toy.STAGES
    assert load_registry(reg) is reg


# ---------------------------------------------------------------- stage graph


def test_stage_order_errors():
    specs = {"a": spec("a"), "b": spec("b", inputs=("a",))}
    where = r"configs/datasets/ds\.yaml: stages: "
    with pytest.raises(ValueError, match=where + r"unknown stage 'c'; valid stages: \['a', 'b'\]"):
        stage_order("ds", ["a", "c"], specs)
    with pytest.raises(ValueError, match=where + r"stage 'a' is listed twice"):
        stage_order("ds", ["a", "b", "a"], specs)
    with pytest.raises(ValueError, match=where + r"stage 'b' reads 'a', which is not in this dataset's stages \['b'\]"):
        stage_order("ds", ["b"], specs)
    assert stage_order("ds", ["b", "a"], specs) == ["a", "b"]


def test_stage_order_detects_a_cycle_through_an_optional_input():
    specs = {"a": spec("a", optional_inputs=("b",)), "b": spec("b", inputs=("a",)), "c": spec("c")}
    with pytest.raises(ValueError, match=r"the inputs of \['a', 'b'\] form a cycle"):
        stage_order("ds", ["c", "a", "b"], specs)
    # without b in the list the optional input is simply absent
    assert stage_order("ds", ["a", "c"], specs) == ["a", "c"]


def test_duplicate_stage_in_a_dataset_config_fails_at_compose(tmp_path):
    raw = engine_toy.write_raw(tmp_path / "raw", n_units=1)
    cfg = engine_toy.write_configs(tmp_path / "cfg", raw, tmp_path / "cache", stages=("count", "count"))
    with pytest.raises(ValueError, match=r"alpha\.yaml: stages: stage 'count' is listed twice"):
        cli.compose(cfg, [])


def test_select_from_only_force():
    specs = {"a": spec("a"), "b": spec("b", inputs=("a",)), "c": spec("c"), "d": spec("d", inputs=("b", "c"))}
    order = ["a", "c", "b", "d"]
    assert select(order, specs, from_="a") == (["a", "b", "d"], {"a", "b", "d"})
    assert select(order, specs, from_="c") == (["c", "d"], {"c", "d"})
    assert select(order, specs, from_="a", only=["b", "c"]) == (["b"], {"b"})
    assert select(order, specs, from_="x") == ([], set())  # a stage this dataset does not have
    assert select(order, specs, only=["d"], force=True) == (["d"], {"d"})
    assert select(order, specs) == (order, set())


def test_parse_stage_list():
    specs = {"a": spec("a"), "b": spec("b")}
    assert parse_stage_list(None, specs, "--only") is None
    assert parse_stage_list(" a , b,", specs, "--only") == ["a", "b"]
    with pytest.raises(ValueError, match=r"--only: empty stage list"):
        parse_stage_list(" , ", specs, "--only")
    with pytest.raises(ValueError, match=r"--from: unknown stage 'z'; valid stages: \['a', 'b'\]"):
        parse_stage_list("z", specs, "--from")


# ---------------------------------------------------------------- strict_code source files


def test_module_without_spec_is_found_by_its_file(tmp_path, monkeypatch):
    src = tmp_path / "nospec_mod.py"
    src.write_text("X = 1\n")
    mod = types.ModuleType("edge_nospec_mod")
    mod.__spec__ = None  # as for a script run as __main__
    mod.__file__ = str(src)
    monkeypatch.setitem(sys.modules, "edge_nospec_mod", mod)
    assert module_source("edge_nospec_mod", "s") == str(src)
    s = spec("s", code=("edge_nospec_mod",))
    assert code_hashes(s)["edge_nospec_mod"] == hashlib.sha256(src.read_bytes()).hexdigest()

    bare = types.ModuleType("edge_bare_mod")
    bare.__spec__ = None
    monkeypatch.setitem(sys.modules, "edge_bare_mod", bare)
    with pytest.raises(ValueError, match=r"stage 's': code module 'edge_bare_mod' has neither a module spec nor"):
        module_source("edge_bare_mod", "s")


def test_compiled_extension_and_vanished_source_are_refused(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match=r"code module '_ctypes': .*\.so is not a Python source file"):
        module_source("_ctypes", "s")
    src = tmp_path / "edge_gone_mod.py"
    src.write_text("X = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    __import__("edge_gone_mod")
    try:
        src.unlink()  # imported, then deleted: its spec still names the file
        with pytest.raises(ValueError, match=r"its source file .*edge_gone_mod\.py does not exist"):
            module_source("edge_gone_mod", "s")
    finally:
        sys.modules.pop("edge_gone_mod", None)


# ---------------------------------------------------------------- one unit


def _task(tmp_path, run_unit, **kw) -> UnitTask:
    s = StageSpec(name="s", version=1, inputs=("raw",), Params=P, run_unit=run_unit)
    src = engine_toy.FolderSource(str(engine_toy.write_raw(tmp_path / "raw", n_units=1)))
    args = dict(spec=s, dataset="d", unit="u0", params=P(), runtime=None, partial=tmp_path / "p.partial")
    return UnitTask(**{**args, "source": src, "upstream": {}, **kw})


def test_unit_returning_none_records_an_empty_info(tmp_path):
    def run(ctx):
        assert ctx.inputs["raw"] == [0, 1]
        (ctx.out_dir / "x.txt").write_text("x")

    res = execute_unit(_task(tmp_path, run))
    assert res.error is None and res.record.info == {}
    assert [(f.path, f.bytes, f.sha256) for f in res.record.files] == [("x.txt", 1, hashlib.sha256(b"x").hexdigest())]
    assert json.loads(record_path(tmp_path / "p.partial", "u0").read_text())["info"] == {}


@pytest.mark.parametrize(
    "ret, match",
    [
        ([1, 2], r"^TypeError: run_unit of stage 's' must return a dict, got list$"),
        ({"v": float("nan")}, r"^ValueError: run_unit of stage 's' returned info that is not plain JSON: "),
        ({"v": {1, 2}}, r"^ValueError: run_unit of stage 's' returned info that is not plain JSON: "),
    ],
)
def test_unit_returning_a_bad_info_fails_that_unit_only(tmp_path, ret, match):
    res = execute_unit(_task(tmp_path, lambda ctx: ret))
    assert res.record is None
    assert res.error is not None and re.match(match, res.error)
    report = json.loads(failed_path(tmp_path / "p.partial", "u0").read_text())
    assert report["error"] == res.error and "Traceback" in report["traceback"]
    assert not record_path(tmp_path / "p.partial", "u0").exists()


def test_spec_sent_by_reference_is_looked_up_in_the_registry(tmp_path):
    t = _task(tmp_path, _noop, spec=None, spec_ref=("engine_toy", "count"))
    assert t.resolve_spec() is engine_toy.STAGES["count"]
    gone = _task(tmp_path, _noop, spec=None, spec_ref=("engine_toy", "renamed"))
    with pytest.raises(ValueError, match=r"registry 'engine_toy' has no stage 'renamed' \(its stages: \['count', "):
        gone.resolve_spec()
    res = execute_unit(gone)
    assert res.error.startswith("ValueError: registry 'engine_toy' has no stage 'renamed'")


# ---------------------------------------------------------------- file locks


def test_folder_lock_without_filesystem_support_warns_and_runs(tmp_path, monkeypatch, caplog):
    def refuse(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr("pipeline.store.fcntl.flock", refuse)
    ran = []
    with caplog.at_level(logging.WARNING, logger="pipeline.store"), folder_lock(tmp_path / "l" / "k.lock"):
        ran.append(1)
    assert ran == [1] and "the filesystem refuses file locks" in caplog.text and "k.lock" in caplog.text


def test_folder_lock_other_errors_propagate(tmp_path, monkeypatch):
    def broken(fd, op):
        raise OSError(errno.EIO, "I/O error")

    monkeypatch.setattr("pipeline.store.fcntl.flock", broken)
    with pytest.raises(OSError, match="I/O error"), folder_lock(tmp_path / "k.lock"):
        pytest.fail("the block must not run without the lock")


# ---------------------------------------------------------------- command line


def test_parse_shard_errors():
    assert cli.parse_shard("2/3") == (2, 3)
    for bad in ("3", "a/b", "1/2/3"):
        with pytest.raises(ValueError, match=rf"--shard '{bad}': expected I/N, e\.g\. 0/4"):
            cli.parse_shard(bad)
    for bad in ("4/4", "-1/2", "0/0"):
        with pytest.raises(ValueError, match=rf"--shard '{bad}': expected 0 <= I < N"):
            cli.parse_shard(bad)


def test_usage_without_a_command(capsys):
    assert cli.main([]) == 2
    assert cli.main(["bogus"]) == 2
    assert cli.main(["--help"]) == 0
    assert capsys.readouterr().err.count("usage: python -m pipeline {prepare,status,gc}") == 3


@pytest.fixture
def toy_cfg(tmp_path):
    raw = engine_toy.write_raw(tmp_path / "raw", n_units=2)
    return engine_toy.write_configs(tmp_path / "cfg", raw, tmp_path / "cache"), tmp_path / "cache"


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--workers", "0"], "python -m pipeline prepare: error: --workers must be >= 1, got 0"),
        (["--shard", "5/2"], "python -m pipeline prepare: error: --shard '5/2': expected 0 <= I < N"),
        (["--from", "count,double"], "python -m pipeline prepare: error: --from 'count,double': takes one stage"),
        (["--only", ","], "python -m pipeline prepare: error: --only: empty stage list"),
    ],
)
def test_bad_prepare_flags_give_one_line_and_exit_2(toy_cfg, capsys, flags, message):
    cfg, cache = toy_cfg
    assert cli.main(["prepare", "--configs-dir", str(cfg), *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith(message) and len(err.strip().splitlines()) == 1
    assert not (cache / "alpha").exists()


def test_ctrl_c_prints_one_line_with_the_resume_command(toy_cfg, capsys, monkeypatch):
    cfg, _ = toy_cfg

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "prepare", interrupted)
    assert cli.main(["prepare", "--configs-dir", str(cfg), "--force", "--from", "count"]) == 130
    resume = cli.command_line(["prepare", "--configs-dir", str(cfg)])  # without --force / --from
    assert capsys.readouterr().err.strip() == f"interrupted: finished units are kept; to resume: {resume}"
    assert cli.main(["prepare", "--configs-dir", str(cfg), "--dry-run"]) == 130
    line = cli.command_line(["prepare", "--configs-dir", str(cfg), "--dry-run"])
    assert capsys.readouterr().err.strip() == f"interrupted (nothing was written); to run it again: {line}"
    monkeypatch.setattr(cli, "collect_status", interrupted)
    assert cli.main(["status", "--configs-dir", str(cfg)]) == 130
    line = cli.command_line(["status", "--configs-dir", str(cfg)])
    assert capsys.readouterr().err.strip() == f"interrupted (nothing was written); to run it again: {line}"
    assert cli.interrupted_line(["gc", "--yes"]) == f"interrupted; to run it again: {cli.command_line(['gc', '--yes'])}"


def test_sigterm_ends_a_prepare_with_the_resume_line_and_status_143(toy_cfg, capsys, monkeypatch):
    # scancel or a SLURM time limit sends SIGTERM: it used to end the prepare silently (exit 143, no resume line)
    import os
    import signal
    import time

    cfg, _ = toy_cfg
    before = signal.getsignal(signal.SIGTERM)

    def terminated(*a, **k):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # the handler raises before this ends
        raise AssertionError("SIGTERM was not turned into an exception")

    monkeypatch.setattr(cli, "prepare", terminated)
    assert cli.main(["prepare", "--configs-dir", str(cfg)]) == 143
    resume = cli.command_line(["prepare", "--configs-dir", str(cfg)])
    assert capsys.readouterr().err.strip() == f"terminated (SIGTERM): finished units are kept; to resume: {resume}"
    assert signal.getsignal(signal.SIGTERM) is before  # a host's own handler is back


def test_a_sigterm_whose_exception_was_swallowed_still_stops_at_the_next_unit(toy_cfg, capsys, monkeypatch):
    # raised inside a weakref callback, the handler's exception is only printed ("Exception ignored in ..."): the
    # prepare ran on to rc 0 without a resume line
    import dataclasses
    import signal

    import engine_toy

    from pipeline import stop

    cfg, _ = toy_cfg
    real = engine_toy.STAGES["count"]
    ran = []

    def run(ctx):
        ran.append(ctx.unit)
        stop._received.append(signal.SIGTERM)  # what the handler leaves when its raise is swallowed
        return real.run_unit(ctx)

    monkeypatch.setitem(engine_toy.STAGES, "count", dataclasses.replace(real, run_unit=run))
    assert cli.main(["prepare", "--configs-dir", str(cfg), "--workers", "1"]) == 143
    assert ran == ["u0"] and "terminated (SIGTERM): finished units are kept" in capsys.readouterr().err
    stop.reset()


def test_status_last_with_datasets(toy_cfg, capsys):
    cfg, cache = toy_cfg
    assert cli.main(["prepare", "--configs-dir", str(cfg), "stages.count.params.scale=3"]) == 0
    assert history_path(cache).is_file()
    capsys.readouterr()
    assert cli.main(["status", "--configs-dir", str(cfg), "--last", "--datasets", "alpha"]) == 0
    out = capsys.readouterr().out
    assert "under the overrides of the last recorded prepare of mix toy" in out
    assert "stages.count.params.scale=3" in out
    assert "cached" in out and "alpha" in out
    assert cli.main(["status", "--configs-dir", str(cfg), "--last", "--datasets", "beta"]) == 2
    assert "error: --datasets beta: ['beta'] not in mix 'toy'" in capsys.readouterr().err


# ---------------------------------------------------------------- provenance


def _git(repo: Path, *args: str) -> str:
    cmd = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-c", "commit.gpgsign=false", *args]
    return subprocess.run(cmd, cwd=repo, check=True, capture_output=True, text=True).stdout.strip()


def test_provenance_commit_clean_dirty_and_outside_git(tmp_path, monkeypatch):
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / "a.txt").write_text("1")
    _git(repo, "add", "a.txt")
    _git(repo, "commit", "-q", "-m", "c")
    head = _git(repo, "rev-parse", "--short=12", "HEAD")
    monkeypatch.setattr(prov, "REPO", repo)
    assert prov.provenance()["commit"] == head
    (repo / "untracked.txt").write_text("u")  # untracked files do not make the code dirty
    assert prov.provenance()["commit"] == head
    (repo / "a.txt").write_text("2")
    assert prov.provenance()["commit"] == head + "+dirty"

    monkeypatch.setattr(prov, "REPO", tmp_path / "not_a_repo")
    (tmp_path / "not_a_repo").mkdir()
    assert prov.provenance()["commit"] is None
    monkeypatch.setattr(prov, "REPO", None)  # an installed wheel
    assert prov.provenance()["commit"] is None

    def no_git(*a, **k):
        raise FileNotFoundError("git")

    monkeypatch.setattr(prov, "REPO", repo)
    monkeypatch.setattr(prov.subprocess, "run", no_git)
    assert prov.provenance()["commit"] is None


def test_provenance_reports_only_imported_libraries(monkeypatch):
    monkeypatch.setattr(prov, "REPO", None)
    monkeypatch.delitem(sys.modules, "lightning", raising=False)
    fake = types.ModuleType("torchvision")
    fake.__version__ = "9.9.9"
    monkeypatch.setitem(sys.modules, "torchvision", fake)
    p = prov.provenance()
    assert "lightning" not in p and p["torchvision"] == "9.9.9"
    assert p["argv"] == sys.argv and p["time_utc"].endswith("Z")


def test_append_provenance_keeps_earlier_lines_and_refuses_clobbering_keys(tmp_path, monkeypatch):
    monkeypatch.setattr(prov, "REPO", None)
    path = tmp_path / "runs" / "provenance.jsonl"
    first = prov.append_provenance(path, step=0)
    second = prov.append_provenance(path, step=120)
    lines = [json.loads(x) for x in path.read_text().splitlines()]
    assert lines == [first, second] and [x["step"] for x in lines] == [0, 120]
    assert sorted(p.name for p in path.parent.iterdir()) == ["provenance.jsonl"]
    with pytest.raises(ValueError, match=r"append_provenance: extra key\(s\) \['commit'\] would be overwritten"):
        prov.append_provenance(path, commit="abc")
    assert len(path.read_text().splitlines()) == 2
