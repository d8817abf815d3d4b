"""EndoDAC's per-frame depth protocol at the GT's resolution, and its dataset crops (endo3r.evaluation)."""

import dataclasses
import json
import math

import cv2
import numpy as np
import pytest

from endo3r.backends.rectify import DEPTH_NEAREST, crop_resize
from endo3r.data import open_dataset
from endo3r.data.layouts import write_layout
from endo3r.data.schema import DataError
from endo3r.data.synthetic import SyntheticConfig, generate, save_npz
from endo3r.evaluation.crops import INPUT_CROPS, CropDoesNotFit, input_crop_for, sequence_number
from endo3r.evaluation.evaluate import FramePrediction, SequencePrediction, evaluate_sequences, open_eval_dataset
from endo3r.evaluation.metrics import DEPTH_METRICS
from endo3r.evaluation.protocols import FrameAccumulator, evaluate_sequence, get_protocol, gt_window
from endo3r.evaluation.report import collect_rows

RNG = np.random.default_rng(7)


def _errors(gt, pred):
    """Monodepth2 / EndoDAC `compute_errors`, written out from its formulas (notes/data.md §3.1)."""
    thresh = np.maximum(gt / pred, pred / gt)
    return {
        "abs_rel": np.mean(np.abs(gt - pred) / gt),
        "sq_rel": np.mean((gt - pred) ** 2 / gt),
        "rmse": np.sqrt(np.mean((gt - pred) ** 2)),
        "rmse_log": np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2)),
        "delta1": np.mean(thresh < 1.25),
        "delta2": np.mean(thresh < 1.25**2),
        "delta3": np.mean(thresh < 1.25**3),
    }


def _endodac_reference(pred_depths, gt_depths, min_depth=1e-3, max_depth=150.0):
    """EndoDAC `evaluate_depth.py`, step by step: disparity resized to the GT (cv2 default = bilinear), inverted,
    GT mask, per-frame median ratio, clamp, metrics, mean over frames."""
    errors = []
    for pred_depth, gt in zip(pred_depths, gt_depths):
        gt_h, gt_w = gt.shape
        pred_disp = cv2.resize(1.0 / pred_depth, (gt_w, gt_h))
        pred = 1.0 / pred_disp
        mask = np.logical_and(gt > min_depth, gt < max_depth)
        p, g = pred[mask], gt[mask]
        p = p * (np.median(g) / np.median(p))
        p[p < min_depth] = min_depth
        p[p > max_depth] = max_depth
        errors.append(_errors(g, p))
    return {k: float(np.mean([e[k] for e in errors])) for k in DEPTH_METRICS}


def _frames(n=3):
    """GT at 160x128 with invalid pixels (0 and beyond the cap) and a smooth 80x64 prediction (another scale)."""
    gts, preds = [], []
    for _ in range(n):
        v, u = np.mgrid[0:128, 0:160].astype(np.float64)
        gt = 40.0 + 0.3 * u + 0.2 * v + RNG.normal(0.0, 2.0, (128, 160))
        gt[RNG.random(gt.shape) < 0.05] = 0.0
        gt[:6, :] = 170.0  # beyond the 150 mm cap: not scored
        pv, pu = np.mgrid[0:64, 0:80].astype(np.float64)
        pred = 0.01 * (40.0 + 0.6 * pu + 0.45 * pv) * RNG.uniform(0.9, 1.1, (64, 80))
        pred[3, 7] = 1e6  # after the median scale far beyond 150: clamped
        gts.append(gt)
        preds.append(pred)
    return preds, gts


def test_per_frame_median_at_gt_resolution_matches_the_endodac_reference():
    preds, gts = _frames()
    ref = _endodac_reference(preds, gts)
    res = evaluate_sequence(preds, gts, "per_frame_median")
    assert res.frames == 3 and res.coverage == 1.0
    for k in DEPTH_METRICS:
        assert res.metrics[k] == pytest.approx(ref[k], rel=1e-12, abs=1e-15), k
    # the old way (GT resized nearest to the prediction's 80x64 grid) is a different number
    small = [cv2.resize(g, (80, 64), interpolation=cv2.INTER_NEAREST) for g in gts]
    on_pred = evaluate_sequence(preds, small, get_protocol("per_frame_median", overrides={"score_at": "prediction"}))
    assert abs(on_pred.metrics["abs_rel"] - ref["abs_rel"]) > 1e-4
    # EndoDAC resizes float32 disparities: the difference is far below the 3 decimals it prints
    ref32 = _endodac_reference([p.astype(np.float32) for p in preds], gts)
    assert res.metrics["rmse"] == pytest.approx(ref32["rmse"], rel=1e-5)
    # C3VD's cap: 100 mm
    c3vd = evaluate_sequence(preds, gts, get_protocol("per_frame_median", dataset="c3vd"))
    assert c3vd.metrics["abs_rel"] == pytest.approx(_endodac_reference(preds, gts, max_depth=100.0)["abs_rel"])


