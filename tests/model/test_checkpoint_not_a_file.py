"""A ckpt= path where something other than a file stands is named for what it is, not called missing."""

import os

import pytest

from endo3r.model.checkpoint import read_checkpoint
from endo3r.options import ReconstructorOptions, check_network_options


@pytest.fixture
def fifo(tmp_path):
    path = tmp_path / "w.pth"
    os.mkfifo(path)
    return path


def test_a_fifo_is_named_a_fifo_not_missing(fifo):
    # before: FileNotFoundError "checkpoint file ... not found. Public weights: ..." for a path that is there
    with pytest.raises(ValueError, match=rf"checkpoint {fifo}: is a FIFO \(named pipe\), expected a checkpoint file"):
        read_checkpoint(fifo)


def test_a_device_is_named_a_device():
    with pytest.raises(ValueError, match=r"checkpoint /dev/null: is a character device, expected a checkpoint file"):
        read_checkpoint("/dev/null")


def test_the_option_check_says_the_same_before_any_load(fifo):
    with pytest.raises(ValueError, match=r"is a FIFO \(named pipe\), expected a checkpoint file"):
        check_network_options(ReconstructorOptions(ckpt=str(fifo)), "endo3r reconstruct")


def test_nothing_there_is_still_not_found_with_the_public_weights(tmp_path):
    link = tmp_path / "dangling.pth"
    link.symlink_to(tmp_path / "gone.pth")
    for path in (tmp_path / "absent.pth", link):
        with pytest.raises(FileNotFoundError, match=r"not found\. Public weights: "):
            read_checkpoint(path)


def test_a_folder_keeps_its_message(tmp_path):
    with pytest.raises(ValueError, match=r"is a folder, expected a checkpoint file \(\.pth, \.ckpt, \.safetensors\)"):
        read_checkpoint(tmp_path)
