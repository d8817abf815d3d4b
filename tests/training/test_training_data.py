"""Endo3RDataModule against the pack shards: the batch contract, mix proportions, held-out validation, errors."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
import torch
from _train_shards import CLIP, MIX_WEIGHTS, H, W

from endo3r.training.data import DataConfig, Endo3RDataModule, collate, sample_to_contract, train_pipeline
from tests._hints import clone_folder

CONTRACT = {
    "rgb": ((CLIP, 3, H, W), torch.float32),
    "K": ((3, 3), torch.float32),
    "T_wc": ((CLIP, 4, 4), torch.float32),
    "depth": ((CLIP, H, W), torch.float32),
    "depth_valid": ((CLIP, H, W), torch.bool),
    "flow_fwd": ((CLIP - 1, 2, H, W), torch.float32),
    "flow_valid": ((CLIP - 1, H, W), torch.bool),
    "depth_pseudo": ((CLIP, H, W), torch.float32),
    "depth_pseudo_valid": ((CLIP, H, W), torch.bool),
}


def datamodule(shards, mix="synthetic", **data) -> Endo3RDataModule:
    cfg = {"num_workers": 0, "batch_size": 2, "samples_per_epoch": 4, "prepare_overrides": shards.overrides, **data}
    return Endo3RDataModule(mix, str(shards.cache), DataConfig(**cfg), shards.configs)


def raw_samples(urls: list[str]) -> dict[str, dict]:
    """Every sample of the shards as plain webdataset decodes it, by (sequence, first frame)."""
    import webdataset as wds

    out = {}
    for s in wds.WebDataset(urls, shardshuffle=False, empty_check=False).decode():
        out[(s["meta.json"]["sequence"], s["meta.json"]["frames"][0])] = s
    return out


def test_train_batch_is_the_contract_and_matches_the_shards(shards):
    dm = datamodule(shards)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert set(batch) == set(CONTRACT) | {"sup", "meta"}
    for key, (shape, dtype) in CONTRACT.items():
        assert tuple(batch[key].shape) == (2, *shape), key
        assert batch[key].dtype == dtype, key
    assert set(batch["sup"]) == {"conf", "flow", "depth", "metric"}
    for flag in batch["sup"].values():
        assert flag.dtype == torch.bool and flag.shape == (2,)
    # The synthetic dataset has every label (stereo depth, GT pose, flow, pseudo-depth; metric: true).
    assert all(bool(f.all()) for f in batch["sup"].values())
    assert len(batch["meta"]) == 2 and batch["rgb"].min() >= -1 and batch["rgb"].max() <= 1

    (source,) = dm.sources
    raw = raw_samples(source.train_urls)
    for b, meta in enumerate(batch["meta"]):
        s = raw[(meta["sequence"], meta["frames"][0])]
        assert meta["dataset"] == "synthetic"
        np.testing.assert_allclose(batch["rgb"][b].numpy(), s["rgb.npy"].transpose(0, 3, 1, 2) / 127.5 - 1, atol=1e-6)
        np.testing.assert_allclose(batch["K"][b].numpy(), s["k.npy"], rtol=1e-6)
        np.testing.assert_allclose(batch["T_wc"][b].numpy(), s["t_wc.npy"], rtol=1e-5, atol=1e-5)
        depth = s["depth.npy"].astype(np.float32)
        valid = np.isfinite(depth) & (depth > 0)
        np.testing.assert_array_equal(batch["depth_valid"][b].numpy(), valid)
        np.testing.assert_array_equal(batch["depth"][b].numpy(), np.where(np.isfinite(depth), depth, 0))
        np.testing.assert_array_equal(
            batch["flow_fwd"][b].numpy(), s["flow_fwd.npy"].astype(np.float32).transpose(0, 3, 1, 2)
        )
        np.testing.assert_array_equal(batch["flow_valid"][b].numpy(), s["flow_valid.npy"])
        np.testing.assert_array_equal(batch["depth_pseudo_valid"][b].numpy(), s["depth_pseudo_valid.npy"])
        np.testing.assert_array_equal(batch["depth_pseudo"][b].numpy(), s["depth_pseudo.npy"].astype(np.float32))


def test_training_uses_only_the_training_sequences_and_validation_the_held_out_one(shards):
    dm = datamodule(shards, samples_per_epoch=12)
    dm.setup("fit")
    (source,) = dm.sources
    units = sorted({p.split("/")[-2] for p in source.train_urls + source.val_urls})
    assert len(units) == 2 and all(units[1] in p for p in source.val_urls)
    seen = {m["sequence"] for batch in dm.train_dataloader() for m in batch["meta"]}
    assert seen == {units[0]}
    (val,) = dm.val_dataloader()
    metas = [m for batch in val for m in batch["meta"]]
    assert {m["sequence"] for m in metas} == {units[1]}
    # The held-out sequence, read once in order: every clip exactly once (val_batches=4 > 3 clips / 2 per batch).
    assert len(metas) == source.val_samples == 3
    assert dm.val_names == ["synthetic"]


def test_epoch_length_counts_batches(shards):
    dm = datamodule(shards, samples_per_epoch=7, batch_size=2)
    dm.setup("fit")
    assert sum(1 for _ in dm.train_dataloader()) == 7 // 2


def _dataset_draws(shards, seed: int, n: int) -> list[str]:
    dm = datamodule(shards, mix="two", val_sequences=0, batch_size=1, shuffle_buffer=0, seed=seed, samples_per_epoch=n)
    dm.setup("fit")
    pipe = train_pipeline(dm.sources, dm.cfg)
    return [batch["meta"][0]["dataset"] for batch in pipe]


def test_mix_proportions_follow_the_weights_and_the_seed(shards):
    n = 300
    draws = _dataset_draws(shards, seed=3, n=n)
    assert len(draws) == n
    p = MIX_WEIGHTS["synthetic"] / sum(MIX_WEIGHTS.values())
    share = Counter(draws)["synthetic"] / n
    # Binomial: 4 standard deviations (about 0.1 at n=300) makes a false failure vanishingly rare.
    assert abs(share - p) < 4 * math.sqrt(p * (1 - p) / n), share
    assert _dataset_draws(shards, seed=3, n=60) == draws[:60]
    assert _dataset_draws(shards, seed=4, n=60) != draws[:60]


def test_missing_pack_output_names_the_prepare_command(shards, tmp_path, monkeypatch):
    monkeypatch.chdir(clone_folder(tmp_path, own_venv=True))  # hints in a clone's make form: the form under test
    dm = Endo3RDataModule(
        "synthetic", str(tmp_path / "empty_cache"), DataConfig(prepare_overrides=shards.overrides), shards.configs
    )
    with pytest.raises(FileNotFoundError, match=r"make prepare-data MIX=synthetic ARGS=.*clip_len=4") as err:
        dm.setup("fit")
    assert f"--configs-dir {shards.configs}" in str(err.value)  # the run's configs, not the repository's


def test_raw_data_not_made_yet_names_the_prepare_command(shards, tmp_path, monkeypatch):
    monkeypatch.chdir(clone_folder(tmp_path, own_venv=True))  # hints in a clone's make form: the form under test
    raw = tmp_path / "not_rendered"
    overrides = [*shards.overrides, f"datasets.synthetic.source.root={raw}"]
    dm = Endo3RDataModule("synthetic", str(tmp_path / "cache"), DataConfig(prepare_overrides=overrides), shards.configs)
    want = r"does not exist \(the first `make prepare-data` renders it.*prepare the training data first: make prepare"
    with pytest.raises(FileNotFoundError, match=want):
        dm.setup("fit")
    assert not raw.exists()  # training never renders


def test_a_manifest_shard_without_its_clip_count_is_refused_naming_the_shard(shards, monkeypatch):
    import copy

    import pipeline.plan

    real = pipeline.plan.load_final
    dropped = []

    def without_one_count(plan):
        records = copy.deepcopy(real(plan))
        uid = sorted(records)[-1]  # a held-out sequence: its count plans the validation cap
        dropped.append(records[uid].info["shards"][0].pop("samples"))
        return records

    monkeypatch.setattr(pipeline.plan, "load_final", without_one_count)
    with pytest.raises(
        ValueError, match=r"manifest\.json: units\['.*'\]\.info\.shards\[0\] \(shard .*\.tar\) has samples=None"
    ):
        datamodule(shards).setup("fit")
    assert dropped and dropped[0] > 0


def test_too_few_sequences_for_validation_is_a_config_error(shards):
    with pytest.raises(ValueError, match="data.val_sequences=2"):
        datamodule(shards, val_sequences=2).setup("fit")


def test_absent_labels_are_zeros_with_flags_off():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (3, 16, 16, 3), dtype=np.uint8)
    meta = {"dataset": "video_only", "sequence": "s", "frames": [0, 1, 2]}
    meta["supervision"] = {"conf": True, "flow": True, "depth": True, "metric": True}
    bare = sample_to_contract({"__key__": "a", "rgb.npy": rgb, "meta.json": dict(meta)})
    for key in ("K", "T_wc", "depth", "flow_fwd", "depth_pseudo"):
        assert not bare[key].any(), key
    for key in ("depth_valid", "flow_valid", "depth_pseudo_valid"):
        assert bare[key].dtype == torch.bool and not bare[key].any(), key
    # Flags claimed by the meta but without labels are switched off; metric is a property of the dataset.
    assert bare["sup"] == {"conf": False, "flow": False, "depth": False, "metric": True}

    flow = rng.normal(size=(2, 16, 16, 2)).astype(np.float16)
    flow[0, 0, 0, 0] = np.inf  # an overflowed float16 label: invalid and zeroed, never a NaN source
    full = sample_to_contract(
        {
            "__key__": "b",
            "rgb.npy": rgb,
            "meta.json": dict(meta),
            "flow_fwd.npy": flow,
            "flow_valid.npy": np.ones((2, 16, 16), bool),
        }
    )
    assert full["sup"]["flow"] and not full["flow_valid"][0, 0, 0] and full["flow_fwd"][0, :, 0, 0].eq(0).all()
    np.testing.assert_array_equal(full["flow_fwd"][1].numpy(), flow[1].astype(np.float32).transpose(2, 0, 1))
    batch = collate([bare, full])
    assert batch["sup"]["flow"].tolist() == [False, True]
    assert batch["flow_fwd"].shape == (2, 2, 2, 16, 16) and batch["meta"][1]["dataset"] == "video_only"


def test_wrong_field_shape_names_the_sample():
    rgb = np.zeros((3, 16, 16, 3), np.uint8)
    with pytest.raises(ValueError, match=r"'clip7'.*depth.npy.*\(3, 16, 16\)"):
        sample_to_contract({"__key__": "clip7", "rgb.npy": rgb, "meta.json": {}, "depth.npy": np.zeros((2, 16, 16))})


def test_collate_refuses_mixed_clip_lengths():
    a = sample_to_contract({"__key__": "a", "rgb.npy": np.zeros((3, 16, 16, 3), np.uint8), "meta.json": {}})
    b = sample_to_contract({"__key__": "b", "rgb.npy": np.zeros((4, 16, 16, 3), np.uint8), "meta.json": {}})
    with pytest.raises(ValueError, match="'rgb' has different shapes"):
        collate([a, b])


def clip_counts(urls: list[str]) -> dict[str, int]:
    """Shard path -> the distinct sample keys its tar holds, as far as it reads (a whole shard: the clip count the
    pack manifest records for it)."""
    import tarfile

    counts = {}
    for url in urls:
        keys = set()
        try:
            with tarfile.open(url) as tar:
                for member in tar:
                    keys.add(member.name.split(".", 1)[0])
        except (tarfile.ReadError, EOFError):
            pass  # a truncated tar: the keys before the cut
        counts[url] = len(keys)
    return counts


def _tiny_shard(path, sequence: str, n: int) -> str:
    """A tar shard of `n` minimal contract samples (2 frames of 4x4 rgb) of one sequence."""
    import io
    import json

    import webdataset as wds

    with wds.TarWriter(str(path)) as sink:
        for i in range(n):
            buf = io.BytesIO()
            np.save(buf, np.zeros((2, 4, 4, 3), np.uint8))
            meta = {"dataset": "d", "sequence": sequence, "frames": [i, i + 1], "supervision": {}}
            sink.write({"__key__": f"{sequence}/{i:06d}", "rgb.npy": buf.getvalue(), "meta.json": json.dumps(meta)})
    return str(path)


def test_every_clip_is_equally_likely_whatever_its_shard_size(tmp_path):
    """`pack` writes shards per sequence, so their sizes differ (a 1-clip tail shard next to a 9-clip one). A drawn
    shard yields all its clips, so uniform shard draws already give every clip the same rate: the lone clip 1 in 10
    (drawing shards by clip count would square the sizes: 1 in 82)."""
    from endo3r.training.data import PackSource, SeededMix

    urls = [_tiny_shard(tmp_path / "short.tar", "short", 1), _tiny_shard(tmp_path / "long.tar", "long", 9)]
    source = PackSource("d", 1.0, urls, [], clip_counts(urls))
    assert (source.train_samples, source.val_samples) == (10, 0)  # 1 + 9 clips, counted from the tars
    stream = iter(SeededMix([source], [1.0], shuffle=0, seed=0))
    n = 1000
    share = sum(next(stream)["meta"]["sequence"] == "short" for _ in range(n)) / n
    assert abs(share - 0.1) < 4 * math.sqrt(0.1 * 0.9 / n), share


def test_segments_of_one_video_are_held_out_together(shards, monkeypatch):
    """Units whose pack info names the same `video` (Endomapper's segments of one recording) count as one sequence
    for `val_sequences`: one of them validating while the others train would leak the same footage."""
    import copy

    import pipeline.plan

    real = pipeline.plan.load_final

    def one_video(plan):
        records = copy.deepcopy(real(plan))
        if records is not None and plan.spec.name == "pack":
            for rec in records.values():
                rec.info["video"] = "case1"
        return records

    dm = datamodule(shards)
    dm.setup("fit")
    assert dm.sources[0].train_urls and dm.sources[0].val_urls  # two videos: the last one validates
    monkeypatch.setattr(pipeline.plan, "load_final", one_video)
    with pytest.raises(ValueError, match=r"data.val_sequences=1: dataset 'synthetic' has only 1 sequence"):
        datamodule(shards).setup("fit")


@pytest.mark.parametrize("entry", [None, {"samples": 3}, {"shard": 7}])
def test_a_malformed_manifest_shard_entry_is_refused_naming_it(shards, monkeypatch, entry):
    # a hand-edited or foreign manifest: a bare KeyError / TypeError named nothing
    import copy

    import pipeline.plan

    real = pipeline.plan.load_final

    def malformed(plan):
        records = copy.deepcopy(real(plan))
        records[sorted(records)[0]].info["shards"][0] = entry
        return records

    monkeypatch.setattr(pipeline.plan, "load_final", malformed)
    with pytest.raises(ValueError, match=r"info\.shards\[0\] is .*, expected a mapping with the shard's file name"):
        datamodule(shards).setup("fit")
