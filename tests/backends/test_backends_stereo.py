"""Stereo depth: SGBM accuracy against an analytic scene and the textbook baseline; the TorchScript backend."""

import numpy as np
import pytest
import torch
from backend_scenes import make_stereo_scene, render_rectified_depth

from endo3r.backends import WeightsNotFoundError
from endo3r.backends.rectify import Rectifier
from endo3r.backends.stereo_depth import SGBMParams, make_stereo_backend, textbook_sgbm


def abs_rel(depth, valid, gt, tissue):
    m = valid & tissue
    return float(np.mean(np.abs(depth[m] - gt[m]) / gt[m])), float(m.sum() / tissue.sum())


def test_sgbm_accuracy_matches_textbook_on_analytic_scene():
    scene = make_stereo_scene()
    rect = Rectifier(scene.calib)
    left, right = rect.rectify_pair(scene.left, scene.right)
    gt = render_rectified_depth(scene, rect)
    tissue = (gt > 0) & rect.valid_left
    f, B = rect.K_rect[0, 0], rect.baseline_mm
    # CLAHE (default) is for faint tissue texture and is compared on the synthetic clip; this texture is strong.
    res = make_stereo_backend("sgbm", clahe_clip=0.0)(left, right, f, B, mask=rect.valid_left)
    assert res.depth_mm.dtype == np.float32 and res.valid.dtype == bool
    assert np.all(res.depth_mm[~res.valid] == 0)
    ours, cov = abs_rel(res.depth_mm, res.valid, gt, tissue)
    d = textbook_sgbm(left, right)
    tb, tb_cov = abs_rel(np.where(d > 0, f * B / np.maximum(d, 1e-6), 0), d > 0, gt, tissue)
    print(f"SGBM ours AbsRel {ours:.4f} cov {cov:.3f} | textbook AbsRel {tb:.4f} cov {tb_cov:.3f}")
    assert ours < 0.06 and cov > 0.6
    assert ours <= tb + 1e-4
    # The half-resolution right view of the left-right check keeps the accuracy of a full-resolution one.
    full = make_stereo_backend("sgbm", clahe_clip=0.0, lr_right_scale=1, lr_max_diff=1.0)(
        left, right, f, B, mask=rect.valid_left
    )
    full_rel, full_cov = abs_rel(full.depth_mm, full.valid, gt, tissue)
    print(f"SGBM full-resolution right view AbsRel {full_rel:.4f} cov {full_cov:.3f}")
    assert ours <= full_rel + 1e-3 and cov > full_cov - 0.05


def test_lr_check_rejects_pixels_without_a_match():
    # Left-border pixels whose partner is outside the right image must not get a depth.
    scene = make_stereo_scene(ideal=True)
    rect = Rectifier(scene.calib)
    left, right = rect.rectify_pair(scene.left, scene.right)
    res = make_stereo_backend("sgbm")(left, right, rect.K_rect[0, 0], rect.baseline_mm)
    gt = render_rectified_depth(scene, rect)
    d_gt = rect.K_rect[0, 0] * rect.baseline_mm / np.maximum(gt, 1e-6)
    xs = np.arange(left.shape[1])[None, :]
    unmatched = (xs - d_gt < -1.0) & (gt > 0)
    assert unmatched.sum() > 500
    assert res.valid[unmatched].mean() < 0.05


def test_sgbm_param_errors_name_the_key():
    with pytest.raises(ValueError, match="num_disparities"):
        make_stereo_backend("sgbm", num_disparities=50)
    with pytest.raises(ValueError, match="lr_check"):
        make_stereo_backend("sgbm", lr_check="maybe")
    with pytest.raises(ValueError, match="lr_right_scale"):
        make_stereo_backend("sgbm", lr_right_scale=0)
    with pytest.raises(ValueError, match="backend"):
        make_stereo_backend("elas")
    with pytest.raises(TypeError):
        SGBMParams(num_disparity=64)


