"""The streaming API as a live video system uses it: odd inputs, reused capture buffers, several streams, errors.

Tiny model (the shipped demo weights) on a 4-frame synthetic clip at the model resolution 64x80; every test
compares against a plain run on fresh RGB uint8 arrays (which the other tests pin) or against analytic results.
"""

import copy
import threading

import cv2
import numpy as np
import pytest
import torch

from endo3r.backends.fov import FovEstimator
from endo3r.backends.rectify import crop_intrinsics
from endo3r.data.synthetic import SyntheticConfig, generate
from endo3r.demo import demo_weights_path
from endo3r.model.memory import build_policy
from endo3r.options import ReconstructorOptions, load_model
from endo3r.reconstruct import Reconstructor

H, W = 64, 80


@pytest.fixture(scope="module")
def tiny():
    torch.set_num_threads(1)
    return load_model(ReconstructorOptions(model="tiny", ckpt=str(demo_weights_path())), "test")


@pytest.fixture(scope="module")
def clips():
    a = generate(SyntheticConfig(num_frames=4, width=W, height=H, seed=0)).left
    b = generate(SyntheticConfig(num_frames=4, width=W, height=H, seed=3)).left
    return list(a), list(b)


def _rec(model, **kwargs) -> Reconstructor:
    return Reconstructor(model, "endo3r", flow="dis", **kwargs)


def _feed(rec: Reconstructor, frames) -> list:
    """step every frame, then flush until empty (what `run` does, without its reset)."""
    out = [r for f in frames if (r := rec.step(f)) is not None]
    while (r := rec.flush()) is not None:
        out.append(r)
    return out


def _assert_same(got: list, want: list) -> None:
    assert [r.index for r in got] == [r.index for r in want]
    for g, w in zip(got, want):
        for key in ("pts3d_world", "conf", "depth", "T_wc", "K", "image"):
            np.testing.assert_array_equal(getattr(g, key), getattr(w, key), err_msg=f"frame {g.index} {key}")


@pytest.fixture(scope="module")
def reference(tiny, clips):
    """Fresh-array runs of both clips, each on its own new Reconstructor."""
    return [_rec(tiny).run([f.copy() for f in clip]) for clip in clips]


@pytest.mark.parametrize("pipeline", [False, True], ids=["sequential", "pipelined"])
def test_a_reused_capture_buffer_gives_the_same_results(tiny, clips, reference, pipeline):
    # capture cards and cv2.VideoCapture.read(buf) refill one buffer; results come a frame (or two) later
    rec, buf, got = _rec(tiny, pipeline=pipeline), np.empty((H, W, 3), np.uint8), []
    for frame in clips[0]:
        buf[...] = frame
        if (r := rec.step(buf)) is not None:
            got.append(r)
    while (r := rec.flush()) is not None:
        got.append(r)
    rec.close()
    _assert_same(got, reference[0])
    assert all(not np.shares_memory(r.image, buf) for r in got)


def test_views_and_tensors_give_the_same_results(tiny, clips, reference):
    bgr = [np.ascontiguousarray(f[..., ::-1]) for f in clips[0]]
    _assert_same(_rec(tiny).run([b[..., ::-1] for b in bgr]), reference[0])  # BGR -> RGB by a negative-stride view
    wide = [np.concatenate([f, f], axis=1) for f in clips[0]]
    _assert_same(_rec(tiny).run([w[:, :W] for w in wide]), reference[0])  # a strided crop of a wider buffer
    _assert_same(_rec(tiny).run([torch.from_numpy(f.copy()) for f in clips[0]]), reference[0])


