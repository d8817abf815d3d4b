"""The exports carry the scope's field-of-view mask: nerfstudio `mask_path` per frame, COLMAP's per-image masks folder.

Ground truth: the demo's synthetic clip with `realism.fov_radius` (black outside a centred circle) through the real
online loop, whose field of view the writer keeps as fov_mask.png; and the exact-geometry folder of `_gt_folder`
with a known circle. Without a field of view, the exports have no mask keys and no mask files.
"""

import json

import cv2
import numpy as np
import pytest

from endo3r.export.scene import COLMAP_MASKS, NERFSTUDIO_MASKS, export_scene, load_reconstruction_folder, main
from tests.export._gt_folder import H, W, gt_results, write_folder


def _read_grey(path):
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, path
    return img


@pytest.fixture(scope="module")
def demo_fov(tmp_path_factory):
    """A 3-frame demo reconstruction of a clip with a scope's image circle, exported to both formats."""
    import torch

    from endo3r.demo import main as demo_main

    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("demo_fov")
    demo_main(["frames=3", f"out={out}", "realism.fov_radius=0.7"])
    written = export_scene(out, ["colmap", "nerfstudio"])
    return out, written


def test_demo_fov_mask_reaches_transforms_json_and_colmap_masks(demo_fov):
    out, written = demo_fov
    meta = json.loads((out / "meta.json").read_text())
    h, w = meta["image_size_hw"]
    mask = _read_grey(out / "fov_mask.png")
    assert mask.shape == (h, w) and mask.dtype == np.uint8 and set(np.unique(mask)) == {0, 255}
    # the writer's mask is the one the online loop found (its inside fraction is what meta.json records)
    assert (mask > 0).mean() == pytest.approx(meta["fov_inside_fraction"])
    # a 0.7 half-diagonal circle leaves the corners outside: the test is about a real surround
    assert mask[0, 0] == 0 and mask[-1, -1] == 0 and mask[h // 2, w // 2] == 255

    tf = json.loads(written["nerfstudio"].read_text())
    assert len(tf["frames"]) == meta["frames"]
    for frame in tf["frames"]:
        name = frame["file_path"].split("/")[-1]
        assert frame["mask_path"] == f"{NERFSTUDIO_MASKS}/{name}"
        got = _read_grey(out / frame["mask_path"])
        image = _read_grey(out / frame["file_path"])
        assert got.shape == image.shape[:2] == (tf["h"], tf["w"])  # nerfstudio wants the image's size, 1 channel
        np.testing.assert_array_equal(got, mask)
        # depth 0 ("no depth") outside the mask: nothing to fit in the surround
        depth = _read_grey(out / frame["depth_file_path"])
        assert not depth[mask == 0].any()

    names = sorted(p.name for p in (out / "images").glob("*.png"))
    colmap_masks = sorted(p.name for p in (out / COLMAP_MASKS).iterdir())
    assert colmap_masks == [f"{n}.png" for n in names]  # COLMAP: <image name>.png under --ImageReader.mask_path
    for n in colmap_masks:
        np.testing.assert_array_equal(_read_grey(out / COLMAP_MASKS / n), mask)


def _circle() -> np.ndarray:
    v, u = np.mgrid[:H, :W]
    return (u - W / 2) ** 2 + (v - H / 2) ** 2 < (0.45 * W) ** 2


def test_gt_folder_mask_is_the_known_circle_and_failed_frames_get_no_mask(tmp_path):
    results = gt_results(fov_circle=True)
    results[1].pose_ok = False  # left out of the exports: its mask must go with it
    write_folder(results, tmp_path)
    folder = load_reconstruction_folder(tmp_path)
    np.testing.assert_array_equal(folder.fov_mask, _circle())
    export_scene(tmp_path, ["nerfstudio", "colmap"])
    tf = json.loads((tmp_path / "transforms.json").read_text())
    assert [f["mask_path"] for f in tf["frames"]] == ["masks/000000.png", "masks/000002.png"]
    assert sorted(p.name for p in (tmp_path / NERFSTUDIO_MASKS).iterdir()) == ["000000.png", "000002.png"]
    assert sorted(p.name for p in (tmp_path / COLMAP_MASKS).iterdir()) == ["000000.png.png", "000002.png.png"]
    np.testing.assert_array_equal(_read_grey(tmp_path / COLMAP_MASKS / "000002.png.png"), _circle() * 255)


def test_without_fov_nothing_changes_and_an_earlier_exports_masks_go(tmp_path, capsys):
    write_folder(gt_results(fov_circle=True), tmp_path)
    main([str(tmp_path)])
    printed = capsys.readouterr().out
    assert "--ImageReader.mask_path" in printed and str(tmp_path / COLMAP_MASKS) in printed

    write_folder(gt_results(fov_circle=False), tmp_path)  # the same folder, reconstructed without a surround
    meta = json.loads((tmp_path / "meta.json").read_text())
    assert "fov_mask" not in meta and not (tmp_path / "fov_mask.png").exists()
    assert load_reconstruction_folder(tmp_path).fov_mask is None
    main([str(tmp_path)])
    assert "field-of-view masks" not in capsys.readouterr().out
    tf = json.loads((tmp_path / "transforms.json").read_text())
    assert all("mask_path" not in f for f in tf["frames"]) and "mask_path" not in tf
    # the rerun replaced the folder: the earlier export's masks went with it (glob: the folders may be gone)
    assert not list((tmp_path / NERFSTUDIO_MASKS).glob("*")) and not list((tmp_path / COLMAP_MASKS).glob("*"))


def test_a_wrong_size_mask_is_refused_naming_the_file(tmp_path):
    write_folder(gt_results(fov_circle=True), tmp_path)
    cv2.imwrite(str(tmp_path / "fov_mask.png"), np.full((H // 2, W), 255, np.uint8))
    with pytest.raises(ValueError, match=r"fov_mask\.png: expected a single-channel uint8 64x48 mask"):
        load_reconstruction_folder(tmp_path)
    cv2.imwrite(str(tmp_path / "fov_mask.png"), np.zeros((H, W), np.uint8))
    with pytest.raises(ValueError, match="no pixel is inside"):
        load_reconstruction_folder(tmp_path)
