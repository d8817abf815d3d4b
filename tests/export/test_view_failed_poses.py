"""The 3D viewer marks frames whose camera fit failed: grey frustums, out of the trajectory, counted in the info."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from endo3r.export.view import (
    FAILED_HIGHLIGHT_RGB,
    FAILED_RGB,
    FRUSTUM_RGB,
    HIGHLIGHT_RGB,
    free_port,
    frustum_colors,
    info_text,
    scene_for_viewer,
    trajectory_segments,
)
from tests.export._gt_folder import gt_results, write_folder


@pytest.fixture(scope="module")
def clip():
    return gt_results()


def _failed(r, T_wc):
    """`r` as the online loop returns a frame whose PnP failed: T_wc carried over, pose_ok False."""
    return dataclasses.replace(r, T_wc=T_wc.copy(), pose_ok=False)


@pytest.fixture(scope="module")
def failed_folder(clip, tmp_path_factory):
    out = tmp_path_factory.mktemp("failed")
    write_folder([clip[0], _failed(clip[1], clip[0].T_wc), clip[2]], out)
    return out


def test_failed_frame_is_grey_skipped_by_the_trajectory_and_counted(clip, failed_folder):
    scene = scene_for_viewer(failed_folder, stride=4)
    assert [c.pose_failed for c in scene.cameras] == [False, True, False] and scene.num_failed == 1
    assert scene.last_good == [None, 0, 0]  # per camera: the frame number of the last good camera before it
    np.testing.assert_allclose(scene.cameras[1].position, clip[0].T_wc[:3, 3], atol=1e-9)  # carried over
    assert frustum_colors(scene) == {0: FRUSTUM_RGB, 1: FAILED_RGB, 2: FRUSTUM_RGB}
    assert frustum_colors(scene, max_frustums=2) == {0: FRUSTUM_RGB, 2: FRUSTUM_RGB}  # every 2nd of 3
    with pytest.raises(ValueError, match="max_frustums"):
        frustum_colors(scene, max_frustums=0)
    # one segment, straight from the good camera before the failure to the good one after it
    seg = trajectory_segments(scene)
    assert seg.shape == (1, 2, 3) and seg.dtype == np.float32
    np.testing.assert_allclose(seg[0], [clip[0].T_wc[:3, 3], clip[2].T_wc[:3, 3]], atol=1e-5)
    good = info_text(scene, 2, 17)
    assert "frame **2** (3 of 3)" in good and "17 points" in good
    assert "camera fit failed for 1 of 3 frames" in good and "this frame" not in good
    bad = info_text(scene, 1, 5)
    assert "camera fit failed for 1 of 3 frames" in bad
    assert "**this frame's camera fit failed**" in bad and "frame 0's camera" in bad


def test_old_folder_without_the_key_draws_every_camera_as_before(clip, tmp_path):
    write_folder([clip[0], _failed(clip[1], clip[0].T_wc), clip[2]], tmp_path)
    meta = json.loads((tmp_path / "meta.json").read_text())
    del meta["pose_failed_frames"]  # what a writer from before the key leaves
    (tmp_path / "meta.json").write_text(json.dumps(meta))
    scene = scene_for_viewer(tmp_path, stride=4)
    assert scene.num_failed == 0 and not any(c.pose_failed for c in scene.cameras)
    assert frustum_colors(scene) == dict.fromkeys(range(3), FRUSTUM_RGB)
    centres = np.array([clip[0].T_wc[:3, 3], clip[0].T_wc[:3, 3], clip[2].T_wc[:3, 3]])  # trajectory.txt's
    seg = trajectory_segments(scene)
    assert seg.shape == (2, 2, 3)
    np.testing.assert_allclose(seg[:, 0], centres[:-1], atol=1e-5)
    np.testing.assert_allclose(seg[:, 1], centres[1:], atol=1e-5)
    assert "failed" not in info_text(scene, 1, 3)


def test_all_or_all_but_one_failed_leaves_no_trajectory(clip, tmp_path):
    I = np.eye(4)
    write_folder([_failed(r, I) for r in clip], tmp_path / "all")
    scene = scene_for_viewer(tmp_path / "all", stride=4)
    assert scene.num_failed == 3 and trajectory_segments(scene) is None
    assert scene.last_good == [None, None, None]
    assert set(frustum_colors(scene).values()) == {FAILED_RGB}
    assert "failed for 3 of 3 frames" in info_text(scene, 0, 1) and "a placeholder camera" in info_text(scene, 0, 1)
    write_folder([clip[0], _failed(clip[1], clip[0].T_wc), _failed(clip[2], clip[0].T_wc)], tmp_path / "one")
    scene = scene_for_viewer(tmp_path / "one", stride=4)
    assert trajectory_segments(scene) is None  # a single good camera has nothing to join
    assert "frame 0's camera" in info_text(scene, 2, 1)  # two failures in a row both carry frame 0's


def test_viser_viewer_colours_hides_and_highlights_failed_cameras(failed_folder):
    viser = pytest.importorskip("viser")
    from endo3r.export.view import build_viewer

    scene = scene_for_viewer(failed_folder, max_points=50, stride=4)
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        h = build_viewer(server, scene)
        assert [tuple(h.frustums[k].color) for k in range(3)] == [FRUSTUM_RGB, FAILED_RGB, FRUSTUM_RGB]
        np.testing.assert_allclose(h.trajectory.points, trajectory_segments(scene), atol=1e-6)
        assert "camera fit failed for 1 of 3 frames" in h.gui["info"].content
        assert not h.gui["show_failed"].disabled
        assert [h.frustums[k].visible for k in range(3)] == [False, True, True]  # 0 is under the highlight

        h.gui["frame"].value = 1
        assert (
            tuple(h.current.color) == FAILED_HIGHLIGHT_RGB and "this frame's camera fit failed" in h.gui["info"].content
        )
        assert [h.frustums[k].visible for k in range(3)] == [True, False, True]
        h.gui["frame"].value = 2
        assert tuple(h.current.color) == HIGHLIGHT_RGB
        h.gui["show_failed"].value = False
        assert [h.frustums[k].visible for k in range(3)] == [True, False, False]
        h.gui["show_failed"].value = True
        assert [h.frustums[k].visible for k in range(3)] == [True, True, False]
        h.gui["show_cameras"].value = False
        assert not any(f.visible for f in h.frustums.values())
    finally:
        server.stop()
