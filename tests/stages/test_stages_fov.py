"""The field of view through data preparation: a synthetic clip with a scope's image circle (black, noisy surround)
goes through rectify, stereo_depth, optical_flow, video_depth (stereo labels) and pack; rectify's `valid_area`
matches the generator's ground-truth circle moved to the working grid, and no label survives outside it."""

from __future__ import annotations

import io
import logging
import tarfile

import cv2
import numpy as np
import pytest

from endo3r.backends.h5io import FramesH5, FramesH5Writer
from endo3r.backends.rectify import Rectifier, RectifyParams
from endo3r.data import open_dataset
from endo3r.data.synthetic import SyntheticConfig, generate, save_npz
from pipeline import UnitContext, UpstreamUnit
from stages import optical_flow, pack, rectify, stereo_depth, video_depth

RAW_W, RAW_H, FRAMES = 160, 128, 5
W, H = 128, 96  # working size differs from the raw one, so the mask really has to be moved
CFG = SyntheticConfig(
    num_frames=FRAMES,
    width=RAW_W,
    height=RAW_H,
    texture_face_px=64,
    vessel_trees=8,
    seed=4,
    fov_radius=0.7,
    noise_photons=1000.0,
    read_noise_dn=2.0,
    jpeg_quality=85,
)
LOG = logging.getLogger(__name__)


def _run(stage, params, out_dir, inputs, runtime=None) -> UpstreamUnit:
    out_dir.mkdir(parents=True)
    ctx = UnitContext("synthetic", "sequence_0004", params, runtime, out_dir, inputs, LOG)
    info = stage.run_unit(ctx)
    files = {p.name: p for p in out_dir.iterdir()}
    return UpstreamUnit(dir=out_dir, files=files, info=info)


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    root = tmp_path_factory.mktemp("fov")
    clip = generate(CFG)
    save_npz(clip, root / "raw" / "sequence_0004.npz")
    (seq,) = open_dataset("synthetic_npz", root / "raw", {})
    ups = {"raw": seq}
    ups["rectify"] = _run(rectify, rectify.Params(width=W, height=H), root / "rectify", {"raw": seq})
    ups["stereo_depth"] = _run(
        stereo_depth, stereo_depth.Params(), root / "stereo_depth", ups, stereo_depth.Runtime(threads=1)
    )
    ups["optical_flow"] = _run(
        optical_flow, optical_flow.Params(), root / "optical_flow", ups, optical_flow.Runtime(threads=1)
    )
    ups["video_depth"] = _run(
        video_depth, video_depth.Params(backend="stereo"), root / "video_depth", ups, video_depth.Runtime()
    )
    pk = pack.Params(clip_len=2, clip_step=1)
    ups["pack"] = _run(pack, pk, root / "pack", ups)
    # The ground-truth circle moved to the working grid the same way the images are: through the rectifier.
    rect = Rectifier(seq.stereo, RectifyParams(width=W, height=H))
    gt = rect.rectify_image(clip.fov_mask.astype(np.uint8) * 255, "left") >= 128
    return ups, gt, clip


def _h5(up: UpstreamUnit, name: str) -> FramesH5:
    return FramesH5(up.files[f"{name}.h5"])


def test_rectify_valid_area_is_the_field_of_view(prepared):
    ups, gt, _ = prepared
    area = _h5(ups["rectify"], "rectify").read("valid_area", 0)
    assert area.shape == (H, W) and area.dtype == bool
    iou = (area & gt).sum() / (area | gt).sum()
    print(f"rectify valid_area IoU with the GT circle: {iou:.4f}")
    assert iou > 0.95, iou
    assert 0.3 < gt.mean() < 0.95  # the circle really cuts the frame
    assert ups["rectify"].info["fov_fraction"] == pytest.approx(area.mean(), abs=0.01)


