"""`checkpoint_step`, which `resume_checkpoint` asks of every candidate, reads through `read_checkpoint` (one reader,
memory-mapped: the step, not the GBs of weights and optimiser state). A checkpoint cut short past its first 4 KiB
(nearly any real one a kill cut) made torch's zip reader raise a bare OSError that `read_checkpoint` let through."""

from __future__ import annotations

import pytest
import torch

from endo3r.model.checkpoint import read_checkpoint
from endo3r.training.train import checkpoint_step, resume_checkpoint


def _ckpt(path, step):
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"global_step": step, "state_dict": {"net.w": torch.zeros(4096)}}, path)  # 16 KiB of weights
    return path


def test_a_checkpoint_cut_past_its_first_4_kib_is_a_named_error_and_resume_skips_it(tmp_path):
    run_dir = tmp_path / "run"
    whole = _ckpt(run_dir / "checkpoints" / "epoch=0-step=2.ckpt", 2)
    cut = _ckpt(run_dir / "checkpoints" / "last.ckpt", 4)
    data = cut.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    assert len(data) // 2 > 4096
    with pytest.raises(ValueError, match=rf"{cut}: not a readable checkpoint"):
        read_checkpoint(cut)
    with pytest.raises(ValueError, match=rf"{cut}: cannot read it as a Lightning checkpoint"):
        checkpoint_step(cut)
    assert resume_checkpoint(run_dir) == (whole, 2)


def test_checkpoint_step_maps_the_file_and_takes_no_flag_for_a_step(tmp_path, monkeypatch):
    loads, real = [], torch.load

    def spy(*a, **k):
        loads.append(k.get("mmap"))
        return real(*a, **k)

    monkeypatch.setattr(torch, "load", spy)
    assert checkpoint_step(_ckpt(tmp_path / "a.ckpt", 7)) == 7
    assert loads == [True]  # one read, memory-mapped
    torch.save({"global_step": True, "state_dict": {}}, tmp_path / "b.ckpt")  # a bool is an int to isinstance
    with pytest.raises(ValueError, match=r"b\.ckpt: expected a Lightning checkpoint with an integer 'global_step'"):
        checkpoint_step(tmp_path / "b.ckpt")
