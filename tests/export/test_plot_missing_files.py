"""The plot CLI names the file it could not find for what it is: the folder's trajectory.txt is the estimate,
only --gt is a ground truth."""

from __future__ import annotations

from endo3r.export.plot import main as plot_main


def test_a_folder_without_trajectory_txt_is_said_to_lack_the_estimated_trajectory(tmp_path, capsys):
    (tmp_path / "run").mkdir()
    assert plot_main([str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'run' / 'trajectory.txt'}: missing estimated trajectory" in err
    assert "ground-truth" not in err


def test_a_missing_folder_is_named_as_a_folder(tmp_path, capsys):
    assert plot_main([str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'nope'}: no such folder" in err and "ground-truth" not in err


def test_a_missing_gt_file_is_still_called_the_ground_truth(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "trajectory.txt").write_text("".join(f"{i} {i}.0 0 0 0 0 0 1\n" for i in range(3)))
    assert plot_main([str(run), "--gt", str(tmp_path / "gt.txt")]) == 2
    assert f"{tmp_path / 'gt.txt'}: missing TUM ground-truth trajectory" in capsys.readouterr().err
