"""Clip reversal (`data.reverse_prob`): a reversed clip is exactly the clip `pack` writes for the reversed frames.

The reference is built by the real pipeline: one rigid synthetic sequence is stored twice as raw data, in its own
frame order and reversed, and both run through rectify / stereo / DIS flow / pseudo-depth / pack. Reversing a
clip of the forward sequence must then give, field by field, the matching clip of the reversed sequence.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from _train_shards import REPO

from endo3r.geometry.camera import PIXEL_CENTRE
from endo3r.training.data import (
    DataConfig,
    Endo3RDataModule,
    SeededMix,
    clip_id,
    collate,
    reverse_sample,
    sample_to_contract,
    train_pipeline,
)

W, H, FRAMES, CLIP, STEP = 80, 64, 7, 4, 3  # clips start at 0 and 3: the reversed clip of one is the other
STAGE_OVERRIDES = [
    f"stages.rectify.params.width={W}",
    f"stages.rectify.params.height={H}",
    f"stages.pack.params.clip_len={CLIP}",
    f"stages.pack.params.clip_step={STEP}",
    "stages.stereo_depth.params.sgbm.num_disparities=16",
]
RAW_KEYS = ("left", "right", "depth", "T_wc", "K", "timestamps", "K_left", "dist_left", "K_right", "dist_right")


@dataclass
class Packed:
    """Decoded pack samples of the forward and the reversed copy of one sequence, by first frame."""

    fwd: dict[int, dict]
    rev: dict[int, dict]


def _write_raw(path: Path, clip, order: np.ndarray) -> None:
    """The synthetic raw npz layout of `clip`'s frames in `order` (the members the adapter reads)."""
    arrays = {
        "left": clip.left[order],
        "right": clip.right[order],
        "depth": clip.depth[order],
        "T_wc": clip.T_wc[order],
        "K": clip.K,
        # a reversed recording still runs forward in time
        "timestamps": clip.timestamps,
        "fps": np.float64(clip.fps),
        "rectified": np.bool_(clip.rectified),
        "image_size": np.asarray(clip.stereo.image_size, np.int64),
    }
    for k in ("K_left", "dist_left", "K_right", "dist_right", "R", "T"):
        arrays[k] = np.asarray(getattr(clip.stereo, k), np.float64)
    np.savez(path, **arrays)


@pytest.fixture(scope="module")
def packed(tmp_path_factory) -> Packed:
    import webdataset as wds

    from endo3r.data.synthetic import SyntheticConfig, generate
    from pipeline import RunOptions, compose, prepare

    base = tmp_path_factory.mktemp("reverse")
    # rigid (no breathing, no instrument) so the GT flow is the reprojection of GT depth; fast enough for ~3 px flow
    clip = generate(
        SyntheticConfig(
            num_frames=FRAMES, width=W, height=H, seed=3, fps=5.0, speed_mm_s=30.0, deformation_mm=0.0, instrument=False
        )
    )
    raw = base / "raw"
    raw.mkdir()
    _write_raw(raw / "fwd.npz", clip, np.arange(FRAMES))
    _write_raw(raw / "rev.npz", clip, np.arange(FRAMES)[::-1])
    configs = base / "configs"
    shutil.copytree(REPO / "configs", configs)
    ds = yaml.safe_load((REPO / "configs" / "datasets" / "synthetic.yaml").read_text())
    ds["name"] = "revpair"
    ds["source"]["root"] = str(raw)
    ds["source"]["generate"] = None
    (configs / "datasets" / "revpair.yaml").write_text(yaml.safe_dump(ds))
    (configs / "mixes" / "revpair.yaml").write_text(yaml.safe_dump({"datasets": [{"name": "revpair", "weight": 1.0}]}))
    cache = base / "cache"
    result = prepare(compose(configs, ["mix=revpair", f"cache_root={cache}", *STAGE_OVERRIDES]), RunOptions())
    assert result.ok, [(o.stage, o.state, o.failed) for o in result.outcomes]
    urls = sorted(str(p) for p in (cache / "revpair" / "pack").glob("*/*/*.tar"))
    out: dict[str, dict[int, dict]] = {"fwd": {}, "rev": {}}
    for s in wds.WebDataset(urls, shardshuffle=False, empty_check=False).decode():
        out[s["meta.json"]["sequence"]][s["meta.json"]["frames"][0]] = s
    assert sorted(out["fwd"]) == sorted(out["rev"]) == [0, STEP]
    return Packed(out["fwd"], out["rev"])