def test_no_flow_label_outside_the_field_of_view(prepared):
    ups, _, _ = prepared
    area = _h5(ups["rectify"], "rectify").read("valid_area", 0)
    flow = _h5(ups["optical_flow"], "optical_flow")
    for name in ("valid_fwd", "valid_bwd"):
        valid = flow.read(name)
        assert valid.shape == (FRAMES - 1, H, W)
        assert not valid[:, ~area].any(), name
        assert valid[:, area].mean() > 0.5, name  # the inside still has labels
    # Targets too: every valid forward correspondence lands inside the area.
    fwd, valid = flow.read("flow_fwd").astype(np.float32), flow.read("valid_fwd")
    v, u = np.nonzero(valid[0])
    tu = np.clip(np.rint(u + fwd[0, v, u, 0]).astype(int), 0, W - 1)
    tv = np.clip(np.rint(v + fwd[0, v, u, 1]).astype(int), 0, H - 1)
    assert area[tv, tu].mean() > 0.999


def test_no_depth_label_outside_the_field_of_view(prepared):
    ups, _, _ = prepared
    area = _h5(ups["rectify"], "rectify").read("valid_area", 0)
    vd = _h5(ups["video_depth"], "video_depth")
    valid = vd.read("valid")
    assert not valid[:, ~area].any() and valid[:, area].mean() > 0.3
    # The label median is over the masked values: it is 1 there.
    labels = vd.read("depth_pseudo").astype(np.float32)
    assert abs(float(np.median(labels[valid])) - 1.0) < 1e-3
    assert not _h5(ups["stereo_depth"], "stereo_depth").read("valid")[:, ~area].any()


def test_packed_depth_is_zero_outside_the_field_of_view(prepared):
    ups, _, _ = prepared
    area = _h5(ups["rectify"], "rectify").read("valid_area", 0)
    gt = _h5(ups["rectify"], "rectify").read("depth_gt")
    assert (gt[:, ~area] > 0).mean() > 0.9  # the generator's depth exists out there: pack must remove it
    (shard,) = [p for name, p in ups["pack"].files.items() if name.endswith(".tar")]
    depths = {}
    with tarfile.open(shard) as tar:
        for member in tar.getmembers():
            if member.name.endswith(".depth.npy"):
                start = int(member.name[: -len(".depth.npy")].rsplit("/", 1)[1])
                depths[start] = np.load(io.BytesIO(tar.extractfile(member).read()))
    assert sorted(depths) == list(range(FRAMES - 1))  # clips of 2 frames starting at every frame
    for s, d in depths.items():
        assert not d[:, ~area].any(), s
        np.testing.assert_array_equal(d[:, area], gt[s : s + 2][:, area].astype(np.float16))  # untouched inside


def test_fov_off_keeps_every_pixel_and_bad_params_name_the_key(prepared, tmp_path):
    ups, _, _ = prepared
    seq = ups["raw"]
    off = _run(rectify, rectify.Params(width=W, height=H, fov=False), tmp_path / "off", {"raw": seq})
    # Off: only the rectifier's coverage (alpha 0 keeps valid pixels only) remains.
    assert _h5(off, "rectify").read("valid_area", 0).all() and off.info["fov_fraction"] == 1.0
    with pytest.raises(ValueError, match="stages.rectify.params.*blur_px"):
        _run(rectify, rectify.Params(width=W, height=H, blur_px=4), tmp_path / "bad", {"raw": seq})


def test_old_rectify_files_without_valid_area_mean_all_inside(tmp_path):
    """optical_flow and video_depth on a hand-made rectify file with no valid_area: nothing extra is masked."""
    rng = np.random.default_rng(0)
    frames = rng.integers(40, 220, (3, 32, 48, 3), dtype=np.uint8)
    folder = tmp_path / "rectify"
    with FramesH5Writer(folder / "rectify.h5") as w:
        w.append("left", frames)
    up = UpstreamUnit(dir=folder, files={"rectify.h5": folder / "rectify.h5"}, info={})
    got = _run(optical_flow, optical_flow.Params(), tmp_path / "flow", {"rectify": up}, optical_flow.Runtime())
    assert got.info["n_frames"] == 3
    assert video_depth.valid_area(UnitContext("t", "u", None, None, tmp_path, {"rectify": up}, LOG)) is None


