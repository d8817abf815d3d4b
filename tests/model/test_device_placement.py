"""Device placement and mixed precision without a GPU: what would break (or stall) on CUDA, caught on the CPU.

Two stand-ins for an accelerator:

- the `meta` device: `model.to("meta")` plus meta inputs; any op mixing a CPU tensor made inside the code (a factory
  call without `device=`) with meta tensors raises. It has no data, so only code without host reads runs on it.
- `fake_device()`: CPU data posing as tensors on `meta` (a wrapper subclass under a dispatch mode). It computes real
  values, so data-dependent code (`.item()`, `nonzero`, boolean masks) runs too, and it follows CUDA's rules: a
  host tensor with dims mixed into a device op raises, `.numpy()` on a device tensor raises, `.cpu()` / `.tolist()`
  work. It also counts host reads of device values (each a stream synchronise on CUDA), so the code that must stay
  free of them (the network, the Gauss-Newton pose) is pinned at zero.

Mixed precision: CPU autocast casts linalg inputs to fp32 and keeps layer_norm / softmax / sum in bf16, CUDA
autocast does neither. `CudaAutocastRules` makes CPU autocast behave like CUDA's on those ops, and refuses half
inputs to linalg (CUDA has no bf16 solvers), so a bf16 tensor reaching a solve fails here as it would there.
"""

from __future__ import annotations

import contextlib
import copy

import numpy as np
import pytest
import torch
from _host_reads import plane_clip_batch
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_map

from endo3r.geometry import estimate_focal, fit_scale_shift, sampson_distance, umeyama_sim3
from endo3r.geometry.camera import PIXEL_CENTRE
from endo3r.geometry.pose_gn import fit_T_cw
from endo3r.losses import Criterion
from endo3r.model import Endo3R, ModelConfig, build_policy
from endo3r.model import rope as rope_mod
from endo3r.reconstruct import Reconstructor

DEV = torch.device("meta")
HALF = (torch.float16, torch.bfloat16)


# ---- the fake device -------------------------------------------------------------------------------------------
class _OnDev(torch.Tensor):
    """A CPU tensor `elem` that reports the `meta` device; only usable under `_FakeDeviceMode`."""

    @staticmethod
    def __new__(cls, elem: torch.Tensor):
        return torch.Tensor._make_wrapper_subclass(
            cls,
            elem.shape,
            strides=elem.stride(),
            storage_offset=elem.storage_offset(),
            dtype=elem.dtype,
            layout=elem.layout,
            device=DEV,
            requires_grad=elem.requires_grad,
        )

    def __init__(self, elem: torch.Tensor):
        self.elem = elem

    def tolist(self):
        # torch's tolist reads the storage directly, which a wrapper has not; CUDA copies to the host first
        return self.cpu().tolist()

    @staticmethod
    def _index(idx):
        # a list index becomes an index tensor on the indexed tensor's device without dispatching (data-less on
        # meta); CUDA copies it there, so do that explicitly
        fix = lambda i: _torch_tensor(i).to(DEV) if isinstance(i, list) else i  # noqa: E731
        return tuple(fix(i) for i in idx) if isinstance(idx, tuple) else fix(idx)

    def __getitem__(self, idx):
        return super().__getitem__(self._index(idx))

    def __setitem__(self, idx, value):
        return super().__setitem__(self._index(idx), value)

    def __repr__(self) -> str:
        return f"_OnDev({self.elem!r})"

    @classmethod
    def __torch_dispatch__(cls, func, types, args=(), kwargs=None):
        raise RuntimeError(f"{func} on a fake-device tensor outside fake_device()")


# ops that read device data on the host: each one is a stream synchronise on CUDA
_HOST_READS = {"_local_scalar_dense", "is_nonzero", "nonzero", "masked_select", "unique", "_unique2"}