class ToyStereo(torch.nn.Module):
    """Disparity = 4 + 8 * mean(left) - a known function of the input; insists on padded sizes."""

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        if left.shape[-1] % 32 != 0 or left.shape[-2] % 32 != 0:
            raise RuntimeError("input not padded to a multiple of 32")
        return 4.0 + 8.0 * left.mean(dim=1, keepdim=True) + 0.0 * right[:, :1]


def test_torchscript_backend_loads_scripted_file(tmp_path):
    path = tmp_path / "toy_stereo.pt"
    torch.jit.save(torch.jit.script(ToyStereo()), str(path))
    be = make_stereo_backend("torchscript", weights=str(path))
    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (50, 70, 3), dtype=np.uint8)
    right = rng.integers(0, 255, (50, 70, 3), dtype=np.uint8)
    res = be(left, right, focal_px=100.0, baseline_mm=5.0)
    disp = 4.0 + 8.0 * left.astype(np.float32).mean(-1) / 255.0
    assert res.disparity.shape == (50, 70)
    np.testing.assert_allclose(res.disparity, disp, rtol=1e-5)
    np.testing.assert_allclose(res.depth_mm, 500.0 / disp, rtol=1e-5)
    assert res.valid.all()


def _check_toy_disparity(be, h: int, w: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    left = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    right = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    res = be(left, right, focal_px=100.0, baseline_mm=5.0)
    disp = 4.0 + 8.0 * left.astype(np.float32).mean(-1) / 255.0
    np.testing.assert_allclose(res.disparity, disp, rtol=1e-5)
    np.testing.assert_allclose(res.depth_mm, 500.0 / disp, rtol=1e-5)


class ToyStereoExportable(torch.nn.Module):
    """ToyStereo's function without its data-dependent check (torch.export traces shapes symbolically)."""

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        return 4.0 + 8.0 * left.mean(dim=1, keepdim=True) + 0.0 * right[:, :1]


def test_torchscript_backend_loads_a_torch_export_archive(tmp_path):
    from endo3r.backends.stereo_depth import model_file_format

    # exported at the padded working size (50x70 pads to 64x96): a fixed-shape program
    example = (torch.zeros(1, 3, 64, 96), torch.zeros(1, 3, 64, 96))
    fixed = tmp_path / "toy_fixed.pt2"
    torch.export.save(torch.export.export(ToyStereoExportable(), example), str(fixed))
    assert model_file_format(fixed) == "export"
    be = make_stereo_backend("torchscript", weights=str(fixed))
    assert be.format == "export"
    _check_toy_disparity(be, 50, 70)
    # with dynamic H and W (multiples of 32): any working size
    h, w = torch.export.Dim("h", min=1, max=64), torch.export.Dim("w", min=1, max=64)
    dims = {"left": {2: 32 * h, 3: 32 * w}, "right": {2: 32 * h, 3: 32 * w}}
    dynamic = tmp_path / "toy_dynamic.pt2"
    torch.export.save(torch.export.export(ToyStereoExportable(), example, dynamic_shapes=dims), str(dynamic))
    be = make_stereo_backend("torchscript", weights=str(dynamic))
    _check_toy_disparity(be, 50, 70)
    _check_toy_disparity(be, 100, 130, seed=1)


def test_torchscript_backend_names_an_unloadable_file(tmp_path):
    bad = tmp_path / "not_a_model.pt"
    bad.write_bytes(b"definitely not a zip")
    with pytest.raises(ValueError, match=r"not_a_model\.pt' is not a loadable torchscript file"):
        make_stereo_backend("torchscript", weights=str(bad))


def test_torchscript_missing_file_names_it(tmp_path):
    missing = tmp_path / "stereoanything.pt"
    with pytest.raises(WeightsNotFoundError, match="stereoanything.pt") as e:
        make_stereo_backend("torchscript", weights=str(missing))
    assert "torch.jit" in str(e.value)