@pytest.mark.parametrize(
    "make, hint",
    [
        (lambda f: f[..., 0], "grey image"),
        (lambda f: f[..., :1], "grey image"),
        (lambda f: np.dstack([f, np.full((H, W), 255, np.uint8)]), "alpha"),
        (lambda f: f.astype(np.uint16) * 257, "16-bit"),
        (lambda f: np.where(f > 128, np.nan, f / 255.0).astype(np.float32), "float image"),
        (lambda f: torch.from_numpy(f.copy()).permute(2, 0, 1), "channels first"),
        (lambda f: f[:0], "empty image"),
        (lambda f: f.tolist(), "numpy array, got list"),
    ],
    ids=["grey", "grey1", "rgba", "uint16", "float_nan", "chw_tensor", "empty", "list"],
)
def test_unusable_frames_are_refused_by_index_and_the_stream_goes_on(tiny, clips, reference, make, hint):
    rec, frames = _rec(tiny), clips[0]
    got = [r for f in frames[:2] if (r := rec.step(f)) is not None]
    with pytest.raises(ValueError, match=rf"frame 2: expected an RGB uint8 image \(H, W, 3\).*{hint}"):
        rec.step(make(frames[2]))
    _assert_same(got + _feed(rec, frames[2:]), reference[0])


def test_a_size_change_mid_stream_is_refused_until_reset(tiny, clips, reference):
    rec, frames = _rec(tiny), clips[0]
    got = [r for f in frames[:2] if (r := rec.step(f)) is not None]
    with pytest.raises(ValueError, match=r"frame 2: size 160x128 differs from the stream's first frame 80x64.*reset"):
        rec.step(cv2.resize(frames[2], (160, 128)))
    _assert_same(got + _feed(rec, frames[2:]), reference[0])  # the refused frame changed nothing
    rec.reset()
    big = _feed(rec, [cv2.resize(f, (160, 128), interpolation=cv2.INTER_AREA) for f in clips[1]])
    assert [r.index for r in big] == [0, 1, 2, 3] and all(r.input_hw == (128, 160) for r in big)


