"""evaluate checks out= before the model loads, not after the scoring: the working folder, a file in the way, a
folder above out= it cannot write into are refused before a checkpoint is read (a long evaluation lost at its end
otherwise)."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from endo3r.data.schema import DataError
from endo3r.data.synthetic import SyntheticConfig, generate, save_npz
from endo3r.evaluation import evaluate


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    root = tmp_path_factory.mktemp("raw")
    save_npz(generate(SyntheticConfig(num_frames=3, width=64, height=48, texture_face_px=32, seed=3)), root / "s.npz")
    return root


def _argv(raw, out):
    return [f"root={raw}", "dataset=synthetic", "frame_source=raw", "random_init=true", "model=tiny", f"out={out}"]


def test_out_as_the_working_folder_is_refused_before_the_model_loads(raw, tmp_path, monkeypatch, no_model):
    monkeypatch.chdir(tmp_path)
    for out in (".", str(tmp_path.parent)):
        with pytest.raises(ValueError, match=rf"evaluate: out={out}: is the working folder"):
            evaluate.main(_argv(raw, out))


def test_out_below_a_file_is_refused_before_the_model_loads(raw, tmp_path, no_model):
    (tmp_path / "notes.txt").write_text("mine\n")
    with pytest.raises(ValueError, match=rf"out={tmp_path / 'notes.txt' / 'ev'}: {tmp_path / 'notes.txt'} is a file"):
        evaluate.main(_argv(raw, tmp_path / "notes.txt" / "ev"))
    assert (tmp_path / "notes.txt").read_text() == "mine\n"


def test_an_unwritable_folder_above_out_is_refused_before_the_model_loads(raw, tmp_path, no_model):
    locked = tmp_path / "locked"
    locked.mkdir()
    # immutable, not chmod: the tests may run as root, whom permissions do not stop
    if shutil.which("chattr") is None or subprocess.run(["chattr", "+i", str(locked)]).returncode != 0:
        pytest.skip("needs chattr +i (root, a file system with attributes)")
    try:
        with pytest.raises(PermissionError, match=rf"{locked / 'ev'}: cannot create the folder a run is written"):
            evaluate.main(_argv(raw, locked / "ev"))
    finally:
        subprocess.run(["chattr", "-i", str(locked)], check=True)


def test_a_failed_scoring_leaves_no_staging_folder_and_no_made_parents(raw, tmp_path, monkeypatch):
    def broken(*_args, **_kwargs):
        raise DataError("every sequence failed: {...}")

    monkeypatch.setattr(evaluate, "evaluate_sequences", broken)
    with pytest.raises(DataError, match="every sequence failed"):
        evaluate.main(_argv(raw, tmp_path / "new" / "ev"))
    assert list(tmp_path.iterdir()) == []  # the staging folder and the parent made for it are gone


def test_a_failed_load_leaves_no_staging_folder_and_no_made_parents(raw, tmp_path):
    # the staging folder is made before the model loads, so a load that fails must take it away again
    with pytest.raises(ValueError, match="ckpt=w.pth and random_init=true: pass one"):
        evaluate.main([*_argv(raw, tmp_path / "new" / "ev"), "ckpt=w.pth"])
    assert list(tmp_path.iterdir()) == []


def test_the_folder_is_still_written_and_replaces_a_previous_run(raw, tmp_path):
    out = tmp_path / "ev"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    (out / "mine.txt").write_text("kept\n")
    evaluate.main(_argv(raw, out))
    assert sorted(p.name for p in out.iterdir()) == ["mine.txt", "results.md", "sequences", "summary.json"]
    assert (out / "summary.json").read_text() != "{}" and (out / "mine.txt").read_text() == "kept\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ev"]