class _FakeDeviceMode(TorchDispatchMode):
    """Runs every op on the CPU data of `_OnDev` tensors with CUDA's placement rules; counts host reads."""

    def __init__(self):
        super().__init__()
        self.host_reads: list[str] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = dict(kwargs or {})
        name = func.overloadpacket.__name__
        on_dev, host = False, []

        def unwrap(x):
            nonlocal on_dev
            if isinstance(x, _OnDev):
                on_dev = True
                return x.elem
            if isinstance(x, torch.Tensor):
                if x.device.type == "meta":
                    raise RuntimeError(f"{func}: a data-less meta tensor {tuple(x.shape)} reached the fake device")
                host.append(x)
            return x

        args_in, kwargs_in = tree_map(unwrap, args), tree_map(unwrap, kwargs)
        to_dev = to_host = False
        if kwargs.get("device") is not None:
            dev = torch.device(kwargs["device"])
            to_dev, to_host = dev.type == "meta", dev.type == "cpu"
            if to_dev:
                kwargs_in["device"] = torch.device("cpu")
        if on_dev and name != "copy_":  # copy_ between host and device is a transfer, allowed
            mixed = [tuple(t.shape) for t in host if t.ndim > 0]  # 0-dim host tensors are scalars on CUDA too
            if mixed:
                raise RuntimeError(f"device mix in {func}: host tensor(s) of shape {mixed} with device tensors")
        if on_dev and name in _HOST_READS:
            self.host_reads.append(name)
        out = func(*args_in, **kwargs_in)
        if on_dev and to_host:
            return out
        if name.endswith("_") and args and isinstance(args[0], torch.Tensor):
            return args[0]  # in place: the caller's tensor
        if not (on_dev or to_dev):
            return out
        return tree_map(lambda t: _OnDev(t) if isinstance(t, torch.Tensor) and not isinstance(t, _OnDev) else t, out)


_torch_tensor = torch.tensor


def _tensor_on_fake(data, *args, device=None, **kwargs):
    # torch.tensor(..., device="meta") builds a data-less meta tensor without dispatching; build it on the host
    # and transfer instead, as CUDA does
    if device is not None and torch.device(device).type == "meta":
        return _torch_tensor(data, *args, **kwargs).to(DEV)
    return _torch_tensor(data, *args, device=device, **kwargs)


def _clear_device_caches() -> None:
    # RoPE keeps per-device position grids and tables; fake and real meta tensors must not meet there
    rope_mod._grid_positions.cache_clear()
    rope_mod._tables.clear()


@contextlib.contextmanager
def fake_device():
    """Context in which `.to("meta")` / `device="meta"` give fake-device tensors; yields the mode (host_reads)."""
    _clear_device_caches()
    torch.tensor = _tensor_on_fake
    try:
        with _FakeDeviceMode() as mode:
            yield mode
    finally:
        torch.tensor = _torch_tensor
        _clear_device_caches()


@contextlib.contextmanager
def meta_device():
    """The real meta device, with the RoPE caches cleared around it."""
    _clear_device_caches()
    try:
        yield
    finally:
        _clear_device_caches()


def to_dev(tree):
    return tree_map(lambda t: t.to(DEV) if isinstance(t, torch.Tensor) else t, tree)


def host(t: torch.Tensor) -> torch.Tensor:
    return t.detach().cpu()


# ---- CUDA autocast rules on the CPU ----------------------------------------------------------------------------
# CUDA autocast runs these in fp32 (the "ops that can autocast to float32"); CPU autocast leaves them in bf16
_CUDA_FP32_OPS = {
    "layer_norm", "group_norm", "softmax", "log_softmax", "exp", "expm1", "log", "log1p", "log2", "log10", "sum",
    "prod", "cumsum", "cumprod", "norm", "normalize", "pow", "__pow__", "__rpow__", "reciprocal", "rsqrt", "acos",
    "asin", "cosh", "sinh", "tan", "erfinv", "softplus", "cdist", "pdist", "dist", "cosine_similarity", "mse_loss",
    "l1_loss", "smooth_l1_loss", "kl_div", "nll_loss", "cross_entropy", "__rtruediv__", "__rdiv__",
}  # fmt: skip
_LINALG = {"inverse", "det", "logdet", "slogdet", "svd", "pinverse", "cholesky", "lu", "lu_solve", "qr", "lstsq"}


def _tensors(x, out: list) -> list:
    if isinstance(x, torch.Tensor):
        out.append(x)
    elif isinstance(x, list | tuple):
        for y in x:
            _tensors(y, out)
    elif isinstance(x, dict):
        for y in x.values():
            _tensors(y, out)
    return out


