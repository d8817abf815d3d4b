"""`endo3r.data.check`: synthetic sequences written in real layouts, then broken one way at a time."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from _clips import H, T, W

from endo3r.cli import mix_line, prepare_line
from endo3r.data.check import check_dataset, check_sequence, frame_selection, main
from endo3r.data.layouts import write_layout
from endo3r.data.schema import Frame, Sequence


@dataclass
class MemorySequence(Sequence):
    """A sequence held in memory, to hand `check_sequence` exactly the frames a test wants."""

    items: list[Frame] = field(default_factory=list)
    """The frames, in order."""

    def __len__(self) -> int:
        return len(self.items)

    def _iter_frames(self) -> Iterator[Frame]:
        yield from self.items


def memory_sequence(clip, overrides: dict | None = None) -> MemorySequence:
    """The clip's frames with every field set; `overrides` = {index: {field: value}}."""
    frames = []
    for t in range(len(clip)):
        values = dict(
            index=t,
            image=clip.left[t],
            image_right=clip.right[t],
            K=clip.K.copy(),
            depth_gt=np.where(np.isfinite(clip.depth[t]), clip.depth[t], 0).astype(np.float32),
            T_wc=clip.T_wc[t].copy(),
            timestamp=float(clip.timestamps[t]),
        )
        values.update((overrides or {}).get(t, {}))
        frames.append(Frame(**values))
    return MemorySequence(dataset="mem", id="seq", root=Path("/mem/seq"), stereo=clip.stereo, items=frames)


def test_frame_selection():
    assert frame_selection("ends", 5) == {0, 4}
    assert frame_selection("ends", 1) == {0}
    assert frame_selection("all", 3) == {0, 1, 2}
    assert frame_selection("2", 5) == {0, 2, 4}
    assert frame_selection(3, 7) == {0, 3, 6}
    for bad in ("0", "-1", "some", "1.5"):
        with pytest.raises(ValueError, match="frames="):
            frame_selection(bad, 5)


def test_memory_sequence_ok_counts_fields(clip):
    rep = check_sequence(memory_sequence(clip), "all")
    assert rep.ok, rep.error
    assert (rep.frames, rep.checked, rep.size, rep.camera) == (T, T, (W, H), "stereo")
    assert rep.has == {"right": T, "K": T, "depth_gt": T, "T_wc": T, "timestamps": T}
    expected = np.mean([(np.nan_to_num(clip.depth[t]) > 0).mean() for t in range(T)])
    assert rep.depth_valid == pytest.approx(expected)
    ends = check_sequence(memory_sequence(clip), "ends")
    assert ends.ok and ends.checked == 2


