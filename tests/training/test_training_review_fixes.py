"""Fixes of a training review: non-finite predictions / gradients stop the run before they reach a checkpoint, a
moved run folder resumes into last.ckpt, validation batches independent of data.num_workers, an init_ckpt of another
model size refused, trainer.max_steps checked, the random-init ViT-L warning."""

from __future__ import annotations

import logging
import shutil
from types import SimpleNamespace

import pytest
import torch
from _train_shards import first_clips, tiny_overrides
from test_training_data import _tiny_shard

from endo3r.geometry.camera import PIXEL_CENTRE
from endo3r.model.config import load_model_config
from endo3r.training.data import DataConfig, Endo3RDataModule, PackSource, clip_id, val_pipeline
from endo3r.training.module import Endo3RLitModule, nonfinite_tensors
from endo3r.training.train import compose, resume_checkpoint, run

CONF_ONLY = "loss.weights={flow: 0.0, depth: 0.0, conf: 1.0}"
QUIET = ["trainer.val_check_interval=100", "trainer.checkpoint_every_n_steps=100", CONF_ONLY]


def _module(**model_overrides) -> Endo3RLitModule:
    torch.manual_seed(0)
    cfg = load_model_config("tiny", [f"{k}={v}" for k, v in model_overrides.items()]).to_dict()
    return Endo3RLitModule(cfg, {"weights": {"flow": 0.1, "depth": 1.0, "conf": 1.0}}, {})


def _nonfinite_weights(path) -> list[str]:
    sd = torch.load(path, map_location="cpu", weights_only=True)["state_dict"]
    return nonfinite_tensors(sd)


# 1. non-finite predictions and gradients ------------------------------------------------------------------------


def test_nan_weights_give_nan_predictions_which_raise_in_training_and_validation(shards):
    batch = first_clips(shards.cache, 2)
    m = _module()
    with torch.no_grad():
        m.net.dust3r.patch_embed.proj.weight[0, 0, 0, 0] = float("nan")
    # the criterion alone scores this network 0 (it masks the NaN pixels out), so the module must look itself
    pred = m.net(batch["rgb"])
    loss, _ = m.criterion(pred, batch)
    assert torch.isnan(pred["pts3d_world"]).all() and torch.isfinite(loss)
    with pytest.raises(FloatingPointError, match=r"non-finite predictions \(pts3d_world, conf\).*sequence_0000") as e:
        m.training_step(batch, 0)
    assert "dust3r.patch_embed.proj.weight" in str(e.value)  # names the poisoned weight
    with pytest.raises(FloatingPointError, match="non-finite predictions"):
        m.validation_step(batch, 0)


def test_finite_weights_pass_the_prediction_check(shards):
    batch = first_clips(shards.cache, 1)
    m = _module()
    pred, loss, _ = m._loss(batch)
    assert torch.isfinite(loss) and torch.isfinite(pred["pts3d_world"]).all()


def _with_grads(m: Endo3RLitModule, scaler) -> Endo3RLitModule:
    for p in m.net.parameters():
        p.grad = torch.zeros_like(p)
    m.net.dust3r.patch_embed.proj.weight.grad[0, 0, 0, 0] = float("inf")
    m._trainer = SimpleNamespace(precision_plugin=SimpleNamespace(scaler=scaler), world_size=1, global_step=7)
    return m


def test_a_nonfinite_gradient_raises_without_a_grad_scaler_and_is_left_to_one():
    m = _with_grads(_module(), scaler=None)  # 32-true / bf16-mixed
    with pytest.raises(FloatingPointError, match=r"non-finite gradient at global step 7.*patch_embed\.proj\.weight"):
        m.on_before_optimizer_step(None)
    m = _with_grads(_module(), scaler=object())  # 16-mixed: the GradScaler skips the step itself
    m.on_before_optimizer_step(None)
    for p in m.net.parameters():  # finite gradients pass
        p.grad = torch.ones_like(p)
    m._trainer.precision_plugin.scaler = None
    m.on_before_optimizer_step(None)


