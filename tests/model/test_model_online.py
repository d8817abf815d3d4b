"""The online loop on the tiny config, camera recovery from a ground-truth pointmap, the streaming API, exports."""

import math

import cv2
import numpy as np
import pytest
import torch

from endo3r.data._common import rotation_to_quat as rotation_to_quaternion
from endo3r.export.ply import read_ply, write_ply
from endo3r.export.writer import save_results
from endo3r.frames import fit_image
from endo3r.geometry.camera import HALF_SIZE
from endo3r.model import Endo3R, ModelConfig, build_policy
from endo3r.model.cameras import depth_from_global, intrinsics_from_pointmap, pose_from_pointmap
from endo3r.reconstruct import Reconstructor


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return Endo3R(ModelConfig.tiny()).eval()


def test_forward_clip_shapes_finite_and_encodes_each_frame_once(tiny, monkeypatch):
    calls = []
    encode = tiny.dust3r.encode
    monkeypatch.setattr(tiny.dust3r, "encode", lambda img: calls.append(1) or encode(img))
    imgs = torch.rand(2, 4, 3, 64, 80) * 2 - 1
    with torch.no_grad():
        out = tiny(imgs)
    assert len(calls) == 4
    assert out["pts3d_world"].shape == (2, 4, 64, 80, 3) and out["conf"].shape == (2, 4, 64, 80)
    assert torch.isfinite(out["pts3d_world"]).all() and (out["conf"] > 1).all()
    assert len(out["steps"]) == 3 and out["steps"][1].index == 1


def test_memory_changes_the_reference_prediction(tiny):
    # Frame 1's reference tokens come from the memory read-out, so its prediction differs from plain DUSt3R.
    imgs = torch.rand(1, 3, 3, 64, 80) * 2 - 1
    with torch.no_grad():
        out = tiny(imgs, build_policy("append_all"))
        pair, _ = tiny.dust3r(imgs[:, 1], imgs[:, 2])
        first, _ = tiny.dust3r(imgs[:, 0], imgs[:, 1])
    torch.testing.assert_close(out["pts3d_world"][:, 0], first["pts3d"])  # frame 0 goes in raw
    assert not torch.allclose(out["pts3d_world"][:, 1], pair["pts3d"])


def test_training_forward_backpropagates(tiny):
    tiny.train()
    try:
        out = tiny(torch.rand(1, 3, 3, 32, 48) * 2 - 1)
        out["pts3d_world"].square().mean().backward()
        assert tiny.attn_head_1[0].weight.grad is not None and tiny.value_out.weight.grad is not None
    finally:
        tiny.zero_grad(set_to_none=True)
        tiny.eval()