def test_a_centre_cropped_prediction_scores_only_its_window():
    gt = np.full((128, 160), 50.0)
    gt[:, :16] = gt[:, 144:] = 7.0  # outside the 1:1 window of a 64x64 prediction: would be badly wrong if scored
    pred = np.full((64, 64), 20.0)
    res = evaluate_sequence([pred], [gt], "per_frame_median")
    assert res.metrics["abs_rel"] < 1e-12 and res.scales == [pytest.approx(2.5)]
    assert res.gt_pixels == 128 * 160 and res.scored_pixels == 128 * 128
    assert res.coverage == pytest.approx(128 / 160)
    # a predictor that stretched the whole frame (EndoDAC's own loader) covers all of it
    stretched = evaluate_sequence([pred], [gt], "per_frame_median", fit="resize")
    assert stretched.coverage == 1.0 and stretched.metrics["abs_rel"] > 0.1


@pytest.mark.parametrize(
    ("gt_hw", "crop_hw"), [((128, 160), (128, 128)), ((100, 157), (100, 133)), ((161, 100), (75, 100))]
)
def test_gt_window_is_the_crop_of_crop_resize(gt_hw, crop_hw):
    # crop_hw has the crop's own size, so crop_resize only crops and its output shows which pixels it kept
    grid = np.arange(gt_hw[0] * gt_hw[1], dtype=np.float64).reshape(gt_hw)
    y0, y1, x0, x1 = gt_window(gt_hw, crop_hw)
    np.testing.assert_array_equal(crop_resize(grid, crop_hw, DEPTH_NEAREST), grid[y0:y1, x0:x1])


def test_a_missing_prediction_is_counted_and_spread_like_bilinear_does():
    gt = np.full((8, 8), 30.0)
    pred = np.full((4, 4), 3.0)
    pred[0, 0] = np.nan
    res = evaluate_sequence([pred], [gt], "per_frame_median")
    # cv2 bilinear x2: GT pixels 0..1 of each axis sample only source pixel 0, pixel 2 blends it in: 3x3 unscored
    assert res.scored_pixels == 64 - 9 and res.metrics["abs_rel"] < 1e-12
    with pytest.raises(ValueError, match="score_at"):
        FrameAccumulator("released")
    with pytest.raises(ValueError, match="per-frame alignment"):
        get_protocol("released", overrides={"score_at": "gt", "size_hw": None})


