"""`data.max_bad_shards`: truncated shards, undecodable members and rejected samples stop the run or are skipped."""

from __future__ import annotations

import io
import itertools
import json
import logging
import shutil
import tarfile
from pathlib import Path

import numpy as np
import pytest
from test_training_data import _tiny_shard, clip_counts

from endo3r.data.schema import DataError
from endo3r.training.data import (
    DataConfig,
    Endo3RDataModule,
    PackSource,
    SeededMix,
    clip_id,
    val_pipeline,
)

LOGGER = "endo3r.training.data"


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def _shard(path: Path, sequence: str, n: int, broken: dict[int, dict[str, bytes]] | None = None) -> str:
    """`n` clips of 2 frames (meta.json, rgb.npy, t_wc.npy: members in that order); `broken[i]` replaces fields."""
    import webdataset as wds

    with wds.TarWriter(str(path)) as sink:
        for i in range(n):
            meta = {"dataset": "d", "sequence": sequence, "frames": [i, i + 1], "supervision": {}}
            sample = {
                "__key__": f"{sequence}/{i:06d}",
                "meta.json": json.dumps(meta).encode(),
                "rgb.npy": _npy(np.full((2, 4, 4, 3), i, np.uint8)),
                "t_wc.npy": _npy(np.tile(np.eye(4, dtype=np.float32), (2, 1, 1))),
            }
            sample.update((broken or {}).get(i, {}))
            sink.write(sample)
    return str(path)


