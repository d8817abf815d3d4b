"""The UX rules of every command: input errors are one line with exit status 2 (no traceback), Ctrl-C leaves nothing
half-written and says how to resume, and the last lines say where the outputs went and what to run next."""

from __future__ import annotations

import contextlib
import io
import os
import re
import shlex
from pathlib import Path

import cv2
import numpy as np
import pytest

import endo3r.paths
import pipeline.cli
from endo3r.cli import main
from endo3r.data import check, synthetic

REPO = Path(__file__).resolve().parents[1]
DEMO_WEIGHTS = REPO / "endo3r" / "assets" / "demo_tiny.pth"
BAR = re.compile(r"%\||\d+(/\d+)? \[\d+:\d\d")  # a progress line: tqdm's bar (a terminal) or a log's line


def _one_error_line(err: str, prefix: str) -> str:
    """The single stderr line of an input error, checked to start with `prefix` and carry no traceback."""
    lines = [line.rsplit("\r", 1)[-1] for line in err.split("\n")]  # a tqdm bar redraws its line after \r
    lines = [
        line for line in lines if line.strip() and not BAR.search(line) and not line.startswith(("INFO ", "WARNING "))
    ]
    assert len(lines) == 1, err
    assert lines[0].startswith(prefix) and "Traceback" not in err, err
    return lines[0]


@pytest.fixture
def a_file(tmp_path) -> Path:
    """A plain file where a command expects an output folder."""
    path = tmp_path / "a_file"
    path.write_text("not a folder")
    return path


def _script_on_path(mp: pytest.MonkeyPatch, folder: Path) -> None:
    """Hints in their `endo3r <cmd>` form (`endo3r.cli.next_command`): no Makefile in the working folder, an
    `endo3r` script on PATH (a stand-in: the tests run the hinted commands through `main`)."""
    bin_dir = folder / "bin"
    bin_dir.mkdir(exist_ok=True)
    (bin_dir / "endo3r").write_text("#!/bin/sh\n")
    (bin_dir / "endo3r").chmod(0o755)
    mp.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}")
    mp.chdir(folder)


@pytest.fixture
def script_hints(tmp_path, monkeypatch) -> None:
    _script_on_path(monkeypatch, tmp_path)


@pytest.fixture(scope="module")
def npz_root(tmp_path_factory) -> tuple[Path, str]:
    """A synthetic npz dataset of 3 frames written by `endo3r synthetic`, with its stdout."""
    root = tmp_path_factory.mktemp("synthetic_npz")
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.MonkeyPatch.context() as mp:
        _script_on_path(mp, root.parent)
        assert main(["synthetic", "--out", str(root), "--layout", "npz", "--frames", "3"]) == 0
    return root, out.getvalue()


def test_synthetic_names_its_output_and_a_next_command_that_works(npz_root, capsys):
    root, stdout = npz_root
    wrote, nxt = stdout.strip().splitlines()[-2:]
    assert wrote == f"wrote npz layout of 3 frames to {root / 'sequence_0000.npz'}"
    assert (root / "sequence_0000.npz").is_file() and sorted(p.name for p in root.iterdir()) == ["sequence_0000.npz"]
    assert nxt == f"next: endo3r check dataset=synthetic root={root}"
    argv = shlex.split(nxt.removeprefix("next: "))
    assert argv[:2] == ["endo3r", "check"]
    assert main(argv[1:]) == 0  # the suggested check passes on what was written
    assert "1 of 1 sequences ok" in capsys.readouterr().out


def test_synthetic_out_that_is_a_file_fails_before_rendering_as_one_line(a_file, capsys):
    assert main(["synthetic", "--out", str(a_file), "--frames", "1"]) == 2
    line = _one_error_line(capsys.readouterr().err, "endo3r synthetic: error: --out")
    assert str(a_file) in line and "is a file" in line
    # `python -m endo3r.data.synthetic` prints it the same way
    assert synthetic.cli(["--out", str(a_file), "--frames", "0"]) == 2
    _one_error_line(capsys.readouterr().err, "python -m endo3r.data.synthetic: error:")
    assert synthetic.cli(["--out", str(a_file.parent / "new"), "--frames", "0"]) == 2
    assert "num_frames" in _one_error_line(capsys.readouterr().err, "python -m endo3r.data.synthetic: error:")


