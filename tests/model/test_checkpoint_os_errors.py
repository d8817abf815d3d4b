"""A checkpoint read that fails for a reason other than the file's content says so instead of "not readable"."""

import errno
import os

import pytest
import torch

from endo3r.model import Endo3R, ModelConfig
from endo3r.model.checkpoint import read_checkpoint


@pytest.fixture
def ckpt(tmp_path):
    path = tmp_path / "w.pth"
    torch.save({"model": Endo3R(ModelConfig.tiny()).state_dict()}, path)
    return path


@pytest.mark.parametrize(
    "error, kind",
    [(PermissionError(errno.EACCES, "Permission denied"), PermissionError), (OSError(errno.EIO, "I/O error"), OSError)],
    ids=["denied", "io"],
)
def test_an_os_error_of_the_read_names_the_file_and_what_happened(ckpt, monkeypatch, error, kind):
    def failing_load(*args, **kwargs):
        raise error

    monkeypatch.setattr(torch, "load", failing_load)
    with pytest.raises(kind) as got:
        read_checkpoint(ckpt)
    assert got.value.errno == error.errno and "not a readable checkpoint" not in str(got.value)
    assert f"{ckpt}: cannot read the checkpoint file ({error.strerror})" in str(got.value)


def test_torchs_invalid_argument_on_a_cut_zip_is_still_an_unreadable_file(ckpt, monkeypatch):
    def failing_load(*args, **kwargs):
        raise OSError(errno.EINVAL, "Invalid argument")

    monkeypatch.setattr(torch, "load", failing_load)
    with pytest.raises(ValueError, match=rf"{ckpt}: not a readable checkpoint \(OSError"):
        read_checkpoint(ckpt)


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads a file of mode 000")
def test_a_file_without_read_permission_is_a_permission_error(ckpt):
    ckpt.chmod(0)
    try:
        with pytest.raises(PermissionError, match=str(ckpt)):
            read_checkpoint(ckpt)
    finally:
        ckpt.chmod(0o644)
