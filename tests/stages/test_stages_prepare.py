"""`make prepare-data MIX=synthetic` end to end, on the real configs shrunk to a tiny synthetic dataset:
shards that plain webdataset reads back, caching, partial reruns, failure isolation, SIGKILL + resume, and the
accuracy of the stage outputs against the generator's ground truth."""

from __future__ import annotations

import glob
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _prepare_overrides import synthetic_overrides

from endo3r.backends.h5io import FramesH5
from pipeline import RunOptions, compose, prepare
from pipeline.status import collect_status
from stages import GenerateConfig, generate_synthetic

REPO = Path(__file__).resolve().parents[2]
W, H, FRAMES = 160, 128, 10


def overrides(raw: Path, cache: Path, *extra: str) -> list[str]:
    """The real configs, shrunk: 2 sequences of 10 frames at 160x128, clips of 4 frames."""
    clips = ("stages.pack.params.clip_len=4", "stages.pack.params.clip_step=3")
    return synthetic_overrides(raw, cache, FRAMES, W, H, *clips, *extra)


def run(raw: Path, cache: Path, *extra: str, **opts):
    cfg = compose(REPO / "configs", overrides(raw, cache, *extra))
    return prepare(cfg, RunOptions(**opts))


def tree(root: Path) -> dict[str, bytes]:
    """relpath -> bytes of every file under root (run_info.json holds times and the host, the prepare history the
    invocations with their times and cache path: left out)."""
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name not in ("run_info.json", ".prepare_history.jsonl")
    }


@pytest.fixture(scope="module")
def raw(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("raw") / "synthetic"
    generate_synthetic(root, GenerateConfig(sequences=2, frames=FRAMES, width=W, height=H))
    return root


@pytest.fixture(scope="module")
def prepared(raw, tmp_path_factory) -> tuple[Path, object]:
    cache = tmp_path_factory.mktemp("cache")
    result = run(raw, cache)
    assert result.ok, [(o.stage, o.state, o.failed) for o in result.outcomes]
    return cache, result


def final_dir(cache: Path, stage: str) -> Path:
    (d,) = [p for p in (cache / "synthetic" / stage).iterdir() if not p.name.endswith(".partial")]
    return d


def test_shards_read_back_with_plain_webdataset(prepared):
    import webdataset as wds

    cache, _ = prepared
    manifest = json.loads((final_dir(cache, "pack") / "manifest.json").read_text())
    expected = {s["shard"]: s["samples"] for u in manifest["units"] for s in u["info"]["shards"]}
    urls = sorted(glob.glob(str(final_dir(cache, "pack") / "*" / "*.tar")))
    assert [Path(u).name for u in urls] == sorted(expected)
    counts: dict[str, int] = {}
    for sample in wds.WebDataset(urls, shardshuffle=False).decode():
        counts[Path(sample["__url__"]).name] = counts.get(Path(sample["__url__"]).name, 0) + 1
        meta = sample["meta.json"]
        assert meta["supervision"] == {"conf": True, "flow": True, "depth": True, "metric": True}
        assert meta["depth_source"] == "gt"
        assert sample["rgb.npy"].shape == (4, H, W, 3) and sample["rgb.npy"].dtype == np.uint8
        assert sample["flow_fwd.npy"].shape == (3, H, W, 2) and sample["flow_fwd.npy"].dtype == np.float16
        assert sample["depth.npy"].shape == (4, H, W) and sample["t_wc.npy"].shape == (4, 4, 4)
        assert sample["depth_pseudo.npy"].shape == (4, H, W) and sample["k.npy"].shape == (3, 3)
        start = meta["frames"][0]
        assert sample["__key__"] == f"synthetic/{meta['sequence']}/{start:06d}" and "." not in sample["__key__"]
        assert meta["frames"] == list(range(start, start + 4))
    assert counts == expected  # 10 frames, clips of 4 every 3 frames: starts 0, 3, 6 -> 3 per sequence
    assert set(expected.values()) == {3}


def test_stage_outputs_match_ground_truth(prepared, raw):
    """rectify re-bases the GT poses on the rectified frame 0, and SGBM depth matches the rectified GT depth."""
    cache, _ = prepared
    from endo3r.data.synthetic import load_npz

    clip = load_npz(raw / "sequence_0000.npz")
    rect = FramesH5(final_dir(cache, "rectify") / "sequence_0000" / "rectify.h5")
    R1 = np.asarray(rect.attrs["R1"])
    T = rect.read("T_wc")
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-9)
    # Relative motion is the raw one seen through R1: T_rect(t) = M^-1 T_raw(t) M with M = diag(R1^T, 1).
    M = np.eye(4)
    M[:3, :3] = R1.T
    np.testing.assert_allclose(T[5], np.linalg.inv(M) @ clip.T_wc[5] @ M, atol=1e-9)
    sd = FramesH5(final_dir(cache, "stereo_depth") / "sequence_0000" / "stereo_depth.h5")
    gt, depth, valid = rect.read("depth_gt"), sd.read("depth_stereo"), sd.read("valid")
    m = valid & (gt > 0)
    abs_rel = float(np.mean(np.abs(depth[m] - gt[m]) / gt[m]))
    print(f"stage SGBM at {W}x{H}: AbsRel {abs_rel:.4f}, coverage {m.sum() / (gt > 0).sum():.2f}")
    assert abs_rel < 0.08 and m.sum() > 0.5 * (gt > 0).sum()