def test_an_output_folder_below_a_file_is_an_input_error_not_a_traceback(a_file, capsys):
    # mkdir below a file raises NotADirectoryError, deep inside the writer: still one line and status 2
    args = ["--out", str(a_file / "sub"), "--frames", "1", "--width", "32", "--height", "32"]
    assert main(["synthetic", *args]) == 2
    line = _one_error_line(capsys.readouterr().err, "endo3r synthetic: error:")
    assert str(a_file) in line


def test_an_interrupted_npz_write_leaves_no_file_the_adapter_would_read(tmp_path, monkeypatch):
    clip = synthetic.generate(synthetic.SyntheticConfig(num_frames=1, width=32, height=32))
    real = np.savez_compressed

    def interrupted(file, **arrays):
        real(file, **{k: arrays[k] for k in list(arrays)[:2]})  # part of the archive is on disk
        raise KeyboardInterrupt

    monkeypatch.setattr(synthetic.np, "savez_compressed", interrupted)
    with pytest.raises(KeyboardInterrupt):
        synthetic.save_npz(clip, tmp_path / "sequence_0000.npz")
    assert list(tmp_path.iterdir()) == []
    monkeypatch.setattr(synthetic.np, "savez_compressed", real)
    path = synthetic.save_npz(clip, tmp_path / "sequence_0000.npz")
    assert [p.name for p in tmp_path.iterdir()] == ["sequence_0000.npz"]
    np.testing.assert_array_equal(synthetic.load_npz(path).left, clip.left)


def test_check_module_entry_prints_input_errors_as_one_line(capsys):
    assert check.cli(["frames=x", "dataset=scared"]) == 2
    line = _one_error_line(capsys.readouterr().err, "endo3r.data.check: error:")
    assert "frames='x'" in line
    assert check.cli(["mix=no_such_mix"]) == 2
    assert "no_such_mix" in _one_error_line(capsys.readouterr().err, "endo3r.data.check: error:")


def test_ctrl_c_in_prepare_says_how_to_resume(tmp_path, monkeypatch, capsys):
    def interrupted(cfg, opts):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline.cli, "prepare", interrupted)
    argv = ["prepare", "mix=synthetic", f"cache_root={tmp_path / 'cache'}", "--force"]
    assert main(argv) == 130
    line = _one_error_line(capsys.readouterr().err, "interrupted: finished units are kept; to resume: ")
    resume = shlex.split(line.split("to resume: ", 1)[1])
    assert resume[1:3] == ["-m", "pipeline"] and "prepare" in resume and f"cache_root={tmp_path / 'cache'}" in resume
    assert "--force" not in resume  # it would discard the finished units


def test_ctrl_c_in_any_command_is_one_line_and_status_130(monkeypatch, capsys):
    def interrupted(argv, prog):
        raise KeyboardInterrupt

    monkeypatch.setattr(endo3r.paths, "main", interrupted)
    assert main(["configs"]) == 130
    _one_error_line(capsys.readouterr().err, "endo3r configs: interrupted")


@pytest.mark.parametrize("command", ["reconstruct", "demo", "eval"])
def test_out_that_is_a_file_fails_before_any_work(command, a_file, capsys):
    args = {
        "reconstruct": ["input=frames", "random_init=true", "model=tiny"],
        "demo": ["random_init=true"],
        "eval": ["dataset=scared", "random_init=true", "model=tiny"],
    }[command]
    assert main([command, *args, f"out={a_file}"]) == 2
    line = _one_error_line(capsys.readouterr().err, f"endo3r {command}: error:")
    assert f"out={a_file}: is a file" in line


def test_eval_protocol_error_lists_all(capsys):
    assert main(["eval", "dataset=scared", "random_init=true", "protocol=median"]) == 2
    line = _one_error_line(capsys.readouterr().err, "endo3r eval: error:")
    assert "protocol='median'" in line and "all or one of ['per_frame_median', 'released'" in line


def test_checkpoint_output_below_a_file_is_one_line(a_file, capsys):
    assert main(["checkpoint", str(DEMO_WEIGHTS), str(a_file / "mine.pth")]) == 2
    line = _one_error_line(capsys.readouterr().err, "endo3r checkpoint: error:")  # as typed
    assert str(a_file) in line


def test_demo_train_help_names_the_key_value_overrides(capsys):
    from endo3r.demo_train import main as demo_train

    with pytest.raises(SystemExit) as exit_:
        demo_train(["--help"])
    assert exit_.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "key=value" in out and "trainer.max_steps=50" in out and "endo3r train --help" in out