def test_a_nan_gradient_stops_the_run_before_the_step_and_no_checkpoint_is_poisoned(shards, tmp_path):
    """A finite loss whose gradient is NaN (sqrt at 0): before the fix the weights became NaN, training went on with
    loss 0 and last.ckpt held NaN tensors."""
    from endo3r.losses import Criterion

    real = Criterion(weights={"flow": 0.0, "depth": 0.0, "conf": 1.0}, principal_point=PIXEL_CENTRE)
    calls = {"n": 0}

    def criterion(pred, batch):
        loss, details = real(pred, batch)
        calls["n"] += 1
        if calls["n"] == 2:
            p = pred["pts3d_world"]
            loss = loss + torch.sqrt((p - p.detach()).abs().sum())  # value 0, gradient NaN
        return loss, details

    run_dir = tmp_path / "run"
    with pytest.raises(FloatingPointError, match="non-finite gradient at global step 1"):
        run(compose(tiny_overrides(shards, run_dir, "trainer.max_steps=4", *QUIET)), criterion=criterion)
    saved = sorted((run_dir / "checkpoints").glob("*.ckpt"))
    assert saved, "the exception checkpoint of the last good step is kept"
    for path in saved:
        assert _nonfinite_weights(path) == [], path
    assert resume_checkpoint(run_dir)[1] == 1  # the step before the bad batch, not past it


def test_resuming_a_poisoned_checkpoint_fails_at_once_and_saves_nothing(shards, tmp_path, caplog):
    run_dir = tmp_path / "run"
    run(compose(tiny_overrides(shards, run_dir, "trainer.max_steps=1", *QUIET)))
    last = run_dir / "checkpoints" / "last.ckpt"
    ckpt = torch.load(last, map_location="cpu", weights_only=True)
    ckpt["state_dict"]["net.dust3r.patch_embed.proj.weight"][0, 0, 0, 0] = float("nan")
    torch.save(ckpt, last)
    before = sorted(p.name for p in (run_dir / "checkpoints").iterdir())
    # refused before the fit (train.check_resume_finite); the fit's own check raised only after the run's config
    # was rewritten
    with pytest.raises(ValueError, match=r"last\.ckpt \(step 1\): 1 tensor\(s\) of its weights hold NaN or inf"):
        run(compose(tiny_overrides(shards, run_dir, "trainer.max_steps=3", *QUIET)))
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == before
    assert checkpoint_global_step(last) == 1


def checkpoint_global_step(path) -> int:
    return torch.load(path, map_location="cpu", weights_only=True)["global_step"]


# 2. a moved run folder ------------------------------------------------------------------------------------------


def test_a_moved_run_folder_resumes_into_last_ckpt(shards, tmp_path):
    old, new = tmp_path / "old", tmp_path / "new"
    run(compose(tiny_overrides(shards, old, "trainer.max_steps=2", *QUIET)))
    shutil.move(old, new)
    run(compose(tiny_overrides(shards, new, "trainer.max_steps=3", *QUIET)))
    names = sorted(p.name for p in (new / "checkpoints").glob("last*.ckpt"))
    assert names == ["last.ckpt"]
    assert checkpoint_global_step(new / "checkpoints" / "last.ckpt") == 3
    assert resume_checkpoint(new) == (new / "checkpoints" / "last.ckpt", 3)


# 3. validation batches independent of data.num_workers ----------------------------------------------------------


def _val_batches(dataset, num_workers: int) -> list[list[str]]:
    loader = torch.utils.data.DataLoader(dataset, batch_size=None, num_workers=num_workers)
    return sorted([clip_id(m) for m in batch["meta"]] for batch in loader)


def test_validation_batches_are_the_first_ones_of_the_shards_whatever_the_workers(tmp_path):
    sizes = {"a": 3, "b": 2, "c": 4}
    urls = [_tiny_shard(tmp_path / f"{s}.tar", s, n) for s, n in sizes.items()]
    source = PackSource("d", 1.0, [], urls, dict(zip(urls, sizes.values(), strict=True)))
    assert (source.train_samples, source.val_samples) == (0, 9)
    # batch size 2, each shard batched alone: a0 a1 | a2 | b0 b1 | c0 c1 | c2 c3; the first 4 of them
    expected = sorted([["d/a/0", "d/a/1"], ["d/a/2"], ["d/b/0", "d/b/1"], ["d/c/0", "d/c/1"]])
    dataset = val_pipeline(source, DataConfig(batch_size=2, val_batches=4))
    assert dataset.max_workers() == 3
    for workers in (0, 1, 2, 4):
        assert _val_batches(dataset, min(workers, dataset.max_workers())) == expected, workers
    everything = val_pipeline(source, DataConfig(batch_size=2, val_batches=0))
    assert _val_batches(everything, 2) == sorted([*expected, ["d/c/2", "d/c/3"]])