def test_an_image_folder_of_two_sizes_is_named_in_its_own_terms(tiny, clips, tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(clips[0][:3]):
        img = cv2.resize(f, (160, 128)) if i == 2 else f
        cv2.imwrite(str(folder / f"{i:04d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    with pytest.raises(
        ValueError, match=rf"^{folder}: 0002.png \(frame 2\) is 160x128, 0000.png \(frame 0\) 80x64; .*split the folder"
    ) as err:
        _rec(tiny).run(folder)
    assert "reset()" not in str(err.value)  # the API advice means nothing to a command-line user


@pytest.mark.parametrize("wh, crop_w", [((1920, 1080), 1350), ((721, 577), 721)])
def test_odd_input_sizes_and_K_at_the_input_resolution(tiny, clips, wh, crop_w):
    frames = [cv2.resize(f, wh, interpolation=cv2.INTER_LINEAR) for f in clips[0][:2]]
    res = _rec(tiny).run(frames)
    for r in res:
        assert r.image.shape == (H, W, 3) and r.depth.shape == (H, W) and r.input_hw == (wh[1], wh[0])
        K_in = r.intrinsics_at_input()
        # analytic: carrying the input-resolution K through the crop and resize gives back the model-resolution K
        np.testing.assert_allclose(crop_intrinsics(K_in, wh, (W, H)), r.K, rtol=1e-12, atol=1e-9)
        # the centre crop to 5:4 keeps crop_w columns (1080 * 5 / 4 = 1350; 577 rows are already 5:4 to 0.2 px)
        np.testing.assert_allclose(K_in[0, 0], r.K[0, 0] * crop_w / W, rtol=1e-12)


def test_documented_meaning_of_depth_T_wc_conf(tiny, reference):
    for r in reference[0]:
        cam = (np.concatenate([r.pts3d_world, np.ones((H, W, 1), np.float32)], -1) @ np.linalg.inv(r.T_wc).T)[..., :3]
        inside = r.fov
        np.testing.assert_allclose(r.depth[inside], cam[..., 2][inside], rtol=1e-4, atol=1e-6)
        assert (r.conf[inside] >= 1.0).all() and np.allclose(r.K, reference[0][0].K)
        np.testing.assert_array_equal(r.T_wc[3], [0, 0, 0, 1])


def test_two_videos_one_after_the_other_and_two_streams_at_once(tiny, clips, reference):
    rec = _rec(tiny)
    rec.run(clips[0])
    _assert_same(rec.run(clips[1]), reference[1])  # nothing of the first video leaks into the second
    r1, r2, got1, got2 = _rec(tiny), _rec(tiny), [], []
    for a, b in zip(*clips):  # interleaved on one thread over one model
        (got1.append(x) if (x := r1.step(a)) is not None else None)
        (got2.append(y) if (y := r2.step(b)) is not None else None)
    _assert_same(got1 + [r1.flush()], reference[0])
    _assert_same(got2 + [r2.flush()], reference[1])
    results: dict[int, list] = {}
    threads = [threading.Thread(target=lambda i=i: results.update({i: _rec(tiny).run(clips[i])})) for i in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    _assert_same(results[0], reference[0])
    _assert_same(results[1], reference[1])


def test_one_policy_object_cannot_serve_two_live_streams(tiny):
    policy = build_policy("spann3r", {})
    first = Reconstructor(tiny, policy, flow=None)
    with pytest.raises(ValueError, match="already the memory of another live Reconstructor"):
        Reconstructor(tiny, policy, flow=None)
    first.close()
    Reconstructor(tiny, policy, flow=None)  # released by close()


def test_a_model_moved_away_by_another_reconstructor_is_a_clear_error(tiny, clips):
    model = copy.deepcopy(tiny)
    rec = _rec(model)
    model.to("meta")  # what a second Reconstructor(model, device=<other>) does to the shared network
    with pytest.raises(RuntimeError, match="frame 0: the model is on meta, this Reconstructor runs on cpu"):
        rec.step(clips[0][0])


def _surround(frame: np.ndarray) -> np.ndarray:
    v, u = np.mgrid[0:H, 0:W]
    out = frame.copy()
    out[(u - (W - 1) / 2) ** 2 + (v - (H - 1) / 2) ** 2 > 28.0**2] = 0
    return out


def test_blank_frames_do_not_erase_the_field_of_view(tiny, clips):
    scoped = [_surround(f) for f in clips[0]]
    white, black = np.full((H, W, 3), 255, np.uint8), np.zeros((H, W, 3), np.uint8)
    res = _rec(tiny).run([scoped[0], scoped[1], white, scoped[2]])
    est = FovEstimator()
    want = [est.update(f).copy() for f in scoped[:3]]
    for r, mask in zip(res, [want[0], want[1], want[1], want[2]]):  # the blank frame keeps the mask as it stood
        np.testing.assert_array_equal(r.fov, mask, err_msg=f"frame {r.index}")
    assert not res[-1].fov.all()  # a saturated frame fed to the estimator would have lit the whole surround
    res = _rec(tiny).run([black, scoped[0], scoped[1]])
    assert res[0].fov.all()
    np.testing.assert_array_equal(res[1].fov, want[0])  # the blank first frame left no trace


def test_too_short_an_input_names_it_without_dumping_the_frames(tiny, clips):
    with pytest.raises(ValueError) as err:
        _rec(tiny).run(clips[0][:1])
    assert str(err.value) == "the input frames: needs at least 2 frames to reconstruct"


def test_frame_count_gives_the_progress_bar_its_total(tmp_path):
    import cv2

    from endo3r.frames import frame_count, iter_frames

    folder = tmp_path / "frames"
    folder.mkdir()
    img = np.zeros((16, 24, 3), np.uint8)
    for i in (1, 2, 10):
        cv2.imwrite(str(folder / f"{i}.png"), img)
    (folder / "._1.png").write_bytes(b"resource fork")  # not a frame
    (folder / "notes.txt").write_text("x")
    assert frame_count(folder) == 3 == len(list(iter_frames(folder)))
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (24, 16))
    for _ in range(5):
        writer.write(img)
    writer.release()
    assert frame_count(video) == 5 == len(list(iter_frames(video)))
    for live in ("0", "rtsp://camera/stream", tmp_path / "missing.mp4"):
        assert frame_count(live) is None