def _cut_inside(path: str, member: str) -> str:
    """Truncate the tar in the middle of `member`'s data (tar reads it as 'unexpected end of data')."""
    with tarfile.open(path) as tar:
        info = tar.getmember(member)
    data = Path(path).read_bytes()
    Path(path).write_bytes(data[: info.offset_data + info.size // 2])
    return path


def _clips(sequence: str, frames) -> set[str]:
    return {f"d/{sequence}/{i}" for i in frames}


@pytest.fixture
def pool(tmp_path):
    """Two good shards (3 + 2 clips), a truncated one and one with an undecodable member.

    The truncated shard breaks off inside clip 1's t_wc.npy: clip 0 is intact; clip 1 (meta and rgb read, t_wc
    cut) would pass the contract without its pose if it were let through. The undecodable shard's clip 1 has an
    rgb.npy that is no npy file; its clips 0 and 2 are intact.
    """
    good = [_tiny_shard(tmp_path / "good_a.tar", "a", 3), _tiny_shard(tmp_path / "good_b.tar", "b", 2)]
    truncated = _cut_inside(_shard(tmp_path / "truncated.tar", "t", 3), "t/000001.t_wc.npy")
    undecodable = _shard(tmp_path / "undecodable.tar", "u", 3, {1: {"rgb.npy": b"\x93NUMPY garbage, not an array"}})
    return {
        "good": good,
        "good_clips": _clips("a", range(3)) | _clips("b", range(2)),
        "truncated": truncated,
        "truncated_clips": _clips("t", [0]),
        "undecodable": undecodable,
        "undecodable_clips": _clips("u", [0, 2]),
    }


def _val_clips(urls: list[str], budget: int, sizes: dict[str, int] | None = None) -> list[str]:
    source = PackSource("d", 1.0, [], urls, clip_counts(urls), dict(sizes or {}))
    cfg = DataConfig(batch_size=2, num_workers=0, val_batches=0, max_bad_shards=budget)
    return [clip_id(m) for batch in val_pipeline(source, cfg) for m in batch["meta"]]


def _train_clips(urls: list[str], budget: int, n: int, shuffle: int = 0, sizes: dict[str, int] | None = None):
    source = PackSource("d", 1.0, urls, [], clip_counts(urls), dict(sizes or {}))
    stream = iter(SeededMix([source], [1.0], shuffle=shuffle, seed=1, max_bad_shards=budget))
    return [clip_id(item["meta"]) for item in itertools.islice(stream, n)]


def _warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == LOGGER and r.levelno == logging.WARNING]


@pytest.mark.parametrize("bad", ["truncated", "undecodable"])
def test_budget_zero_stops_at_the_first_bad_shard_naming_it(pool, bad):
    urls = [*pool["good"], pool[bad]]
    why = "unexpected end of data" if bad == "truncated" else "'rgb.npy' of sample 'u/000001' does not decode"
    for read in (lambda: _val_clips(urls, 0), lambda: _train_clips(urls, 0, 200)):
        with pytest.raises(DataError, match=r"(?s)1 bad shard.*max_bad_shards=0") as err:
            read()
        assert f"{pool[bad]}: " in str(err.value) and why in str(err.value)
        assert "data.max_bad_shards=N" in str(err.value)
        assert len(err.value.args) == 1  # not garbled by the stream objects webdataset appends on the way up


@pytest.mark.parametrize("bad", ["truncated", "undecodable"])
def test_budget_one_skips_the_bad_shard_in_validation(pool, bad, caplog):
    urls = [pool["good"][0], pool[bad], pool["good"][1]]
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        clips = _val_clips(urls, 1)
    # Every good clip exactly once, the bad shard's intact clips, nothing of its bad part.
    assert sorted(clips) == sorted(pool["good_clips"] | pool[f"{bad}_clips"])
    (warning,) = _warnings(caplog)
    assert pool[bad] in warning and "1 of data.max_bad_shards=1" in warning


@pytest.mark.parametrize("bad", ["truncated", "undecodable"])
def test_budget_one_skips_the_bad_shard_in_the_resampled_stream(pool, bad, caplog):
    urls = [*pool["good"], pool[bad]]
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        clips = _train_clips(urls, 1, 300, shuffle=4)
    # 300 draws over 4 shards of <= 3 clips: every clip comes up (a miss has probability < 1e-20).
    assert set(clips) == pool["good_clips"] | pool[f"{bad}_clips"]
    # The bad shard is drawn about 75 times, yet warned about once.
    (warning,) = _warnings(caplog)
    assert pool[bad] in warning


def test_more_bad_shards_than_the_budget_raises_naming_them_all(pool):
    urls = [pool["good"][0], pool["truncated"], pool["undecodable"], pool["good"][1]]
    for read in (lambda: _val_clips(urls, 1), lambda: _train_clips(urls, 1, 500)):
        with pytest.raises(DataError, match=r"2 bad shard\(s\), more than data.max_bad_shards=1") as err:
            read()
        msg = str(err.value)
        assert f"{pool['truncated']}: ReadError: unexpected end of data" in msg
        assert f"{pool['undecodable']}: field 'rgb.npy'" in msg
    assert _val_clips(urls, 2)  # within a budget of 2 both are skipped


def test_a_sample_the_contract_rejects_counts_its_shard(tmp_path, caplog):
    good = _tiny_shard(tmp_path / "good.tar", "a", 2)
    wrong = _shard(tmp_path / "wrong.tar", "w", 3, {2: {"t_wc.npy": _npy(np.zeros((3, 4, 4), np.float32))}})
    with pytest.raises(DataError, match=r"(?s)wrong.tar: sample 'w/000002'.*t_wc.npy has shape \(3, 4, 4\)"):
        _val_clips([good, wrong], 0)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        assert sorted(_val_clips([good, wrong], 1)) == sorted(_clips("a", range(2)) | _clips("w", [0, 1]))
        assert set(_train_clips([good, wrong], 1, 100)) == _clips("a", range(2)) | _clips("w", [0, 1])
    assert len(_warnings(caplog)) == 2 and all(wrong in w for w in _warnings(caplog))


def test_a_shard_of_another_size_than_the_manifest_is_bad_before_it_is_read(tmp_path):
    """Cut at a member boundary, a tar just ends early: tarfile raises nothing, only the manifest size tells."""
    good = _tiny_shard(tmp_path / "good.tar", "a", 2)
    short = _shard(tmp_path / "short.tar", "s", 3)
    full = Path(short).stat().st_size
    with tarfile.open(short) as tar:
        boundary = tar.getmember("s/000001.rgb.npy").offset
    Path(short).write_bytes(Path(short).read_bytes()[:boundary])
    # Without the sizes, the silent cut passes clip 0 and the rgb-less clip 1 reaches the contract.
    with pytest.raises(DataError, match=r"short.tar: sample 's/000001'.*needs rgb.npy"):
        _val_clips([good, short], 0)
    sizes = {good: Path(good).stat().st_size, short: full}
    with pytest.raises(DataError, match=rf"short.tar: is {boundary} bytes, the pack manifest records {full}"):
        _val_clips([good, short], 0, sizes)
    assert sorted(_val_clips([good, short], 1, sizes)) == sorted(_clips("a", range(2)))
    assert set(_train_clips([good, short], 1, 60, sizes=sizes)) == _clips("a", range(2))


def test_skipping_keeps_the_good_shards_draws(tmp_path):
    """A bad shard still takes its shard draw: the good shards' clips come in the same order as with an intact
    shard in its place (shuffle buffer off; with one, only their order within the buffer shifts)."""
    good = [_tiny_shard(tmp_path / "a.tar", "a", 3), _tiny_shard(tmp_path / "b.tar", "b", 2)]
    intact = _shard(tmp_path / "x.tar", "x", 3)
    sizes = {intact: Path(intact).stat().st_size}
    reference = _train_clips([*good, intact], 0, 600, sizes=sizes)
    Path(intact).write_bytes(Path(intact).read_bytes()[:1000])
    skipped = _train_clips([*good, intact], 1, 250, sizes=sizes)
    kept = [c for c in reference if not c.startswith("d/x/")]
    assert len(kept) > 250 and skipped == kept[:250]


def test_every_shard_of_a_dataset_bad_raises_instead_of_waiting_forever(tmp_path):
    """Within the budget, but a resampled stream with no good shard left would never yield again."""
    cut = [_cut_inside(_shard(tmp_path / f"{s}.tar", s, 2), f"{s}/000000.rgb.npy") for s in ("p", "q")]
    with pytest.raises(
        DataError, match=r"^training \(rank 0, worker 0, epoch 0\): every shard of dataset 'd' it reads is bad"
    ) as err:
        _train_clips(cut, 5, 1)
    assert all(f"\n  {url}: ReadError: unexpected end of data\n" in str(err.value) for url in cut)


def test_the_budget_must_be_a_count():
    for bad in (-1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="data.max_bad_shards must be an integer >= 0"):
            DataConfig(max_bad_shards=bad)


def test_the_datamodule_checks_shard_sizes_from_the_pack_manifest(shards, tmp_path, caplog):
    """A partial copy of a real cache: the held-out shard cut short, found by the manifest's size."""
    cache = tmp_path / "cache"
    shutil.copytree(shards.cache, cache)
    cfg = {"num_workers": 0, "batch_size": 1, "samples_per_epoch": 2, "prepare_overrides": shards.overrides}

    def module(budget: int) -> Endo3RDataModule:
        dm = Endo3RDataModule("synthetic", str(cache), DataConfig(max_bad_shards=budget, **cfg), shards.configs)
        dm.setup("fit")
        return dm

    (source,) = module(0).sources
    assert set(source.shard_bytes) == set(source.train_urls + source.val_urls)
    (val_url,) = source.val_urls
    assert source.shard_bytes[val_url] == Path(val_url).stat().st_size
    Path(val_url).write_bytes(Path(val_url).read_bytes()[:4096])
    # found by setup, before any training step: a partial copy fails at once, not when a worker first draws it
    with pytest.raises(DataError, match=rf"(?s)checked before training.*{val_url}: is 4096 bytes.*max_bad_shards"):
        module(0)
    # its only held-out shard: skipping it would leave validation silently empty, so even a budget refuses
    with pytest.raises(DataError, match=r"validation of synthetic .*every shard of dataset 'synthetic' it reads"):
        module(1)


def test_a_truncated_clip_does_not_leak_when_the_next_shard_fails_before_any_member(pool, tmp_path):
    garbage = tmp_path / "garbage.tar"
    garbage.write_bytes(b"\x00\x01 not a tar at all " * 64)
    urls = [pool["truncated"], str(garbage), pool["good"][0]]
    clips = _val_clips(urls, 2)
    # the truncated shard's cut clip 1 (its t_wc.npy half read) would come out after the garbage shard's fault
    assert sorted(clips) == sorted(pool["truncated_clips"] | _clips("a", range(3)))


def test_a_field_without_a_reversal_rule_is_the_codes_gap_not_a_bad_shard(tmp_path):
    from endo3r.training.data import MissingReversalRule

    odd = _shard(
        tmp_path / "odd.tar", "o", 2, {0: {"novel.npy": _npy(np.zeros(2))}, 1: {"novel.npy": _npy(np.zeros(2))}}
    )
    source = PackSource("d", 1.0, [odd], [], clip_counts([odd]))
    stream = iter(SeededMix([source], [1.0], shuffle=0, seed=1, reverse_prob=1.0, max_bad_shards=5))
    with pytest.raises(MissingReversalRule, match="no reversal rule for field"):
        next(stream)


def test_setup_counts_the_shard_sizes_per_pipeline_as_the_workers_do(pool, tmp_path, caplog):
    from endo3r.training.data import check_shard_sizes

    def copy(name: str) -> str:
        dst = tmp_path / name
        shutil.copy(pool["good"][0], dst)
        return str(dst)

    a_train, a_cut, b_train, b_val, b_cut = (copy(n) for n in ("a0.tar", "a1.tar", "b0.tar", "b1.tar", "b2.tar"))
    sizes = {u: Path(u).stat().st_size for u in (a_train, a_cut, b_train, b_val, b_cut)}
    counts = clip_counts(list(sizes))
    for cut in (a_cut, b_cut):
        Path(cut).write_bytes(Path(cut).read_bytes()[:1024])
    a = PackSource("A", 1.0, [a_train, a_cut], [], counts, sizes)
    b = PackSource("B", 1.0, [b_train], [b_val, b_cut], counts, sizes)
    # one bad training shard (A) and one bad validation shard (B): no pipeline holds more than 1
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        assert check_shard_sizes([a, b], 1) == [a_cut, b_cut]
    assert len(_warnings(caplog)) == 2 and "is 1024 bytes" in _warnings(caplog)[0]
    assert check_shard_sizes([PackSource("A", 1.0, [a_train], [], counts, sizes)], 0) == []
    with pytest.raises(DataError, match=rf"(?s)^training \(shard sizes checked before training\).*{a_cut}"):
        check_shard_sizes([a, b], 0)
    # two bad training shards of two datasets: one training pipeline, over a budget of 1
    b_bad_train = PackSource("B", 1.0, [b_train, b_cut], [b_val], counts, sizes)
    with pytest.raises(DataError, match=r"2 bad shard\(s\), more than data.max_bad_shards=1"):
        check_shard_sizes([a, b_bad_train], 1)


def test_every_validation_shard_of_a_worker_bad_raises_in_that_worker(pool, monkeypatch):
    """With 2 workers each sees half the held-out shards; all of one worker's share bad is its error."""
    import torch.utils.data

    class FakeInfo:  # what webdataset's split_by_worker reads inside a DataLoader worker
        id, num_workers, seed, dataset = 1, 2, 0, None

    monkeypatch.setattr(torch.utils.data, "get_worker_info", lambda: FakeInfo)
    # worker 1 gets shards 1 and 3 (split_by_worker takes every num_workers-th from its id)
    urls = [pool["good"][0], pool["truncated"], pool["good"][1], pool["undecodable"]]
    with pytest.raises(DataError, match=r"validation of d: every shard of dataset 'd' it reads is bad"):
        _val_clips(urls, 5)
    FakeInfo.id = 0  # worker 0's share is good
    assert sorted(_val_clips(urls, 5)) == sorted(pool["good_clips"])