def test_a_shard_without_a_clip_count_is_refused_naming_it(tmp_path):
    urls = [_tiny_shard(tmp_path / f"{s}.tar", s, 2) for s in ("a", "b")]
    with pytest.raises(ValueError, match=rf"dataset 'd': shard {urls[1]} has no clip count \(shard_samples holds None"):
        PackSource("d", 1.0, [], urls, {urls[0]: 2})
    with pytest.raises(ValueError, match=rf"shard {urls[0]} has no clip count \(shard_samples holds -1"):
        PackSource("d", 1.0, urls[:1], urls[1:], {urls[0]: -1, urls[1]: 2})


def test_the_datamodule_validates_the_same_batches_for_any_num_workers(shards):
    got = {}
    for workers in (0, 1, 2, 4):
        cfg = DataConfig(batch_size=1, num_workers=workers, val_batches=2, prepare_overrides=shards.overrides)
        dm = Endo3RDataModule("two", str(shards.cache), cfg, shards.configs)
        dm.setup("fit")
        got[workers] = [sorted(clip_id(m) for b in loader for m in b["meta"]) for loader in dm.val_dataloader()]
    assert [len(clips) for clips in got[0]] == [2, 2]  # val_batches of batch_size 1 from each of the two datasets
    assert got[1] == got[0] and got[2] == got[0] and got[4] == got[0]


# 4. init_ckpt of another model size ------------------------------------------------------------------------------


def test_an_init_ckpt_of_another_model_size_is_refused_naming_the_file_and_keys(tmp_path):
    other = tmp_path / "other.pth"
    torch.save({"model": _module(enc_embed_dim=32, dec_embed_dim=32).net.state_dict()}, other)
    m = _module()
    m.init_ckpt = str(other)
    with pytest.raises(ValueError, match=rf"init_ckpt: {other} \(spann3r layout\).*another shape \(dust3r\.\S+ file"):
        m.load_init()


def test_init_ckpt_missing_keys_allowed_only_for_the_memory_modules_of_a_dust3r_file(tmp_path):
    sd = _module().net.state_dict()
    backbone = {k[len("dust3r.") :]: v for k, v in sd.items() if k.startswith("dust3r.")}
    dust3r = tmp_path / "dust3r.pth"
    torch.save({"model": backbone}, dust3r)
    m = _module()
    m.init_ckpt = str(dust3r)
    m.load_init()  # the memory modules are not in a DUSt3R file: trained from scratch, as Spann3R does
    assert torch.equal(m.net.dust3r.patch_embed.proj.weight, sd["dust3r.patch_embed.proj.weight"])

    no_head = tmp_path / "no_head.pth"
    torch.save({"model": {k: v for k, v in backbone.items() if not k.startswith("downstream_head1.")}}, no_head)
    m.init_ckpt = str(no_head)
    with pytest.raises(ValueError, match=r"no_head\.pth \(dust3r layout\).*missing from it \(e\.g\. \['dust3r\.down"):
        m.load_init()

    no_memory = tmp_path / "no_memory.pth"
    torch.save({"model": {k: v for k, v in sd.items() if not k.startswith("value_encoder.")}}, no_memory)
    m.init_ckpt = str(no_memory)
    with pytest.raises(ValueError, match=r"no_memory\.pth \(spann3r layout\).*missing.*value_encoder\."):
        m.load_init()


# config checks ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("value", ["0", "-1"])
def test_max_steps_must_be_positive(value):
    with pytest.raises(ValueError, match=rf"config key trainer\.max_steps must be a positive.*got {value}"):
        compose([f"trainer.max_steps={value}"])


def test_a_vit_l_from_random_weights_warns_once(tmp_path, caplog):
    # accelerator=cpu: on a machine without a GPU `auto` now stops at the accelerator check, before this warning
    overrides = [
        "model=full",
        "trainer.accelerator=cpu",
        f"run_dir={tmp_path / 'run'}",
        f"cache_root={tmp_path / 'no_cache'}",
    ]
    with caplog.at_level(logging.WARNING, logger="endo3r.training.train"), pytest.raises(FileNotFoundError):
        run(compose(overrides))  # stops at the data setup, after the warning and before building the network
    warned = [r.getMessage() for r in caplog.records if "random weights" in r.getMessage()]
    assert len(warned) == 1 and "init_ckpt=" in warned[0] and "MonST3R" in warned[0] and "spann3r.pth" in warned[0]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="endo3r.training.train"), pytest.raises(FileNotFoundError):
        run(compose([*overrides, "model=tiny"]))
    assert not [r for r in caplog.records if "random weights" in r.getMessage()]
