"""`ModelConfig.principal_point`: the convention K is recovered with, carried by the checkpoint to inference."""

import numpy as np
import pytest
import torch

from endo3r.losses import estimate_K
from endo3r.model import Endo3R, ModelConfig, load_model_config
from endo3r.model.cameras import intrinsics_from_pointmap
from endo3r.model.checkpoint import read_checkpoint

H, W, F = 24, 32, 30.0


def _pointmap(cx: float, cy: float) -> torch.Tensor:
    """(1, H, W, 3) camera-frame pointmap of a tilted plane seen by camera (F, cx, cy), pixel centres at integers."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z = 50.0 + 0.4 * u + 0.2 * v
    return torch.from_numpy(np.stack([(u - cx) / F * z, (v - cy) / F * z, z], -1))[None]


@pytest.mark.parametrize("recover", [intrinsics_from_pointmap, estimate_K], ids=["inference", "training"])
def test_pixel_centre_recovers_a_pixel_centred_camera_exactly_half_size_is_half_a_pixel_off(recover):
    cx, cy = (W - 1) / 2, (H - 1) / 2  # the exact centre: this project's generator / rectify / fit_image camera
    pts = _pointmap(cx, cy)
    K = recover(pts, principal_point="pixel_centre")[0]
    np.testing.assert_allclose(K[:2, 2].numpy(), [cx, cy], atol=1e-12)
    np.testing.assert_allclose(K[[0, 1], [0, 1]].numpy(), [F, F], rtol=1e-6)
    old = recover(pts, principal_point="half_size")[0]
    np.testing.assert_allclose(old[:2, 2].numpy() - [cx, cy], [0.5, 0.5], atol=1e-12)
    with pytest.raises(ValueError, match=r"principal_point='centre'.*'pixel_centre', 'half_size'"):
        recover(pts, principal_point="centre")


def _save(path, cfg: dict | None, lightning: bool = False):
    sd = Endo3R(ModelConfig.tiny()).state_dict()
    if lightning:
        torch.save({"state_dict": {f"net.{k}": v for k, v in sd.items()}, "hyper_parameters": {"model_cfg": cfg}}, path)
    else:
        torch.save({"model": sd} if cfg is None else {"model": sd, "model_config": cfg}, path)
    return path


def _network(path, model=None):
    from endo3r.options import ReconstructorOptions, load_network

    return load_network(ReconstructorOptions(ckpt=str(path), model=model), "test").model


@pytest.mark.parametrize("convention", ["pixel_centre", "half_size"])
def test_a_recorded_checkpoint_keeps_its_convention_whatever_config_builds_the_network(tmp_path, convention):
    from endo3r.export.checkpoint import export_weights

    cfg = load_model_config("tiny", [f"principal_point={convention}"]).to_dict()
    path = _save(tmp_path / "run.ckpt", cfg, lightning=True)
    exported = export_weights(path, tmp_path / "mine.pth")
    assert torch.load(exported, weights_only=True)["model_config"]["principal_point"] == convention
    for f in (path, exported):
        assert read_checkpoint(f).principal_point == convention
        assert _network(f).cfg.principal_point == convention
        # model=<name> picks the structure; the convention stays the weights'
        assert _network(f, "tiny160").cfg.principal_point == convention
    relabelled = export_weights(path, tmp_path / "named.pth", model="tiny160")
    assert read_checkpoint(relabelled).model_config["principal_point"] == convention


def test_old_recorded_and_public_layout_checkpoints_run_at_half_size(tmp_path):
    old = ModelConfig.tiny().to_dict()
    del old["principal_point"]  # recorded before the setting existed: trained about (W/2, H/2)
    files = [
        _save(tmp_path / "old.pth", old),
        _save(tmp_path / "old.ckpt", old, lightning=True),
        _save(tmp_path / "public.pth", None),  # the released layout: weights only
    ]
    for f in files:
        assert read_checkpoint(f).principal_point == "half_size", f
        assert _network(f).cfg.principal_point == "half_size", f
        # `model=full ckpt=<public file>` alike: the YAML's default (a new training's) does not apply
        assert _network(f, "tiny").cfg.principal_point == "half_size", f
    bad = ModelConfig.tiny().to_dict() | {"principal_point": "corner"}
    with pytest.raises(ValueError, match=r"bad\.pth: its model config records principal_point='corner'"):
        _network(_save(tmp_path / "bad.pth", bad), "tiny")


def test_the_reconstructor_recovers_K_with_the_loaded_networks_convention(tmp_path):
    from endo3r.options import ReconstructorOptions, build_reconstructor

    frames = [np.full((64, 80, 3), 90 + 10 * i, np.uint8) for i in range(3)]
    got = {}
    for name, cfg in (("public.pth", None), ("mine.pth", ModelConfig.tiny().to_dict())):
        net = _network(_save(tmp_path / name, cfg))
        rec = build_reconstructor(net, ReconstructorOptions(ckpt="x", flow=None, fov=False))
        try:
            got[name] = rec.run(frames)[0].K[:2, 2]
        finally:
            rec.close()
    np.testing.assert_array_equal(got["public.pth"], [40.0, 32.0])
    np.testing.assert_array_equal(got["mine.pth"], [39.5, 31.5])


def test_new_trainings_get_pixel_centre():
    for name in ("full", "tiny", "tiny160"):
        assert load_model_config(name).principal_point == "pixel_centre"
    with pytest.raises(ValueError, match=r"model.principal_point='W/2'"):
        load_model_config("tiny", ["principal_point=W/2"])


def test_loading_a_checkpoint_leaves_the_callers_config_and_other_networks_alone(tmp_path):
    from endo3r.model.checkpoint import load_checkpoint

    cfg = ModelConfig.tiny()
    a, b = Endo3R(cfg), Endo3R(cfg)
    load_checkpoint(a, _save(tmp_path / "public.pth", None))
    assert a.cfg.principal_point == a.dust3r.cfg.principal_point == "half_size"
    assert cfg.principal_point == b.cfg.principal_point == b.dust3r.cfg.principal_point == "pixel_centre"


def test_the_reconstructor_reads_the_convention_of_a_checkpoint_loaded_after_it_was_built(tmp_path):
    from endo3r.model.checkpoint import load_checkpoint
    from endo3r.options import ReconstructorOptions, build_reconstructor

    net = Endo3R(ModelConfig.tiny())
    rec = build_reconstructor(net, ReconstructorOptions(ckpt="x", flow=None, fov=False))
    load_checkpoint(net, _save(tmp_path / "public.pth", None))  # a new cfg: half_size
    try:
        K = rec.run([np.full((64, 80, 3), 90 + 10 * i, np.uint8) for i in range(3)])[0].K
    finally:
        rec.close()
    np.testing.assert_array_equal(K[:2, 2], [40.0, 32.0])


def test_every_camera_helper_takes_the_convention_from_its_caller():
    # one default (ModelConfig's) for the concept: a helper's own would silently disagree with the network's
    import inspect

    from endo3r.losses import depth_loss, flow_loss, predicted_depth

    for helper in (intrinsics_from_pointmap, estimate_K, flow_loss, predicted_depth, depth_loss):
        p = inspect.signature(helper).parameters["principal_point"]
        assert p.kind is p.KEYWORD_ONLY and p.default is p.empty, helper.__name__
    with pytest.raises(TypeError, match="principal_point"):
        estimate_K(_pointmap((W - 1) / 2, (H - 1) / 2))