def _rel(T_wc: np.ndarray) -> np.ndarray:
    """Camera-to-clip-frame-0 transforms inv(T_wc[0]) T_wc[t]: what the losses see of T_wc."""
    return np.linalg.inv(T_wc[0]) @ T_wc


def _gt_flow(depth: np.ndarray, K: np.ndarray, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """GT flow t -> t+1 of a rigid scene by reprojecting frame t's depth: (T-1, H, W, 2) px and validity."""
    h, w = depth.shape[1:]
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    flows, valid = [], []
    for t in range(depth.shape[0] - 1):
        X = rays * depth[t].astype(np.float64)[..., None]
        T_ji = np.linalg.inv(T_wc[t + 1]) @ T_wc[t]
        Y = X @ T_ji[:3, :3].T + T_ji[:3, 3]
        p = Y @ K.T
        z = p[..., 2]
        q = p[..., :2] / np.where(z > 0, z, 1.0)[..., None]
        flows.append(q - np.stack([u, v], -1))
        valid.append((depth[t] > 0) & (z > 0))
    return np.stack(flows), np.stack(valid)


def _with_gt_flow(sample: dict) -> dict:
    """`sample` with its DIS flows replaced by the exact GT flows of the rigid scene, in pack's convention."""
    s = dict(sample)
    depth, K, T_wc = s["depth.npy"].astype(np.float32), s["k.npy"], s["t_wc.npy"]
    fwd, valid_fwd = _gt_flow(depth, K, T_wc)
    # backward pairs: frame t+1 -> frame t on frame t+1's grid, one per forward pair, in the forward pair order
    bwd, valid_bwd = (a[::-1] for a in _gt_flow(depth[::-1], K, T_wc[::-1]))
    s.update({"flow_fwd.npy": fwd, "flow_bwd.npy": bwd, "flow_valid.npy": valid_fwd, "flow_valid_bwd.npy": valid_bwd})
    return s


# ---- (1) the reversed clip is the clip packed from the reversed frames -----------------------------------------


def test_reversed_clip_equals_the_clip_packed_from_the_reversed_frames(packed):
    T = CLIP
    for first in (0, STEP):
        fwd = packed.fwd[first]
        mine = reverse_sample(fwd)
        ref = packed.rev[FRAMES - 1 - (first + (T - 1))]  # original frames first..first+T-1 reversed
        assert mine["meta.json"]["frames"] == [FRAMES - 1 - f for f in ref["meta.json"]["frames"]]
        assert mine["meta.json"]["frames"] == fwd["meta.json"]["frames"][::-1]
        assert mine["meta.json"]["reversed"] is True and "reversed" not in fwd["meta.json"]
        for key in ("supervision", "depth_source", "dataset"):
            assert mine["meta.json"][key] == ref["meta.json"][key], key
        fields = sorted(k for k in ref if k.endswith(".npy") and k != "t_wc.npy")
        assert fields == sorted(k for k in mine if k.endswith(".npy") and k != "t_wc.npy")
        assert {"flow_fwd.npy", "flow_bwd.npy", "flow_valid.npy", "flow_valid_bwd.npy"} <= set(fields)
        for key in fields:
            assert mine[key].dtype == ref[key].dtype, key
            np.testing.assert_array_equal(mine[key], ref[key], err_msg=f"clip {first}: {key}")
        # T_wc: the world stays the forward sequence's frame 0, the reference's is the reversed sequence's frame 0;
        # relative to the clip's frame 0 (all the losses use) they agree
        np.testing.assert_allclose(_rel(mine["t_wc.npy"]), _rel(ref["t_wc.npy"]), atol=1e-6)
        np.testing.assert_array_equal(mine["t_wc.npy"], fwd["t_wc.npy"][::-1])
        # and the input sample is left as it was
        assert fwd["meta.json"]["frames"] == list(range(first, first + T))


def test_reversed_gt_flows_are_the_gt_flows_of_the_reversed_frames(packed):
    """Analytic: with exact GT flows in pack's convention (flow_bwd[t]: frame t+1 -> t on frame t+1's grid), the
    reversed clip's flows are the GT flows of the reversed frame sequence."""
    s = _with_gt_flow(packed.fwd[0])
    K = s["k.npy"]
    r = reverse_sample(s)
    want, want_valid = _gt_flow(r["depth.npy"].astype(np.float32), K, r["t_wc.npy"])
    np.testing.assert_allclose(r["flow_fwd.npy"], want, atol=1e-6)
    np.testing.assert_array_equal(r["flow_valid.npy"], want_valid)
    want_b, want_b_valid = (a[::-1] for a in _gt_flow(r["depth.npy"][::-1].astype(np.float32), K, r["t_wc.npy"][::-1]))
    np.testing.assert_allclose(r["flow_bwd.npy"], want_b, atol=1e-6)
    np.testing.assert_array_equal(r["flow_valid_bwd.npy"], want_b_valid)
    assert np.abs(want).mean() > 1.0  # the two directions differ by far more than the tolerance


def test_reversed_stored_flow_carries_new_frame_t_onto_new_frame_t_plus_1(packed):
    s = reverse_sample(packed.fwd[0])
    gt, gt_valid = _gt_flow(s["depth.npy"].astype(np.float32), s["k.npy"], s["t_wc.npy"])
    m = s["flow_valid.npy"] & gt_valid
    assert m.mean() > 0.4
    gt_mag = np.median(np.linalg.norm(gt, axis=-1)[m])
    assert gt_mag > 1.5  # enough motion for the direction to matter
    epe = np.median(np.linalg.norm(s["flow_fwd.npy"].astype(np.float64) - gt, axis=-1)[m])
    # what a reversal that forgot to swap directions would give: the old forward flow, re-ordered
    naive = packed.fwd[0]["flow_fwd.npy"][::-1].astype(np.float64)
    naive_epe = np.median(np.linalg.norm(naive - gt, axis=-1)[m])
    # DIS at 80x64 is coarse (median EPE about half the motion), but it points the right way, the naive one not
    assert epe < 0.75 * gt_mag and naive_epe > 2 * epe, (epe, naive_epe, gt_mag)


def test_reversing_twice_gives_the_clip_back(packed):
    fwd = packed.fwd[STEP]
    back = reverse_sample(reverse_sample(fwd))
    assert back["meta.json"]["reversed"] is False
    assert back["meta.json"]["frames"] == fwd["meta.json"]["frames"]
    for key in (k for k in fwd if k.endswith(".npy")):
        np.testing.assert_array_equal(back[key], fwd[key], err_msg=key)


def test_reverse_sample_refuses_what_it_cannot_reverse_exactly(packed):
    s = dict(packed.fwd[0])
    del s["flow_bwd.npy"]
    with pytest.raises(ValueError, match=r"fwd.*flow_fwd.npy but not flow_bwd.npy.*data.reverse_prob=0"):
        reverse_sample(s)
    s = {**packed.fwd[0], "extra.npy": np.zeros(3)}
    with pytest.raises(ValueError, match=r"no reversal rule for field\(s\) \['extra.npy'\]"):
        reverse_sample(s)
    s = {**packed.fwd[0], "flow_valid.npy": packed.fwd[0]["flow_valid.npy"][:1]}
    with pytest.raises(ValueError, match=r"flow_valid.npy has shape.*expected 3 frame pairs"):
        reverse_sample(s)


# ---- (2) the criterion is as happy with a reversed GT-perfect prediction as with the forward one ---------------


def _batch(sample: dict) -> dict:
    return collate([sample_to_contract(sample)])


def test_contract_of_the_reversed_clip_matches_the_reversed_reference(packed):
    from endo3r.losses.terms import gt_pointmaps

    mine = _batch(reverse_sample(packed.fwd[0]))
    ref = _batch(packed.rev[STEP])
    for key in ("rgb", "K", "depth", "depth_valid", "flow_fwd", "flow_valid", "depth_pseudo", "depth_pseudo_valid"):
        assert torch.equal(mine[key], ref[key]), key
    assert all(torch.equal(mine["sup"][f], ref["sup"][f]) for f in ref["sup"])
    gm, vm = gt_pointmaps(mine["depth"], mine["depth_valid"], mine["K"], mine["T_wc"])
    gr, vr = gt_pointmaps(ref["depth"], ref["depth_valid"], ref["K"], ref["T_wc"])
    assert torch.equal(vm, vr)
    torch.testing.assert_close(gm, gr, atol=1e-3, rtol=1e-5)


def _perfect(batch: dict) -> dict:
    from endo3r.losses.terms import gt_pointmaps

    pts, _ = gt_pointmaps(batch["depth"], batch["depth_valid"], batch["K"], batch["T_wc"])
    return {"pts3d_world": pts, "conf": torch.full(pts.shape[:-1], 2.0)}


def test_conf_loss_of_a_reversed_gt_prediction_is_as_low_as_forward(packed):
    from endo3r.losses import Criterion

    crit = Criterion({"conf": 1.0, "flow": 0.0, "depth": 0.0}, principal_point=PIXEL_CENTRE)
    fwd = _batch(packed.fwd[0])
    rev = _batch(reverse_sample(packed.fwd[0]))
    pred_fwd = _perfect(fwd)
    floor = -crit.alpha * math.log(2.0)  # conf * 0 - alpha log conf
    loss_fwd, _ = crit(pred_fwd, fwd)
    # the reversed clip's prediction, made from the forward one alone: the frames in reverse order, moved into the
    # coordinates of the old last frame (the reversed clip's frame 0)
    T0_last = torch.linalg.inv(fwd["T_wc"][0, 0].double()) @ fwd["T_wc"][0, -1].double()
    to_last = torch.linalg.inv(T0_last)
    p = pred_fwd["pts3d_world"].flip(1).double()
    p = (p @ to_last[:3, :3].T + to_last[:3, 3]).float()
    p = torch.where(rev["depth_valid"][..., None], p, torch.zeros_like(p))
    loss_rev, _ = crit({"pts3d_world": p, "conf": pred_fwd["conf"]}, rev)
    assert float(loss_fwd) == pytest.approx(floor, abs=1e-4)
    assert float(loss_rev) == pytest.approx(floor, abs=1e-4)
    # control: the forward prediction against the reversed labels is far from the floor
    wrong, _ = crit(pred_fwd, rev)
    assert float(wrong) > floor + 0.1


def _flow_losses(crit, sample: dict) -> tuple[float, float, float, int]:
    """L_Dflow at GT geometry of the forward clip, its reversal, and a reversal that forgot to swap the flow
    directions; and the reversal's valid-pixel count."""
    fwd = _batch(sample)
    rev = _batch(reverse_sample(sample))
    loss_fwd, _ = crit(_perfect(fwd), fwd)
    loss_rev, d_rev = crit(_perfect(rev), rev)
    bad = {**rev, "flow_fwd": fwd["flow_fwd"].flip(1), "flow_valid": fwd["flow_valid"].flip(1)}
    loss_bad, _ = crit(_perfect(rev), bad)
    return float(loss_fwd), float(loss_rev), float(loss_bad), d_rev["flow/n"]


def test_flow_loss_of_reversed_gt_geometry_is_as_low_as_forward(packed):
    from endo3r.losses import Criterion

    crit = Criterion({"conf": 0.0, "flow": 1.0, "depth": 0.0}, principal_point=PIXEL_CENTRE)
    # exact GT flow: both directions reach the analytic floor (0 px up to the bilinear sampling of the pointmaps)
    fwd, rev, bad, n = _flow_losses(crit, _with_gt_flow(packed.fwd[0]))
    assert n > 0.5 * (CLIP - 1) * H * W
    assert fwd < 0.05 and rev < 0.05, (fwd, rev)
    assert bad > 1.0, bad
    # the pack's DIS flow: whatever its error costs forward, it costs about the same reversed
    fwd, rev, bad, _ = _flow_losses(crit, packed.fwd[0])
    assert rev < 1.5 * fwd + 0.1 and bad > 2 * rev, (fwd, rev, bad)


# ---- (3) in the training pipeline: rate, reproducibility, validation untouched, config errors -------------------


def datamodule(shards, **data) -> Endo3RDataModule:
    cfg = {"num_workers": 0, "batch_size": 2, "samples_per_epoch": 4, "prepare_overrides": shards.overrides, **data}
    return Endo3RDataModule("synthetic", str(shards.cache), DataConfig(**cfg), shards.configs)


def _draws(dm: Endo3RDataModule, p: float, n: int, epoch: int = 0) -> list[tuple[str, bool]]:
    """(clip id, reversed) of the first `n` training clips of rank 0 in `epoch` with reverse_prob `p`."""
    pipe = train_pipeline(dm.sources, dataclasses.replace(dm.cfg, reverse_prob=p, samples_per_epoch=n))
    pipe.mix.set_epoch(epoch)
    return [(clip_id(m), bool(m.get("reversed", False))) for b in pipe for m in b["meta"]]


def test_reversal_rate_follows_p_reproducibly_without_changing_the_clips_drawn(shards):
    dm = datamodule(shards)
    dm.setup()
    n = 160
    draws = _draws(dm, 0.5, n)
    rate = sum(r for _, r in draws) / n
    assert abs(rate - 0.5) < 4 * math.sqrt(0.25 / n), rate
    assert _draws(dm, 0.5, n) == draws  # same seed and epoch: the same clips reversed
    assert [r for _, r in _draws(dm, 0.5, n, epoch=1)] != [r for _, r in draws]
    # the reversal stream is separate: the same clips in the same order whatever reverse_prob is
    assert [c for c, _ in _draws(dm, 0.0, n)] == [c for c, _ in draws]
    low = _draws(dm, 0.2, n)
    assert abs(sum(r for _, r in low) / n - 0.2) < 4 * math.sqrt(0.16 / n)
    # one uniform draw per clip: every clip reversed at p = 0.2 is reversed at p = 0.5 too
    assert all(r5 for (_, r2), (_, r5) in zip(low, draws, strict=True) if r2)
    assert not any(r for _, r in _draws(dm, 0.0, 20)) and all(r for _, r in _draws(dm, 1.0, 20))


def test_a_reversed_training_item_is_its_stored_clip_reversed(shards):
    import webdataset as wds

    dm = datamodule(shards, reverse_prob=1.0)
    dm.setup()
    (source,) = dm.sources
    stored = {}
    for s in wds.WebDataset(source.train_urls, shardshuffle=False, empty_check=False).decode():
        stored[clip_id(s["meta.json"])] = s
    batch = next(iter(dm.train_dataloader()))
    for b, meta in enumerate(batch["meta"]):
        assert meta["reversed"] is True
        want = sample_to_contract(reverse_sample(stored[clip_id(meta)]))
        for key in ("rgb", "T_wc", "depth", "flow_fwd", "flow_valid", "depth_pseudo", "depth_pseudo_valid"):
            assert torch.equal(batch[key][b], want[key]), key
        stored_frames = stored[clip_id(meta)]["meta.json"]["frames"]
        assert meta["frames"] == stored_frames[::-1]


def test_validation_clips_are_never_reversed(shards):
    dm = datamodule(shards, reverse_prob=1.0, val_batches=0)
    metas = [m for loader in dm.val_dataloader() for b in loader for m in b["meta"]]
    assert metas and not any(m.get("reversed", False) for m in metas)
    assert all(m["frames"] == sorted(m["frames"]) for m in metas)


@pytest.mark.parametrize("bad", [-0.1, 1.5, float("nan"), "often"])
def test_reverse_prob_outside_0_1_names_the_config_key(bad):
    with pytest.raises(ValueError, match=r"data\.reverse_prob"):
        DataConfig(reverse_prob=bad)
    with pytest.raises(ValueError, match=r"data\.reverse_prob"):
        SeededMix([_source()], [1.0], 0, 0, reverse_prob=bad)


def test_training_config_composition_sets_reverse_prob():
    from endo3r.training.train import compose

    assert compose(["exp=other"]).data.reverse_prob == 0.5  # default.yaml: the released code's sampling
    for exp in ("demo", "demo160", "selfsup_demo", "debug"):  # recorded results stay reproducible
        assert compose([f"exp={exp}"]).data.reverse_prob == 0.0, exp
    with pytest.raises(ValueError, match=r"data\.reverse_prob.*2"):
        compose(["data.reverse_prob=2"])


def _source():
    from endo3r.training.data import PackSource

    return PackSource("d", 1.0, ["unused.tar"], [], {"unused.tar": 1})