def test_second_run_does_no_work(prepared, raw, caplog):
    cache, _ = prepared
    before = tree(cache)
    with caplog.at_level("INFO"):
        result = run(raw, cache)
    assert [o.state for o in result.outcomes] == ["cached"] * 5
    assert all(not o.ran for o in result.outcomes)
    assert sum("up to date" in r.getMessage() for r in caplog.records) == 5
    assert tree(cache) == before


def test_changing_a_param_reruns_that_stage_and_what_follows(prepared, raw, tmp_path):
    cache, _ = prepared
    work = tmp_path / "cache"
    shutil.copytree(cache, work)
    result = run(raw, work, "stages.optical_flow.params.dis.fb_beta=0.6")
    states = {o.stage: o.state for o in result.outcomes}
    assert states == {
        "rectify": "cached",
        "stereo_depth": "cached",
        "video_depth": "cached",
        "optical_flow": "done",
        "pack": "done",
    }
    rows = {r.stage: r.state for r in collect_status(compose(REPO / "configs", overrides(raw, work)))}
    assert rows["optical_flow"] == "cached" and rows["pack"] == "cached"


def test_a_corrupt_sequence_fails_alone(raw, tmp_path):
    bad_raw = tmp_path / "raw"
    shutil.copytree(raw, bad_raw)
    data = (bad_raw / "sequence_0001.npz").read_bytes()
    (bad_raw / "sequence_0001.npz").write_bytes(data[: len(data) // 2])  # truncated download
    cache = tmp_path / "cache"
    result = run(bad_raw, cache)
    assert not result.ok
    rect = result.get("synthetic", "rectify")
    assert rect.state == "failed" and list(rect.failed) == ["sequence_0001"] and rect.done == 1
    assert "sequence_0001.npz" in rect.failed["sequence_0001"]
    assert result.get("synthetic", "pack").state == "skipped"
    status = {r.stage: r for r in collect_status(compose(REPO / "configs", overrides(bad_raw, cache)))}
    assert "sequence_0001" in status["rectify"].cell and "1/2" in status["rectify"].cell


def test_missing_weights_fail_at_once_naming_the_file(raw, tmp_path):
    missing = tmp_path / "raft_large.pth"
    result = run(
        raw,
        tmp_path / "cache",
        "stages.optical_flow.params.backend=raft",
        f"stages.optical_flow.params.raft.weights={missing}",
    )
    assert not result.ok
    flow = result.get("synthetic", "optical_flow")
    assert flow.state == "failed" and str(missing) in flow.message
    assert not (tmp_path / "cache" / "synthetic" / "rectify").exists()  # failed before any work


@pytest.mark.slow
def test_sigkill_then_resume_gives_identical_manifests_and_shards(raw, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "pipeline", "prepare", "--configs-dir", str(REPO / "configs")]
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    proc = subprocess.Popen(
        [*cmd, *overrides(raw, killed)], env=env, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    marker = killed / "synthetic" / "optical_flow"
    deadline = time.time() + 120
    while time.time() < deadline and not list(marker.glob("*.partial/units/*.json")):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert list(marker.glob("*.partial")), "the run should have been killed inside optical_flow"
    for cache in (killed, clean):
        done = subprocess.run([*cmd, *overrides(raw, cache)], env=env, cwd=tmp_path, capture_output=True, text=True)
        assert done.returncode == 0, done.stdout + done.stderr
    assert tree(killed) == tree(clean)


def test_a_dataset_without_stereo_depth_packs_what_it_has(raw, tmp_path):
    """Optional inputs: pack reads stereo_depth only where the dataset lists it; flags follow the labels."""
    import webdataset as wds

    cache = tmp_path / "cache"
    result = run(
        raw,
        cache,
        "datasets.synthetic.stages=[rectify,optical_flow,video_depth,pack]",
        "stages.video_depth.params.backend=none",
    )
    assert result.ok and [o.stage for o in result.outcomes] == ["rectify", "optical_flow", "video_depth", "pack"]
    urls = sorted(glob.glob(str(final_dir(cache, "pack") / "*" / "*.tar")))
    sample = next(iter(wds.WebDataset(urls, shardshuffle=False).decode()))
    assert sample["meta.json"]["supervision"] == {"conf": True, "flow": True, "depth": False, "metric": True}
    assert "depth_pseudo.npy" not in sample and "depth.npy" in sample


def test_learned_weights_enter_the_key_and_device_does_not(raw, tmp_path):
    """The RAFT weights file's content is keyed (a retrained file reruns the stage); the device is not."""
    import torch
    from torchvision.models.optical_flow import raft_small

    from pipeline.keys import FileHashCache
    from pipeline.plan import plan_dataset

    weights = tmp_path / "raft_small.pth"
    torch.save(raft_small(weights=None).state_dict(), weights)

    def flow_key(*extra: str) -> str:
        cfg = compose(
            REPO / "configs",
            overrides(
                raw,
                tmp_path / "cache",
                "stages.optical_flow.params.backend=raft",
                "stages.optical_flow.params.raft.model=raft_small",
                f"stages.optical_flow.params.raft.weights={weights}",
                *extra,
            ),
        )
        plan = plan_dataset(cfg, cfg.datasets["synthetic"], FileHashCache(tmp_path / "hashes.json"))
        return plan.stages["optical_flow"].key

    key = flow_key()
    assert flow_key("stages.optical_flow.runtime.device=cuda", "stages.optical_flow.runtime.batch_size=16") == key
    state = torch.load(weights)
    next(iter(state.values())).add_(1.0)
    torch.save(state, weights)
    assert flow_key() != key


def test_only_prepare_renders_the_generated_dataset(tmp_path):
    from pipeline.keys import FileHashCache
    from pipeline.plan import plan_dataset

    raw = tmp_path / "raw" / "synthetic"
    tiny = ("datasets.synthetic.source.generate.sequences=1", "datasets.synthetic.source.generate.frames=2")
    cfg = compose(REPO / "configs", overrides(raw, tmp_path / "cache", *tiny))
    rows = collect_status(cfg)
    assert {r.cell for r in rows} == {"missing (not rendered yet)"}
    assert len(rows) == len(cfg.datasets["synthetic"].stages)
    assert not raw.exists()
    result = prepare(cfg, RunOptions(dry_run=True))
    assert not raw.exists() and not (tmp_path / "cache").exists()
    assert result.ok  # every stage "would run" once the dry run's announced render has happened
    dplan = plan_dataset(cfg, cfg.datasets["synthetic"], FileHashCache(tmp_path / "hashes.json"), materialize=True)
    assert dplan.units == ["sequence_0000"]
    assert sorted(p.name for p in raw.iterdir()) == [".render.lock", "generate.json", "sequence_0000.npz"]