def test_within_area_checks_source_and_target():
    area = np.zeros((6, 8), bool)
    area[:, :4] = True
    valid = np.ones((6, 8), bool)
    flow = np.zeros((6, 8, 2), np.float32)
    flow[..., 0] = 2.0  # everything moves 2 px right
    got = optical_flow.within_area(valid, flow, area)
    expected = np.zeros((6, 8), bool)
    expected[:, :2] = True  # columns 0, 1 land on 2, 3 (inside); 2, 3 land on 4, 5 (outside); 4+ start outside
    np.testing.assert_array_equal(got, expected)
    flow[..., 0] = 1.4  # column 2 lands at 3.4: coverage 0.6 >= 0.5 (inside); column 3 at 4.4: 0
    np.testing.assert_array_equal(optical_flow.within_area(valid, flow, area)[0], [1, 1, 1, 0, 0, 0, 0, 0])


def test_a_generated_dataset_renders_the_configured_realism_and_refuses_mixed_settings(tmp_path):
    from stages import GenerateConfig, generate_synthetic, make_source

    root = tmp_path / "synthetic"
    gen = GenerateConfig(sequences=1, frames=2, width=64, height=48, realism={"fov_radius": 0.6})
    (path,) = generate_synthetic(root, gen)
    clip = np.load(path)
    # black (noise-free here) outside the circle, beyond its soft rim
    surround = cv2.erode((~clip["fov_mask"]).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    assert surround.any() and clip["left"][:, surround].max() < 5
    generate_synthetic(root, gen)  # same settings: nothing to do
    with pytest.raises(ValueError, match=r"rendered with .*changed: \['realism'\].*delete"):
        generate_synthetic(root, GenerateConfig(sequences=1, frames=2, width=64, height=48))
    source = {"adapter": "synthetic_npz", "root": str(root), "generate": {"realism": {"fov_radus": 0.5}}}
    with pytest.raises(ValueError, match=r"source.generate.realism has unknown key\(s\) \['fov_radus'\]"):
        make_source("synthetic", source)


def test_a_root_rendered_before_generate_json_is_checked_against_its_clips(tmp_path):
    """A root whose clean clips predate the record must not be recorded as rendered with a new realism."""
    from stages import GENERATED_WITH, GenerateConfig, generate_synthetic

    root = tmp_path / "synthetic"
    clean = GenerateConfig(sequences=1, frames=2, width=64, height=48)
    (path,) = generate_synthetic(root, clean)
    (root / GENERATED_WITH).unlink()  # as the renderer of yesterday left it: clips, no record
    before = path.stat().st_mtime_ns
    with pytest.raises(ValueError, match=r"without a generate.json .*changed: \['realism'\].*delete"):
        generate_synthetic(
            root, GenerateConfig(sequences=1, frames=2, width=64, height=48, realism={"fov_radius": 0.6})
        )
    with pytest.raises(ValueError, match=r"changed: \['frames'\]"):
        generate_synthetic(root, GenerateConfig(sequences=1, frames=3, width=64, height=48))
    assert not (root / GENERATED_WITH).exists() and path.stat().st_mtime_ns == before
    generate_synthetic(root, clean)  # the settings the clips really have: recorded, nothing re-rendered
    assert (root / GENERATED_WITH).exists() and path.stat().st_mtime_ns == before
    assert [p.name for p in root.iterdir() if ".tmp" in p.name] == []


def test_an_empty_or_malformed_realism_block_is_handled(tmp_path):
    from stages import make_source

    base = {"adapter": "synthetic_npz", "root": str(tmp_path / "synthetic")}
    # `realism:` whose entries are all commented out reads as null: the clean rendering, not a TypeError.
    src = make_source("synthetic", {**base, "generate": {"frames": 2, "realism": None}})
    assert src.cfg.generate.realism == {}
    with pytest.raises(ValueError, match=r"source.generate.realism must be a mapping"):
        make_source("synthetic", {**base, "generate": {"realism": 0.9}})