@pytest.mark.parametrize(
    ("frame", "override", "message"),
    [
        (3, {"T_wc": np.full((4, 4), np.nan)}, "frame 3): T_wc is not finite"),
        (4, {"T_wc": np.diag([1.0, 1.0, 1.01, 1.0])}, "frame 4): T_wc's rotation is not a rotation"),
        (4, {"T_wc": np.diag([1.0, 1.0, -1.0, 1.0])}, "det = -1"),
        (
            4,
            {"K": np.diag([-500.0, 500.0, 1.0])},
            "frame 4): K: expected positive focal lengths, got fx = K[0, 0] = -500.0",
        ),
        (4, {"K": np.eye(4)}, "K: expected a 3x3 matrix, got shape (4, 4)"),
        (0, {"depth_gt": np.full((H, W), -1.0, np.float32)}, "frame 0): depth_gt has 12288 negative"),
        (4, {"depth_gt": np.full((H, W), np.inf, np.float32)}, "non-finite"),
        (4, {"depth_gt": np.ones((H // 2, W), np.float32)}, "expected the image's (H, W)"),
        (4, {"image": np.zeros((H, W + 2, 3), np.uint8)}, f"frame 4): image is {W + 2}x{H}, frame 0 is {W}x{H}"),
        (4, {"image": np.zeros((H, W, 3), np.float32)}, "expected RGB uint8"),
        (4, {"image_right": np.zeros((H - 2, W, 3), np.uint8)}, f"right image is {W}x{H - 2}"),
        (2, {"timestamp": 0.0}, "frame 2): timestamp 0.0 s after"),
        (2, {"index": 7}, "adapter yielded frame index 7"),
    ],
)
def test_memory_sequence_each_problem_is_named(clip, frame, override, message):
    rep = check_sequence(memory_sequence(clip, {frame: override}), "all")
    assert not rep.ok
    assert message in rep.error and "/mem/seq" in rep.error


def test_ends_skips_full_checks_of_middle_frames_but_not_timestamps(clip):
    bad_pose = memory_sequence(clip, {2: {"T_wc": np.full((4, 4), np.nan)}})
    assert check_sequence(bad_pose, "ends").ok
    assert not check_sequence(bad_pose, "2").ok  # frame 2 is every 2nd
    assert "timestamp" in check_sequence(memory_sequence(clip, {2: {"timestamp": 0.0}}), "ends").error


def test_short_adapter_is_reported(clip):
    seq = memory_sequence(clip)

    class Short(MemorySequence):
        def __len__(self) -> int:
            return T + 1

    short = Short(dataset="mem", id="seq", root=Path("/mem/seq"), items=seq.items)
    assert "yielded 5 frames, it lists 6" in check_sequence(short).error


@pytest.fixture(scope="module")
def scared_root(clip, tmp_path_factory):
    root = tmp_path_factory.mktemp("raw") / "scared"
    for i in (1, 2, 3):
        write_layout(clip, "scared", root, index=i, archives=False)
    return root


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_scared_layout_ok(scared_root):
    reports, issue = check_dataset("scared", root=str(scared_root))
    assert issue is None
    assert [r.id for r in reports] == ["dataset1_keyframe1", "dataset2_keyframe1", "dataset3_keyframe1"]
    for r in reports:
        assert r.ok, r.error
        assert (r.frames, r.size, r.checked, r.camera) == (T, (W, H), 2, "stereo")
        assert r.has == {"right": 2, "K": 2, "depth_gt": 2, "T_wc": 2, "timestamps": 2}
        assert 0.05 < r.depth_valid <= 1.0


def _break(root: Path, how: str) -> str:
    """Break dataset_2 of a SCARED copy; returns the text its error must contain."""
    data = root / "dataset_2" / "keyframe_1" / "data"
    if how == "truncate_tiff":
        path = data / "scene_points" / "scene_points000002.tiff"
        path.write_bytes(path.read_bytes()[:100])
        return "scene_points000002.tiff (frame 2)"
    if how == "delete_frame":
        (data / "frame_data" / "frame_data000003.json").unlink()
        return "frame data for frame 3 missing"
    path = data / "frame_data" / "frame_data000001.json"
    doc = json.loads(path.read_text())
    if how == "nan_pose":
        doc["camera-pose"][0][3] = float("nan")
    else:  # a shear, not a rotation
        doc["camera-pose"][0][1] += 0.1
    path.write_text(json.dumps(doc))
    return "frame_data000001.json (frame 1)"


@pytest.mark.parametrize("how", ["truncate_tiff", "delete_frame", "nan_pose", "non_rotation"])
def test_one_broken_sequence_named_others_ok(scared_root, tmp_path, capsys, how):
    root = _copy(scared_root, tmp_path / "scared")
    expected = _break(root, how)
    reports, issue = check_dataset("scared", root=str(root))
    assert issue is None
    status = {r.id: r for r in reports}
    assert status["dataset1_keyframe1"].ok and status["dataset3_keyframe1"].ok
    bad = status["dataset2_keyframe1"]
    assert not bad.ok and expected in bad.error and "dataset_2" in bad.error

    assert main(["dataset=scared", f"root={root}"]) == 1
    out = capsys.readouterr().out
    assert "2 of 3 sequences ok" in out
    assert expected in out


def _configs(tmp_path: Path) -> Path:
    """A configs folder with a two-dataset mix whose roots come from ${oc.env:ENDO3R_RAW}."""
    cfg = tmp_path / "configs"
    (cfg / "datasets").mkdir(parents=True)
    (cfg / "mixes").mkdir()
    (cfg / "prepare.yaml").write_text("mix: both\n")
    (cfg / "mixes" / "both.yaml").write_text(
        "datasets:\n  - {name: scared, weight: 1}\n  - {name: hamlyn, weight: 1}\n"
    )
    for name in ("scared", "hamlyn"):
        (cfg / "datasets" / f"{name}.yaml").write_text(
            f"name: {name}\nsource:\n  adapter: {name}\n  root: ${{oc.env:ENDO3R_RAW,nowhere}}/{name}\n"
            "  options: {}\nstages: [rectify]\n"
        )
    return cfg


def test_mix_ok_and_missing_root_reported(scared_root, clip_rect, tmp_path, monkeypatch, capsys):
    cfg = _configs(tmp_path)
    raw = tmp_path / "raw"
    raw.mkdir()
    (raw / "scared").symlink_to(scared_root)
    monkeypatch.setenv("ENDO3R_RAW", str(raw))
    # Hamlyn's root does not exist yet: one line naming the folder and ENDO3R_RAW, never an exception.
    assert main([f"configs_dir={cfg}", "frames=all"]) == 1
    out = capsys.readouterr().out
    assert f"raw folder {raw / 'hamlyn'} does not exist" in out and "ENDO3R_RAW" in out
    # several datasets are checked, where root= alone is refused: the hint names the dataset
    assert "or pass dataset=hamlyn root=<folder>" in out
    assert "3 of 3 sequences ok; 1 dataset(s) not readable: hamlyn" in out

    write_layout(clip_rect, "hamlyn", raw / "hamlyn", index=1)
    before = _snapshot(tmp_path)
    assert main(["mix=both", f"configs_dir={cfg}"]) == 0
    assert _snapshot(tmp_path) == before  # read-only: nothing written, touched or removed
    out = capsys.readouterr().out
    # the mix is the configs copy's: the printed command reads that folder too
    assert "4 of 4 sequences ok" in out and f"next: {prepare_line('both', ['--configs-dir', str(cfg)])}\n" in out
    hamlyn = [line for line in out.splitlines() if line.startswith("hamlyn")]
    assert len(hamlyn) == 1 and "rectified01" in hamlyn[0] and "rectified stereo" in hamlyn[0]
    assert f"{W}x{H}" in hamlyn[0] and hamlyn[0].rstrip().endswith("ok")

    assert main(["mix=both", "dataset=hamlyn", f"configs_dir={cfg}"]) == 0
    out = capsys.readouterr().out
    next_line = f"next: {prepare_line('both', ['--configs-dir', str(cfg), '--datasets', 'hamlyn'])}\n"
    assert "1 of 1 sequences ok" in out and next_line in out
    # no baseline (no extrinsics file, no option): rectify refuses the pair, so check-data does not call it ok
    (raw / "hamlyn" / "rectified01" / "extrinsics.txt").unlink()
    assert main(["mix=both", "dataset=hamlyn", f"configs_dir={cfg}"]) == 1
    out = capsys.readouterr().out
    assert "rectified stereo sequence 'rectified01' has no baseline_mm (stereo depth is f * B / d)" in out
    assert "datasets.hamlyn.source.options.baseline_mm=<mm>" in out
    assert (
        main(["mix=both", "dataset=hamlyn", f"configs_dir={cfg}", "datasets.hamlyn.source.options.baseline_mm=5"]) == 0
    )
    capsys.readouterr()
    with pytest.raises(ValueError, match="does not list"):
        main(["mix=both", "dataset=c3vd", f"configs_dir={cfg}"])


def _snapshot(folder: Path) -> dict:
    return {p: (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*")}


def test_generated_dataset_without_root_is_not_a_failure(tmp_path, capsys):
    cfg = tmp_path / "configs"
    (cfg / "datasets").mkdir(parents=True)
    (cfg / "datasets" / "synthetic.yaml").write_text(
        f"name: synthetic\nsource:\n  adapter: synthetic_npz\n  root: {tmp_path / 'gen'}\n"
        "  generate: {sequences: 1, frames: 4}\n"
    )
    assert main(["dataset=synthetic", f"configs_dir={cfg}"]) == 0
    assert "renders it on first use" in capsys.readouterr().out
    assert not (tmp_path / "gen").exists()


def test_option_errors(tmp_path):
    with pytest.raises(ValueError, match="frames="):
        main(["dataset=scared", "frames=sometimes"])
    with pytest.raises(ValueError, match=r"2 are checked \(scared, hamlyn\); pass dataset=<id> root=<folder>"):
        main(["datasets=[scared,hamlyn]", f"root={tmp_path}"])
    with pytest.raises(ValueError, match="framez"):
        main(["framez=all"])
    reports, issue = check_dataset("no_such_dataset")
    assert reports == [] and "known datasets" in issue.message


def test_unexpected_adapter_exception_is_reported_not_raised(clip):
    seq = memory_sequence(clip)

    class Crashing(MemorySequence):
        def _iter_frames(self):
            yield self.items[0]
            raise KeyError("boom")

    crashing = Crashing(dataset="mem", id="seq", root=Path("/mem/seq"), items=seq.items)
    rep = check_sequence(crashing)
    assert rep.size == (W, H) and "KeyError in the adapter" in rep.error and "after 1 frame(s)" in rep.error


def test_a_mono_video_short_within_its_count_slack_is_ok(clip, tmp_path, monkeypatch):
    """The adapter tolerates a container that over-states its count by a few frames; the check agrees and
    checks the real last frame, while a shortfall beyond the slack stays an error."""
    import dataclasses

    import endo3r.data._video as video
    from endo3r.data import open_dataset

    write_layout(clip, "mono", tmp_path, index=1)
    real = video.video_info
    monkeypatch.setattr(video, "video_info", lambda p: dataclasses.replace(real(p), n_frames=real(p).n_frames + 2))
    (seq,) = open_dataset("cholec80", tmp_path, {})
    report = check_sequence(seq)
    assert report.error is None and report.frames == T and report.checked == 2  # frame 0 and the real last one
    (strict,) = open_dataset("cholec80", tmp_path, {"count_slack": 0})
    assert "cannot decode" in check_sequence(strict).error


def test_a_dataset_outside_the_mix_names_the_mix_that_prepares_it():
    # `make check-data ARGS=dataset=scared` runs with the Makefile's MIX=synthetic: say which mix to pass instead
    with pytest.raises(ValueError, match=r"does not list \['scared'\].*mix=hybrid") as raised:
        main(["mix=synthetic", "dataset=scared"])
    assert f"mix=hybrid ({mix_line('check', 'hybrid')})" in str(raised.value)  # the form the user can run here
    with pytest.raises(
        ValueError, match=r"mix=hybird'.*hybird\.yaml does not exist \(did you mean 'hybrid'\?\); available: \["
    ):
        main(["mix=hybird"])


def test_a_dataset_no_mix_lists_takes_its_own_source_keys(clip_rect, tmp_path, capsys):
    # Hamlyn is in no shipped mix: its source options (a missing baseline here) must still be settable
    seq = write_layout(clip_rect, "hamlyn", tmp_path / "hamlyn", index=1)
    (seq / "extrinsics.txt").unlink()
    args = ["dataset=hamlyn", f"root={tmp_path / 'hamlyn'}"]
    assert main(args) == 1
    assert "has no baseline_mm" in capsys.readouterr().out
    assert main([*args, "datasets.hamlyn.source.options.baseline_mm=4.5"]) == 0
    assert "1 of 1 sequences ok" in capsys.readouterr().out
    with pytest.raises(ValueError, match=r"'stages\.rectify\.params\.width=80' is a `make prepare-data` override"):
        main([*args, "stages.rectify.params.width=80"])


def test_the_table_names_the_configs_dataset_not_the_adapter(clip, tmp_path):
    # scared_test reads with the scared adapter: its rows must say scared_test, the dataset to fix or prepare
    write_layout(clip, "scared", tmp_path / "scared", index=8, archives=False)
    reports, issue = check_dataset("scared_test", root=str(tmp_path / "scared"))
    assert issue is None and [(r.dataset, r.id) for r in reports] == [("scared_test", "dataset8_keyframe1")]
