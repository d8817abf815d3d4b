"""What the training data contract makes of a packed sample and a mix: depth 0 is invalid (pack writes it where
there is no GT), `conf` is off for a clip without one valid depth pixel, the workers' shares add up to the epoch's
batches (none dropped), and a dataset of weight zero is left out of the mix, validation included."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import yaml

from endo3r.training.data import DataConfig, Endo3RDataModule, EpochBatches, sample_to_contract

T, H, W = 2, 3, 4


def _sample(depth: np.ndarray) -> dict:
    return {
        "__key__": "toy/s0/000000",
        "rgb.npy": np.zeros((T, H, W, 3), np.uint8),
        "t_wc.npy": np.tile(np.eye(4), (T, 1, 1)),
        "depth.npy": depth.astype(np.float16),
        "meta.json": {
            "dataset": "toy",
            "sequence": "s0",
            "frames": [0, 1],
            "supervision": {"conf": True, "flow": False, "depth": False, "metric": True},
        },
    }


def test_depth_zero_is_invalid_as_the_contract_says():
    depth = np.full((T, H, W), 40.0)
    depth[:, 0, :] = 0.0  # pack writes 0 outside the field of view and where the GT has none
    item = sample_to_contract(_sample(depth))
    assert item["depth_valid"].sum().item() == T * (H - 1) * W
    assert not item["depth_valid"][:, 0, :].any()
    assert item["sup"]["conf"] is True


def test_conf_is_off_for_a_clip_without_a_valid_depth_pixel():
    item = sample_to_contract(_sample(np.zeros((T, H, W))))
    assert item["sup"]["conf"] is False and item["sup"]["metric"] is True


def test_the_workers_shares_add_up_to_the_epochs_batches():
    batches = EpochBatches(mix=None, batch_size=2, n_batches=5)
    for n in (1, 2, 3, 4, 7):
        shares = [batches.worker_share(w, n) for w in range(n)]
        assert sum(shares) == 5 and max(shares) - min(shares) <= 1, (n, shares)


def test_a_dataset_of_weight_zero_is_left_out_of_the_mix(shards, tmp_path):
    configs = tmp_path / "configs"
    shutil.copytree(shards.configs, configs)
    mix = {"datasets": [{"name": "synthetic", "weight": 1.0}, {"name": "synthetic_b", "weight": 0.0}]}
    (configs / "mixes" / "zero.yaml").write_text(yaml.safe_dump(mix))
    cfg = DataConfig(num_workers=0, batch_size=2, samples_per_epoch=4, prepare_overrides=shards.overrides)
    dm = Endo3RDataModule("zero", str(shards.cache), cfg, configs)
    dm.setup("fit")
    assert [s.name for s in dm.sources] == ["synthetic"]
    assert dm.val_names == ["synthetic"]  # no validation loader for a dataset the mix switched off


def test_a_prepare_override_the_mix_cannot_take_names_data_prepare_overrides(tmp_path):
    # `train mix=hybrid exp=debug`: debug.yaml's overrides are for the synthetic mix; the engine would say
    # "command line", which the user did not type
    from endo3r.paths import configs_dir
    from endo3r.training.data import find_pack_sources

    with pytest.raises(ValueError, match=r"^data\.prepare_overrides \(with mix=hybrid\): datasets\.synthetic: not in"):
        find_pack_sources(configs_dir(), "hybrid", str(tmp_path), ["datasets.synthetic.source.generate.frames=12"], 1)


def test_missing_stage_weights_point_at_data_prepare_overrides(tmp_path):
    # prepared with a setting that needs no weights, trained without it: planning asks for the weights, and the
    # fix is to give training the prepare's overrides, not to prepare again
    from endo3r.paths import configs_dir
    from endo3r.training.data import find_pack_sources

    model = tmp_path / "no_depth_anything_here"
    overrides = [f"datasets.videos.source.root={tmp_path}"]
    overrides.append(f"stages.video_depth.params.depth_anything_v2.model={model}")
    with pytest.raises(FileNotFoundError, match=r"no_depth_anything_here.*same ones: data\.prepare_overrides=\["):
        find_pack_sources(configs_dir(), "videos", str(tmp_path / "cache"), overrides, 0)