def test_reconstruct_and_eval_end_with_where_the_outputs_are_and_what_next(npz_root, tmp_path, capsys, script_hints):
    root, _ = npz_root
    rec_out = tmp_path / "rec"
    frames = tmp_path / "frames"
    frames.mkdir()
    clip = synthetic.load_npz(root / "sequence_0000.npz")
    for i, img in enumerate(clip.left):
        cv2.imwrite(str(frames / f"{i:06d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    model = ["random_init=true", "model=tiny", "flow=null"]
    assert main(["reconstruct", f"input={frames}", *model, f"out={rec_out}", "preview=false"]) == 0
    last, nxt = capsys.readouterr().out.strip().splitlines()[-2:]
    assert last.startswith(f"reconstruction of 3 frames in {rec_out}/: depth/, trajectory.txt")
    assert nxt == f"next: look at it in 3D with `endo3r view {rec_out}`, or export it with `endo3r export {rec_out}`"
    assert (rec_out / "meta.json").is_file()
    assert main(nxt.split("`")[3].split()[1:]) == 0  # the export it names works on that folder

    ev_out = tmp_path / "ev"
    args = ["dataset=synthetic", f"root={root}", "frame_source=raw", *model, f"out={ev_out}"]
    assert main(["eval", *args]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[-2].startswith("evaluation of 1 sequence(s), raw frames, written to ")
    assert lines[-1].startswith(f"next: the paper's tables with `endo3r report {ev_out}` (several runs: ")
    assert main(["report", str(ev_out)]) == 0
    assert "synthetic" in capsys.readouterr().out


def test_truncated_checkpoint_is_one_line_naming_the_file(tmp_path, capsys):
    import torch

    good = tmp_path / "good.pth"
    torch.save({"model": {"w": torch.zeros(3)}}, good)
    bad = tmp_path / "bad.pth"
    bad.write_bytes(good.read_bytes()[:40])  # a download cut short
    empty = tmp_path / "empty.pth"
    empty.write_bytes(b"")
    frames = tmp_path / "frames"  # a readable input (checked first): the checkpoint is what is wrong
    frames.mkdir()
    for i in range(2):
        cv2.imwrite(str(frames / f"{i}.png"), np.zeros((16, 16, 3), np.uint8))
    for path in (bad, empty):
        assert main(["reconstruct", f"input={frames}", f"ckpt={path}", "model=tiny"]) == 2
        err = capsys.readouterr().err
        assert f"{path}: not a readable checkpoint" in err and "Traceback" not in err


def test_python_m_entry_points_share_the_exit_codes(tmp_path, capsys):
    from endo3r.options import run_cli

    def blocked(argv):
        (tmp_path / "f").write_text("x")
        (tmp_path / "f" / "out").mkdir()  # a folder below a file

    def stopped(argv):
        raise KeyboardInterrupt

    assert run_cli(blocked, "endo3r.x", []) == 2 and "endo3r.x: error:" in capsys.readouterr().err
    assert run_cli(stopped, "endo3r.x", []) == 130 and "interrupted" in capsys.readouterr().err
    assert run_cli(lambda argv: 1, "endo3r.x", []) == 1  # a command's own exit status is kept


def test_leftover_partial_npz_files_are_not_clips(tmp_path):
    from endo3r.data import open_dataset
    from endo3r.data.synthetic import SyntheticConfig, generate, save_npz

    save_npz(generate(SyntheticConfig(num_frames=2, width=32, height=32, texture_face_px=16)), tmp_path / "s.npz")
    (tmp_path / "s.npz.123.partial.npz").write_bytes(b"half a file")  # an older version's temporary name
    (tmp_path / "._s.npz").write_bytes(b"macOS resource fork")
    assert [s.id for s in open_dataset("synthetic_npz", tmp_path, {})] == ["s"]


def test_a_misspelt_training_key_names_the_closest(capsys):
    assert main(["train", "trainer.max_step=3"]) == 2
    err = capsys.readouterr().err
    assert "unknown key 'max_step' (did you mean 'max_steps'?); valid keys: ['accelerator'," in err


def test_a_missing_required_option_is_one_line(capsys):
    assert main(["reconstruct", "ckpt=x.pth"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("missing required option input=... (see endo3r reconstruct --help)") and "\n" not in err