def test_crop_facts_and_their_errors():
    hamlyn = INPUT_CROPS["endodac"]["hamlyn"].crop
    assert input_crop_for("endodac", "hamlyn", "rectified14") == hamlyn
    assert input_crop_for("endodac", "hamlyn", "rectified13") is None
    assert input_crop_for("endodac", "scared", "dataset8_keyframe1") is None
    assert input_crop_for("none", "hamlyn", "rectified20") is None
    assert sequence_number("rectified07") == 7
    with pytest.raises(DataError, match="ending in its number"):
        input_crop_for("endodac", "hamlyn", "rectified")
    with pytest.raises(ValueError, match="input_crop"):
        input_crop_for("endodak", "hamlyn", "rectified14")
    with pytest.raises(CropDoesNotFit, match="288-row"):  # what evaluate reads as this crop's failure alone
        hamlyn.apply(np.zeros((300, 600, 3), np.uint8), None, "x.jpg")
    with pytest.raises(CropDoesNotFit, match="smaller"):
        hamlyn.apply(np.zeros((288, 500, 3), np.uint8), None, "x.jpg")
    # C3VD: image box (200, 180, 1150, 900) and depth [180:900, 200:1150] of the raw 1350x1080 frames
    rows, cols = np.mgrid[0:1080, 0:1350]
    image = np.stack([rows % 256, cols % 256, (cols // 256)], axis=-1).astype(np.uint8)
    depth = (rows * 10000 + cols).astype(np.float64)
    c3vd = input_crop_for("endodac", "c3vd", "trans_t1_a")
    img, dep = c3vd.apply(image, depth, "c3vd frame")
    assert img.shape == (720, 950, 3) and dep.shape == (720, 950)
    assert dep[0, 0] == 180 * 10000 + 200 and dep[-1, -1] == 899 * 10000 + 1149
    np.testing.assert_array_equal(img, image[180:900, 200:1150])


@pytest.fixture(scope="module")
def hamlyn_root(tmp_path_factory):
    """rectified05 and rectified14, the same 2-frame 288x600 clip with depth that encodes its column (mm)."""
    root = tmp_path_factory.mktemp("hamlyn")
    clip = generate(SyntheticConfig(num_frames=2, width=600, height=288, rig="rectified", texture_face_px=32, seed=1))
    cols = np.arange(600, dtype=np.float32)
    depth = np.broadcast_to(20.0 + cols // 5, (2, 288, 600)).copy()  # 20 .. 139 mm, whole mm (uint16 exact)
    depth[:, :, 300] = 0.0  # a column of unknown depth
    clip = dataclasses.replace(clip, depth=depth)
    for index in (5, 14):
        write_layout(clip, "hamlyn", root, index=index)
    return root, depth


class _RecordingOracle:
    """Streams GT x 2 at the size of each frame it is fed, one frame behind, recording what it saw."""

    size_hw = (288, 410)

    def __init__(self, depth):
        self.depth = depth
        self.seen = []

    def stream(self, images):
        prev = None
        for t, image in enumerate(images):
            self.seen.append(image.copy())
            offset = 180 if image.shape[1] == 410 else 0  # the oracle knows where the crop took its columns
            d = np.where(self.depth[t] > 0, self.depth[t], 77.0)[:, offset : offset + image.shape[1]] * 2.0
            if prev is not None:
                yield prev
            prev = FramePrediction(depth=d, T_wc=np.eye(4))
        yield prev


def test_hamlyn_crop_applies_to_sequences_above_13_only(hamlyn_root):
    root, depth = hamlyn_root
    seqs = open_eval_dataset("hamlyn", str(root))
    assert [s.id for s in seqs] == ["rectified05", "rectified14"]
    oracle = _RecordingOracle(depth)
    report = evaluate_sequences(seqs, oracle, "per_frame_median", dataset="hamlyn")
    shapes = [im.shape for im in oracle.seen]
    assert shapes == [(288, 600, 3)] * 2 + [(288, 410, 3)] * 2
    raw_left = cv2.cvtColor(cv2.imread(str(root / "rectified14" / "image01" / "0000000001.jpg")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(oracle.seen[3], raw_left[0:288, 180:590])
    s05, s14 = (report["sequences"][k]["depth"]["per_frame_median"] for k in ("rectified05", "rectified14"))
    assert s05["input_crop"] is None and s14["input_crop"]["depth_cols"] == [180, 590]
    assert s14["input_hw"] == [288, 410] and s05["input_hw"] == [288, 600]
    # the depth the GT was cropped to is exactly the one the oracle predicted from: zero error, every pixel scored
    for s in (s05, s14):
        assert s["frames"] == 2 and s["coverage"] == 1.0 and s["metrics"]["abs_rel"] < 1e-12
        assert s["scales"] == [pytest.approx(0.5)] * 2
    # with a protocol that does not crop, sequence 14 is predicted twice (uncropped first: its cameras score pose)
    oracle2 = _RecordingOracle(depth)
    evaluate_sequences(seqs, oracle2, ["released", "per_frame_median"], dataset="hamlyn")
    assert [im.shape[1] for im in oracle2.seen] == [600, 600, 600, 600, 410, 410]


def test_streaming_and_whole_sequence_predictors_score_alike(hamlyn_root):
    root, depth = hamlyn_root
    (seq,) = open_dataset("hamlyn", root, {"sequences": ["rectified14"]})

    class _Whole(_RecordingOracle):
        def __call__(self, images):
            frames = list(self.stream(images))
            return SequencePrediction(
                depth=np.stack([f.depth for f in frames]), T_wc=np.stack([f.T_wc for f in frames])
            )

    whole = _Whole(depth)
    whole_only = type("W", (), {"size_hw": whole.size_hw, "__call__": lambda self, im: whole(im)})()
    a = evaluate_sequences([seq], _RecordingOracle(depth), "per_frame_median", dataset="hamlyn")
    b = evaluate_sequences([seq], whole_only, "per_frame_median", dataset="hamlyn")
    assert a["overall"]["depth"] == b["overall"]["depth"]


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic_raw")
    save_npz(generate(SyntheticConfig(num_frames=4, width=96, height=64, texture_face_px=32, seed=5)), root / "s.npz")
    return root


def test_released_numbers_unchanged(synthetic_root):
    """`released` = 320x256 nearest, one median per sequence, caps in metres, on the GT cropped and resized like the
    prediction (as before): checked against the protocol written out by hand."""
    clip = np.load(synthetic_root / "s.npz")
    gt_depth = clip["depth"]

    class _Noisy:
        size_hw = (48, 64)

        def __call__(self, images):
            n = sum(1 for _ in images)
            rng = np.random.default_rng(0)
            d = [
                crop_resize(g, self.size_hw, DEPTH_NEAREST) * 3.0 * rng.uniform(0.8, 1.2, self.size_hw)
                for g in gt_depth[:n]
            ]
            return SequencePrediction(depth=np.stack(d), T_wc=clip["T_wc"][:n])

    seqs = open_eval_dataset("synthetic", str(synthetic_root))
    alone = evaluate_sequences(seqs, _Noisy(), "released", dataset="synthetic")["overall"]["depth"]["released"]
    together = evaluate_sequences(seqs, _Noisy(), "all", dataset="synthetic")["overall"]["depth"]["released"]
    assert alone == together
    preds = _Noisy()(iter(range(4))).depth
    lo, hi = 1e-4 * 1000.0, 100.0 * 1000.0
    p = [cv2.resize(x, (320, 256), interpolation=cv2.INTER_NEAREST).astype(np.float64) for x in preds]
    g = [
        cv2.resize(crop_resize(x, (48, 64), DEPTH_NEAREST), (320, 256), interpolation=cv2.INTER_NEAREST).astype(
            np.float64
        )
        for x in gt_depth
    ]
    masks = [(gg > lo) & (gg < hi) for gg in g]
    ratio = np.median(np.concatenate([gg[m] for gg, m in zip(g, masks)])) / np.median(
        np.concatenate([pp[m] for pp, m in zip(p, masks)])
    )
    ref = [_errors(gg[m], np.clip(pp[m] * ratio, lo, hi)) for pp, gg, m in zip(p, g, masks)]
    for k in DEPTH_METRICS:
        assert alone[k] == pytest.approx(float(np.mean([r[k] for r in ref])), rel=1e-9), k
    assert alone["coverage"] == 1.0 and alone["frames"] == 4 and not math.isnan(alone["abs_rel"])


def test_a_crop_that_does_not_fit_the_frames_fails_its_protocol_alone(tmp_path):
    # a resized copy of C3VD: EndoDAC's box (rows 180:900, columns 200:1150) cannot apply to 64x96 frames
    clip = generate(SyntheticConfig(num_frames=3, width=96, height=64, texture_face_px=32, seed=2))
    write_layout(clip, "c3vd", tmp_path, index=1)
    seqs = open_eval_dataset("c3vd", str(tmp_path))

    class _Flat:
        size_hw = (48, 64)

        def __call__(self, images):
            n = sum(1 for _ in images)
            return SequencePrediction(depth=np.full((n, 48, 64), 50.0), T_wc=np.stack([np.eye(4)] * n))

    report = evaluate_sequences(seqs, _Flat(), "all", dataset="c3vd")
    why = (
        "protocol(s) ['per_frame_median'] not scored: the endodac input crop does not fit "
        f"({tmp_path / 'seq1'}: sequence 'seq1' frame 0: image is 64x96 (HxW), smaller than the crop's rows "
        "(180, 900) / columns (200, 1150))"
    )
    assert report["failed"] == {} and report["depth_failed"] == {"seq1": {"per_frame_median": why}}
    depth = report["sequences"]["seq1"]["depth"]
    assert sorted(depth) == ["released", "scale_shift_disparity"] and depth["released"]["frames"] == 3
    assert report["overall"]["depth"]["per_frame_median"]["frames"] == 0
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "summary.json").write_text(json.dumps({**report, "config": {"dataset": "c3vd"}}))
    # the report daggers the run under the protocol that left the sequence out, not under the others
    assert collect_rows([tmp_path / "run"], protocol="per_frame_median")[0].failed == ["seq1"]
    assert collect_rows([tmp_path / "run"], protocol="released")[0].failed == []
    # with no other protocol to score, the sequence fails, with the same message
    with pytest.raises(DataError, match=r"every sequence failed: .*endodac input crop does not fit \(.*64x96"):
        evaluate_sequences(seqs, _Flat(), "per_frame_median", dataset="c3vd")