class CudaAutocastRules(TorchFunctionMode):
    """Under CPU autocast: CUDA's fp32 ops in fp32, and a TypeError for half inputs to linalg (CUDA has none)."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = getattr(func, "__name__", "")
        module = getattr(func, "__module__", "") or ""
        if module.startswith("torch.linalg") or name.startswith("linalg_") or name in _LINALG:
            half = [t.dtype for t in _tensors(args, []) + _tensors(kwargs, []) if t.dtype in HALF]
            if half:
                raise TypeError(f"{module}.{name} got {half}: CUDA linalg has no half-precision kernels")
        if name in _CUDA_FP32_OPS and torch.is_autocast_enabled("cpu"):
            cast = lambda t: t.float() if isinstance(t, torch.Tensor) and t.dtype in HALF else t  # noqa: E731
            args, kwargs = tree_map(cast, args), tree_map(cast, kwargs)
        return func(*args, **kwargs)


@contextlib.contextmanager
def cuda_like_bf16():
    with CudaAutocastRules(), torch.autocast("cpu", dtype=torch.bfloat16):
        yield


# ---- fixtures ----------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return Endo3R(ModelConfig.tiny()).eval()


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (64, 80, 3), dtype=np.uint8)
    return [np.roll(base, 2 * k, axis=1) for k in range(6)]  # a panning camera: DIS flow finds the motion


def _clip_batch(B: int = 1) -> dict:
    return plane_clip_batch(B, seed=1)


# ---- the harness itself can fail -------------------------------------------------------------------------------
def test_fake_device_enforces_cuda_placement_rules():
    with fake_device() as mode:
        x = torch.arange(6.0).reshape(2, 3).to(DEV)
        y = x * 2 + torch.ones(3, device=x.device) + torch.tensor(1.0)  # 0-dim host tensors are fine, as on CUDA
        assert y.device == DEV and y.cpu().tolist() == [[2.0, 4.0, 6.0], [8.0, 10.0, 12.0]]
        assert torch.tensor([1.0, 2.0], device=x.device).device == DEV
        with pytest.raises(RuntimeError, match="device mix"):
            _ = y + torch.ones(3)  # a factory without device=
        with pytest.raises(RuntimeError, match="device mix"):
            _ = y * torch.from_numpy(np.ones(3))
        with pytest.raises(RuntimeError):
            y.numpy()  # CUDA: "can't convert cuda:0 device type tensor to numpy"
        assert float(y.sum()) == 42.0 and mode.host_reads == ["_local_scalar_dense"]


def test_meta_device_catches_a_factory_without_device():
    with pytest.raises((RuntimeError, NotImplementedError)):
        _ = torch.empty(3, device="meta") + torch.ones(3)


def test_cuda_autocast_rules_refuse_half_linalg_and_upcast_cuda_fp32_ops():
    a = torch.eye(3).bfloat16()
    with cuda_like_bf16():
        with pytest.raises(TypeError, match="half-precision"):
            torch.linalg.inv(a)  # plain CPU autocast would cast it to fp32 and pass
        assert torch.nn.functional.layer_norm(a, (3,)).dtype == torch.float32
        assert torch.nn.functional.linear(torch.ones(2, 3), torch.ones(4, 3)).dtype == torch.bfloat16


# ---- the network ---------------------------------------------------------------------------------------------------
def test_tiny_network_runs_on_the_meta_device(tiny):
    net = copy.deepcopy(tiny).to("meta")
    with meta_device():
        out = net.train()(torch.empty(1, 3, 3, 32, 48, device="meta"))
        assert out["pts3d_world"].device == DEV and out["pts3d_world"].shape == (1, 3, 32, 48, 3)
        out["pts3d_world"].sum().backward()
        assert net.value_out.weight.grad.device == DEV
        net.eval()
        with torch.no_grad():
            for policy in ("append_all", "endo3r"):
                state = net.init_stream(build_policy(policy))
                for _ in range(3):
                    step = net.stream_step(state, torch.empty(1, 3, 32, 48, device="meta"))
                assert step.pts3d.device == DEV and state.policy.num_tokens > 0


def test_network_on_the_fake_device_matches_the_cpu_with_no_host_read(tiny):
    imgs = torch.rand(1, 3, 3, 32, 48, generator=torch.Generator().manual_seed(0)) * 2 - 1
    with torch.no_grad():
        ref = tiny(imgs)
    with fake_device() as mode, torch.no_grad():
        out = copy.deepcopy(tiny).to(DEV)(imgs.to(DEV))
        pts, conf = host(out["pts3d_world"]), host(out["conf"])
        reads = list(mode.host_reads)
    torch.testing.assert_close(pts, ref["pts3d_world"])
    torch.testing.assert_close(conf, ref["conf"])
    assert reads == []  # the forward queues kernels only: nothing waits for the device


# ---- losses and the Lightning step ------------------------------------------------------------------------------
def test_criterion_and_lightning_loss_on_the_fake_device_match_the_cpu():
    from endo3r.training.module import Endo3RLitModule

    torch.manual_seed(0)
    lit = Endo3RLitModule(ModelConfig.tiny().to_dict(), {}, {})
    batch = _clip_batch()
    torch.manual_seed(1)  # the memory dropout draws from the CPU generator on both devices here
    _, ref_loss, ref_details = lit._loss(batch)
    ref_loss.backward()
    ref_grad = lit.net.value_out.weight.grad.clone()
    lit.zero_grad(set_to_none=True)
    with fake_device() as mode:
        lit_dev = copy.deepcopy(lit).to(DEV)
        torch.manual_seed(1)
        _, loss, details = lit_dev._loss(to_dev(batch))
        details = {k: float(v) for k, v in details.items()}  # () device tensors: read here, inside the fake device
        loss.backward()
        loss = float(loss.detach())
        grad = host(lit_dev.net.value_out.weight.grad)
        # a batch left on the host is moved by the criterion itself
        torch.manual_seed(1)
        pred = lit_dev.net(batch["rgb"].to(DEV))
        before = len(mode.host_reads)
        loss_host_batch, _ = Criterion(principal_point=PIXEL_CENTRE)(pred, batch)
        criterion_reads = len(mode.host_reads) - before
        value_host_batch = float(loss_host_batch.detach())
    assert details.keys() == ref_details.keys()
    for k, v in ref_details.items():
        assert details[k] == pytest.approx(float(v), rel=1e-5, abs=1e-6), k
    assert loss == pytest.approx(float(ref_loss.detach()), rel=1e-5)
    assert value_host_batch == pytest.approx(float(ref_loss.detach()), rel=1e-5)
    # A handful per term (supervision masks, focal fallbacks, one read of the details), 14 when written; a host
    # read inside the per-frame or per-iteration loops of the camera fits would add dozens.
    assert criterion_reads <= 20, criterion_reads
    torch.testing.assert_close(grad, ref_grad, rtol=1e-3, atol=1e-5)  # through the unrolled camera fits


# ---- geometry with a torch path ----------------------------------------------------------------------------------
def _posed_pair(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(1, 200, 3, generator=g, dtype=torch.float64) * torch.tensor([40.0, 30.0, 20.0]) + torch.tensor(
        [-20.0, -15.0, 60.0], dtype=torch.float64
    )
    K = torch.tensor([[[50.0, 0, 24.0], [0, 50.0, 16.0], [0, 0, 1]]], dtype=torch.float64)
    uv = X[..., :2] / X[..., 2:] * 50.0 + torch.tensor([24.0, 16.0], dtype=torch.float64)
    return X, uv, K


def test_geometry_on_the_fake_device_matches_the_cpu():
    X, uv, K = _posed_pair()
    w = torch.ones(1, 200, dtype=torch.float64)
    T_wc0 = torch.eye(4, dtype=torch.float64)[None]
    T_wc1 = T_wc0.clone()
    T_wc1[0, :3, 3] = torch.tensor([2.0, 0.5, 0.0], dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(torch.arange(32.0), torch.arange(48.0), indexing="ij")[::-1], -1)[None]
    uv1 = grid + torch.tensor([1.0, 0.3])
    pts_cam = torch.cat([(grid - torch.tensor([24.0, 16.0])) / 40.0 * 70.0, torch.full((1, 32, 48, 1), 70.0)], -1)
    ref = {
        "gn": fit_T_cw(X, uv + 0.2, w, K, n_iters=4, n_plain=2),
        "sampson": sampson_distance(grid, uv1, T_wc0.float(), T_wc1.float(), K.float()),
        "focal": estimate_focal(pts_cam),
        "umeyama": umeyama_sim3(X[0], 2.0 * X[0] + 1.0),
        "scale_shift": fit_scale_shift(X[..., 0], 3.0 * X[..., 0] - 2.0),
    }
    with fake_device() as mode:
        d = to_dev({"X": X, "uv": uv + 0.2, "w": w, "K": K, "T0": T_wc0, "T1": T_wc1, "grid": grid, "uv1": uv1})
        gn = fit_T_cw(d["X"], d["uv"], d["w"], d["K"], n_iters=4, n_plain=2)
        gn_reads = list(mode.host_reads)
        out = {
            "gn": gn,
            "sampson": sampson_distance(d["grid"], d["uv1"], d["T0"].float(), d["T1"].float(), d["K"].float()),
            "focal": estimate_focal(pts_cam.to(DEV)),
            "umeyama": umeyama_sim3(d["X"][0], 2.0 * d["X"][0] + 1.0),
            "scale_shift": fit_scale_shift(d["X"][..., 0], 3.0 * d["X"][..., 0] - 2.0),
        }
        out = tree_map(lambda t: host(t) if isinstance(t, torch.Tensor) else t, out)
    assert gn_reads == []  # the streaming Gauss-Newton pose promises no host round trip
    for k in ref:
        for a, b in zip(
            ref[k] if isinstance(ref[k], tuple) else (ref[k],), out[k] if isinstance(out[k], tuple) else (out[k],)
        ):
            torch.testing.assert_close(b, a, msg=k)
    torch.testing.assert_close(out["focal"], torch.tensor([40.0]), rtol=1e-5, atol=1e-4)  # the analytic focal


# ---- the whole streaming loop ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "policy,pnp,pipeline",
    [
        ("spann3r", "pycolmap", False),
        ("endo3r", "gauss_newton", False),
        ("endo3r", "gauss_newton", True),
        ("endo3r_released", "pycolmap", False),
    ],
)
def test_reconstructor_on_the_fake_device_matches_the_cpu(tiny, frames, policy, pnp, pipeline):
    params = {"temporal_frames": 2} if policy.startswith("endo3r") else None
    kw = {"policy": policy, "policy_params": params, "pnp": {"backend": pnp}, "pipeline": pipeline, "fov": False}
    ref = Reconstructor(copy.deepcopy(tiny), **kw).run(frames)
    with fake_device():
        rec = Reconstructor(copy.deepcopy(tiny), device=DEV, **kw)
        out = rec.run(frames)
        tokens = rec.policy.num_tokens
        rec.close()
    assert len(out) == len(ref) == len(frames) and tokens > 0
    if pnp == "gauss_newton":
        # Unrolled Gauss-Newton on an untrained network's pointmap is ill-conditioned: last-bit differences between
        # op paths grow along the warm-started chain of cameras (and through the uncertainty check into the
        # memory), so only what precedes the first pose is compared; fit_T_cw itself is compared on a posed scene.
        np.testing.assert_allclose(out[0].pts3d_world, ref[0].pts3d_world, rtol=1e-5, atol=1e-5)
        for b in out:
            R = b.T_wc[:3, :3]
            assert np.isfinite(b.T_wc).all() and np.allclose(R @ R.T, np.eye(3), atol=1e-6)
        return
    for a, b in zip(ref, out):
        np.testing.assert_allclose(b.pts3d_world, a.pts3d_world, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(b.T_wc, a.T_wc, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(b.depth, a.depth, rtol=1e-4, atol=1e-4, equal_nan=True)
        assert b.pose_ok == a.pose_ok


def test_raft_flow_on_the_fake_device_matches_the_cpu(tmp_path, frames):
    from torchvision.models.optical_flow import raft_small

    from endo3r.backends.optical_flow import make_flow_backend

    torch.manual_seed(0)
    path = tmp_path / "raft_small.pth"
    torch.save(raft_small(weights=None).state_dict(), path)
    kw = {"model": "raft_small", "weights": str(path), "num_flow_updates": 2}
    ref = make_flow_backend("raft", **kw)(frames[0], frames[1])
    with fake_device():
        flow = make_flow_backend("raft", device="meta", **kw)(frames[0], frames[1])
    assert flow.shape == (64, 80, 2) and flow.dtype == np.float32
    np.testing.assert_allclose(flow, ref, rtol=1e-5, atol=1e-5)


# ---- mixed precision ---------------------------------------------------------------------------------------------
def test_training_step_under_bf16_autocast_keeps_losses_and_grads_fp32():
    from endo3r.training.module import Endo3RLitModule

    torch.manual_seed(0)
    lit = Endo3RLitModule(ModelConfig.tiny().to_dict(), {}, {})
    with cuda_like_bf16():
        pred, loss, details = lit._loss(_clip_batch())
    loss.backward()
    grads = [p.grad for p in lit.net.parameters() if p.grad is not None]
    assert pred["pts3d_world"].dtype == torch.float32 and loss.dtype == torch.float32  # the DPT heads run in fp32
    assert grads and all(g.dtype == torch.float32 and torch.isfinite(g).all() for g in grads)
    assert all(np.isfinite(v) for v in details.values())


@pytest.mark.parametrize(
    "policy,pnp", [("spann3r", "gauss_newton"), ("endo3r", "pycolmap"), ("endo3r_released", "gauss_newton")]
)
def test_streaming_under_bf16_autocast(tiny, frames, policy, pnp):
    params = {"temporal_frames": 2} if policy.startswith("endo3r") else None
    rec = Reconstructor(copy.deepcopy(tiny), policy=policy, policy_params=params, pnp={"backend": pnp}, fov=False)
    rec.amp_dtype = torch.bfloat16
    with CudaAutocastRules():  # the Reconstructor opens the autocast region around the network itself
        out = rec.run(frames)
    assert len(out) == len(frames) and rec.policy.num_tokens > 0
    assert all(np.isfinite(r.pts3d_world).all() and r.T_wc.dtype == np.float64 for r in out)