def _gt_scene(h=64, w=80, f=70.0):
    """A curved surface seen by frame 0 (world) and a second camera moved by a known T_wc."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    z = 50.0 + 5.0 * np.sin(u / 9.0) + 4.0 * np.cos(v / 7.0)
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    pts_cam = np.stack([(u - w / 2) / f * z, (v - h / 2) / f * z, z], -1)
    a = math.radians(4.0)
    T_wc = np.eye(4)
    T_wc[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
    T_wc[:3, 3] = [2.0, -1.0, 0.5]
    pts_world = pts_cam @ T_wc[:3, :3].T + T_wc[:3, 3]
    return K, T_wc, pts_cam, pts_world, z


def test_cameras_recovered_from_ground_truth_pointmap():
    K, T_wc, pts_cam, pts_world, z = _gt_scene()
    K_est = intrinsics_from_pointmap(torch.from_numpy(pts_cam)[None], principal_point=HALF_SIZE)
    assert abs(K_est[0, 0, 0].item() / K[0, 0] - 1) < 5e-3
    torch.testing.assert_close(K_est[0, :2, 2], torch.tensor([40.0, 32.0], dtype=torch.float64))
    T_est = pose_from_pointmap(torch.from_numpy(pts_world)[None], torch.from_numpy(K)[None])
    np.testing.assert_allclose(T_est[0].numpy(), T_wc, atol=1e-3)
    depth = depth_from_global(torch.from_numpy(pts_world)[None], T_est)
    np.testing.assert_allclose(depth[0].numpy(), z, atol=1e-2)


def test_reconstructor_streams_and_writes_outputs(tiny, tmp_path):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (96, 140, 3), dtype=np.uint8) for _ in range(3)]
    # pycolmap cameras: its adaptive RANSAC finds them even for random weights (a pose-failed frame gives no points)
    rec = Reconstructor(tiny, "spann3r", pnp={"backend": "pycolmap", "max_points": 200})
    assert rec.step(frames[0]) is None  # frame 0 is finalised once frame 1 arrives
    res = rec.run(frames)
    assert [r.index for r in res] == [0, 1, 2] and all(r.pose_ok for r in res)
    for r in res:
        assert r.pts3d_world.shape == (64, 80, 3) and r.conf.shape == r.depth.shape == (64, 80)
        assert r.K.shape == (3, 3) and r.T_wc.shape == (4, 4) and r.image.shape == (64, 80, 3)
        assert np.isfinite(r.pts3d_world).all() and np.isfinite(r.depth).all() and np.isfinite(r.T_wc).all()
    meta = save_results(res, tmp_path, conf_thresh=0.0)
    assert meta["frames"] == 3
    assert len(list((tmp_path / "depth").glob("*.npy"))) == 3 and len(list((tmp_path / "depth").glob("*.png"))) == 3
    traj = np.loadtxt(tmp_path / "trajectory.txt")
    assert traj.shape == (3, 8)
    xyz, rgb = read_ply(tmp_path / "points.ply")
    assert len(xyz) == 3 * 32 * 40 and rgb.dtype == np.uint8


def test_fit_image_crops_to_aspect_then_resizes():
    img = np.zeros((100, 300, 3), np.uint8)
    img[:, 100:200] = 255  # the centre square survives the crop to 5:4 ... then shrinks to 80x64
    out = fit_image(img, (64, 80))
    assert out.shape == (64, 80, 3)
    with pytest.raises(ValueError, match="uint8"):
        fit_image(img.astype(np.float32), (64, 80))


def test_ply_roundtrip_and_quaternion(tmp_path):
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    rgb = rng.integers(0, 255, (50, 3), dtype=np.uint8)
    write_ply(tmp_path / "p.ply", xyz, rgb)
    x2, c2 = read_ply(tmp_path / "p.ply")
    np.testing.assert_array_equal(x2, xyz)
    np.testing.assert_array_equal(c2, rgb)
    a = 0.7  # rotation about z by a: q = (0, 0, sin(a/2), cos(a/2))
    R = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    np.testing.assert_allclose(rotation_to_quaternion(R), [0, 0, math.sin(a / 2), math.cos(a / 2)], atol=1e-12)
    R180 = np.diag([1.0, -1.0, -1.0])  # trace -1 branch: half-turn about x
    np.testing.assert_allclose(np.abs(rotation_to_quaternion(R180)), [1, 0, 0, 0], atol=1e-12)


def test_bf16_autocast_from_the_options_stays_close_to_fp32(tiny):
    from endo3r.options import ReconstructorOptions, build_reconstructor

    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 255, (64, 80, 3), dtype=np.uint8) for _ in range(3)]
    pnp = {"max_points": 200, "backend": "opencv", "ransac_iters": 20}
    runs = {}
    for precision in ("fp32", "bf16"):
        opts = ReconstructorOptions(policy="spann3r", flow=None, pnp=pnp, precision=precision)
        rec = build_reconstructor(tiny, opts)
        assert rec.amp_dtype == (torch.bfloat16 if precision == "bf16" else None)
        runs[precision] = np.stack([r.pts3d_world for r in rec.run(frames)])
    ref, low = runs["fp32"], runs["bf16"]
    assert np.isfinite(low).all() and low.dtype == np.float32
    # bf16 keeps 8 bits of mantissa: ~1% relative error through a few layers, far from a wrong result
    assert 0 < np.abs(low - ref).mean() < 0.05 * np.abs(ref).mean()
    with pytest.raises(ValueError, match="precision='fp64'"):
        build_reconstructor(tiny, ReconstructorOptions(precision="fp64"))


def test_result_writer_streams_and_bounds_the_point_cloud(tiny, tmp_path):
    from endo3r.export.writer import ResultWriter

    rng = np.random.default_rng(2)
    frames = [rng.integers(0, 255, (64, 80, 3), dtype=np.uint8) for _ in range(6)]
    rec = Reconstructor(tiny, "spann3r", pnp={"backend": "pycolmap", "max_points": 200})  # every camera found (above)
    writer = ResultWriter(tmp_path, conf_thresh=0.0, ply_stride=1, max_points=5000)
    stream = rec.stream(frames)
    first = next(stream)
    writer.add(first)
    # written as it comes (into the run's staging folder): frame 0's files exist before the stream is finished
    staged = writer.folder
    assert (staged / "depth" / "000000.npy").is_file() and len((staged / "trajectory.txt").read_text().split())
    for r in stream:
        writer.add(r)
    meta = writer.close()
    assert meta["frames"] == 6 and len(list((tmp_path / "depth").glob("*.png"))) == 6 and not meta["pose_failed_frames"]
    # 6 frames x 64 x 80 = 30720 confident points offered, thinned uniformly to about max_points
    xyz, _ = read_ply(tmp_path / "points.ply")
    assert len(xyz) == meta["ply_points"] and 3500 < len(xyz) <= 5000
    np.testing.assert_allclose(np.load(tmp_path / "depth" / "000000.npy"), first.depth)
    png = cv2.imread(str(tmp_path / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(png / meta["depth_png_scale"], first.depth, atol=1 / meta["depth_png_scale"])
    cap = cv2.VideoCapture(str(tmp_path / "preview.mp4"))  # input | depth, one video frame per result
    shapes = []
    while (got := cap.read())[0]:
        shapes.append(got[1].shape)
    assert shapes == [(64, 160, 3)] * 6


def test_reconstruct_cli_takes_the_videos_frame_rate(tmp_path):
    from endo3r.reconstruct import main as reconstruct_main

    video = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 25, (80, 64))
    rng = np.random.default_rng(3)
    for _ in range(3):
        vw.write(rng.integers(0, 255, (64, 80, 3), dtype=np.uint8))
    vw.release()
    out = tmp_path / "out"
    args = [f"input={video}", f"out={out}", "random_init=true", "model=tiny", "policy=spann3r", "flow=null"]
    meta = reconstruct_main([*args, "pnp={backend: opencv, max_points: 200, ransac_iters: 20}"])
    assert meta["frames"] == 3 and (out / "preview.mp4").is_file()
    times = np.loadtxt(out / "trajectory.txt")[:, 0]
    np.testing.assert_allclose(times, np.arange(3) / 25.0, atol=1e-6)  # index / the video's 25 fps


def test_iter_frames_opens_devices_urls_videos_and_folders(tmp_path, monkeypatch):
    import endo3r.frames as frames

    frame = np.zeros((8, 10, 3), np.uint8)
    frame[..., 2] = 200  # BGR red

    class FakeCapture:
        opened: list = []

        def __init__(self, arg):
            FakeCapture.opened.append(arg)
            self.left = 2

        def isOpened(self):
            return True

        def read(self):
            self.left -= 1
            return (self.left >= 0), frame

        def release(self):
            pass

    monkeypatch.setattr(frames.cv2, "VideoCapture", FakeCapture)
    for source, expected in (("0", 0), ("rtsp://tower.local/stream", "rtsp://tower.local/stream")):
        got = list(frames.iter_frames(source))
        assert FakeCapture.opened[-1] == expected and len(got) == 2
        assert got[0][0, 0].tolist() == [200, 0, 0]  # converted to RGB
    monkeypatch.undo()
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"{i:03d}.png"), frame)
    assert len(list(frames.iter_frames(folder))) == 3
    with pytest.raises(FileNotFoundError, match="capture device index or a stream URL"):
        list(frames.iter_frames(tmp_path / "missing.mp4"))


@pytest.mark.slow  # inductor compiles for about a minute per graph on 2 CPU cores
def test_compiled_static_parts_match_eager():
    torch.manual_seed(0)
    eager, compiled = Endo3R(ModelConfig.tiny()).eval(), Endo3R(ModelConfig.tiny()).eval()
    compiled.load_state_dict(eager.state_dict())
    compiled.compile_static("default")
    assert compiled.compile_static("default") is compiled  # idempotent
    with pytest.raises(ValueError, match="already compiled"):
        compiled.compile_static("max-autotune")
    imgs = torch.rand(1, 4, 3, 64, 80) * 2 - 1
    with torch.no_grad():
        a, b = eager(imgs, build_policy("spann3r")), compiled(imgs, build_policy("spann3r"))
    torch.testing.assert_close(b["pts3d_world"], a["pts3d_world"], rtol=1e-4, atol=1e-5)
    assert compiled.state_dict().keys() == eager.state_dict().keys()


def test_folder_frames_come_in_natural_order_and_any_png_kind_as_rgb_uint8(tmp_path):
    import endo3r.frames as frames

    # ffmpeg's %d.png numbering: a plain name sort would read 10 before 2
    grey = {1: 10, 2: 20, 10: 100, 11: 110}
    for i, level in grey.items():
        cv2.imwrite(str(tmp_path / f"{i}.png"), np.full((8, 10), level, np.uint8))
    (tmp_path / "._2.png").write_bytes(b"\x00\x05\x16\x07 resource fork")  # macOS copies: not a frame
    got = list(frames.iter_frames(tmp_path))
    assert [int(f[0, 0, 0]) for f in got] == [10, 20, 100, 110]
    assert all(f.shape == (8, 10, 3) and f.dtype == np.uint8 for f in got)
    for p in tmp_path.iterdir():
        p.unlink()
    cv2.imwrite(str(tmp_path / "a.png"), np.full((8, 10), 40000, np.uint16))  # 16-bit grey: scaled to 8 bits
    cv2.imwrite(
        str(tmp_path / "b.png"), np.dstack([np.full((8, 10, 3), (0, 0, 200), np.uint8), np.zeros((8, 10), np.uint8)])
    )
    a, b = frames.iter_frames(tmp_path)
    assert a[0, 0].tolist() == [40000 >> 8] * 3 and b[0, 0].tolist() == [200, 0, 0]  # BGRA red -> RGB red


def test_raft_without_weights_names_the_reconstruct_key(tiny, tmp_path):
    from endo3r.backends import WeightsNotFoundError
    from endo3r.options import ReconstructorOptions, build_reconstructor

    with pytest.raises(WeightsNotFoundError, match=r"flow=raft \(set flow_params.weights=<file>\): RAFT .*no weights"):
        build_reconstructor(tiny, ReconstructorOptions(policy="endo3r", flow="raft"))
    missing = str(tmp_path / "raft_large.pth")
    with pytest.raises(WeightsNotFoundError, match=r"flow=raft \(set flow_params.weights=<file>\): .*raft_large.pth"):
        build_reconstructor(tiny, ReconstructorOptions(policy="endo3r", flow="raft", flow_params={"weights": missing}))
