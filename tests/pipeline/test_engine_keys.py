"""Cache keys: what enters them (params, version, upstream keys, raw files, weight files) and what must not."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

import engine_toy
import pytest

from pipeline.config import compose
from pipeline.keys import FileHashCache, cache_key, canonical_json, fingerprint_source, scan_files
from pipeline.plan import plan_dataset
from pipeline.stage import Registry


def _keys(cfg_dir: Path, overrides=(), registry=None) -> dict[str, str]:
    cfg = compose(cfg_dir, list(overrides), registry=registry)
    ds = cfg.datasets["alpha"]
    plan = plan_dataset(cfg, ds, FileHashCache(cfg.cache_root / "h.json", readonly=True))
    return {s: p.key for s, p in plan.stages.items()}


@pytest.fixture
def toy(tmp_path):
    raw = engine_toy.write_raw(tmp_path / "raw")
    return engine_toy.write_configs(tmp_path / "configs", raw, tmp_path / "cache"), raw


def test_key_is_sha256_of_canonical_json():
    payload = {
        "stage": "s",
        "version": 3,
        "dataset": "d",
        "params": {"b": 1, "a": [1, 2]},
        "inputs": {"raw": "f"},
        "hashed_files": {},
    }
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
    assert cache_key("s", 3, "d", {"a": [1, 2], "b": 1}, {"raw": "f"}, {}) == hashlib.sha256(text.encode()).hexdigest()


def test_key_ignores_dict_order_and_refuses_nan():
    a = cache_key("s", 1, "d", {"x": 1, "y": {"p": 1, "q": 2}}, {"raw": "f", "up": "k"}, {})
    b = cache_key("s", 1, "d", {"y": {"q": 2, "p": 1}, "x": 1}, {"up": "k", "raw": "f"}, {})
    assert a == b
    with pytest.raises(ValueError):
        canonical_json({"x": float("nan")})


def test_runtime_knob_does_not_change_key(toy):
    cfg_dir, _ = toy
    base = _keys(cfg_dir)
    assert _keys(cfg_dir, ["stages.count.runtime.batch_size=64", "workers=2", "stages.count.runtime.sleep=0.5"]) == base


def test_param_change_changes_key_and_propagates_downstream(toy):
    cfg_dir, _ = toy
    base = _keys(cfg_dir)
    changed = _keys(cfg_dir, ["stages.count.params.scale=3"])
    assert changed["count"] != base["count"]
    # double's own params did not change, but its input did: its key must change too (Merkle chain).
    assert changed["double"] != base["double"]
    only_down = _keys(cfg_dir, ["stages.double.params.factor=5"])
    assert only_down["count"] == base["count"] and only_down["double"] != base["double"]


def test_version_change_changes_key(toy):
    cfg_dir, _ = toy
    base = _keys(cfg_dir)
    stages = dict(engine_toy.STAGES)
    stages["count"] = dataclasses.replace(stages["count"], version=2)
    bumped = _keys(cfg_dir, registry=Registry(STAGES=stages, make_source=engine_toy.make_source))
    assert bumped["count"] != base["count"] and bumped["double"] != base["double"]


def test_raw_file_change_changes_key(toy):
    cfg_dir, raw = toy
    base = _keys(cfg_dir)
    f = raw / "u1" / "f0.txt"
    f.write_text("12345")  # size changes
    assert _keys(cfg_dir)["count"] != base["count"]
    f.write_text("10")
    st = f.stat()
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # same size, new mtime
    k2 = _keys(cfg_dir)["count"]
    assert k2 != base["count"]
    (raw / "u1" / "f9.txt").write_text("1")  # an added file
    assert _keys(cfg_dir)["count"] not in (base["count"], k2)


def test_fingerprint_survives_moving_the_raw_folder(tmp_path):
    raw = engine_toy.write_raw(tmp_path / "a" / "raw")
    src = engine_toy.FolderSource(raw)
    fp = fingerprint_source(src, src.units())
    moved = tmp_path / "b" / "elsewhere"
    moved.parent.mkdir()
    os.replace(raw, moved)
    src2 = engine_toy.FolderSource(moved)
    assert fingerprint_source(src2, src2.units()) == fp


def test_scan_files_lists_every_file_sorted(tmp_path):
    for rel in ["b/2.txt", "a/1.txt", "a/c/3.txt", ".hidden", "a/.x"]:
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("x")
    assert [p.relative_to(tmp_path).as_posix() for p in scan_files(tmp_path)] == ["a/1.txt", "a/c/3.txt", "b/2.txt"]


def test_weights_file_enters_key_and_missing_one_is_named(toy, tmp_path):
    cfg_dir, _ = toy
    engine_toy.write_configs(cfg_dir, tmp_path / "raw", tmp_path / "cache", stages=("weighted",))
    w = tmp_path / "w.bin"
    w.write_text("3")
    k1 = _keys(cfg_dir, [f"stages.weighted.params.weights={w}"])["weighted"]
    w.write_text("4")  # same size: the hash cache must notice the mtime change
    st = w.stat()
    os.utime(w, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    k2 = _keys(cfg_dir, [f"stages.weighted.params.weights={w}"])["weighted"]
    assert k1 != k2
    assert _keys(cfg_dir, [f"stages.weighted.params.weights={w}"])["weighted"] == k2
    with pytest.raises(FileNotFoundError, match=r"nope\.bin.*param 'weights'"):
        _keys(cfg_dir, [f"stages.weighted.params.weights={tmp_path / 'nope.bin'}"])


def test_file_hash_cache_does_not_rehash_unchanged_files(tmp_path, monkeypatch):
    w = tmp_path / "w.bin"
    w.write_bytes(b"abc")
    cache = FileHashCache(tmp_path / "hashes.json")
    assert cache.sha256(w) == hashlib.sha256(b"abc").hexdigest()
    cache.save()
    calls = []
    import pipeline.keys as keys

    monkeypatch.setattr(keys, "sha256_file", lambda p: calls.append(p) or "x")
    again = FileHashCache(tmp_path / "hashes.json")
    assert again.sha256(w) == hashlib.sha256(b"abc").hexdigest() and calls == []
    w.write_bytes(b"abcd")
    assert again.sha256(w) == "x" and len(calls) == 1


def test_weights_at_another_path_with_the_same_content_keep_the_key(toy, tmp_path):
    # Two machines (or ENDO3R_WEIGHTS settings) keep the same weights in different folders: same content, same key.
    cfg_dir, _ = toy
    engine_toy.write_configs(cfg_dir, tmp_path / "raw", tmp_path / "cache", stages=("weighted",))
    a, b = tmp_path / "host_a" / "w.bin", tmp_path / "elsewhere" / "b" / "w.bin"
    for w in (a, b):
        w.parent.mkdir(parents=True)
        w.write_text("3")
    ka = _keys(cfg_dir, [f"stages.weighted.params.weights={a}"])["weighted"]
    assert _keys(cfg_dir, [f"stages.weighted.params.weights={b}"])["weighted"] == ka
    b.write_text("5")
    assert _keys(cfg_dir, [f"stages.weighted.params.weights={b}"])["weighted"] != ka


def test_a_keyed_model_folder_is_named_relative_to_its_param(toy, tmp_path):
    cfg_dir, _ = toy
    engine_toy.write_configs(cfg_dir, tmp_path / "raw", tmp_path / "cache", stages=("weighted",))
    stages = dict(engine_toy.STAGES)
    stages["weighted"] = dataclasses.replace(
        stages["weighted"], hashed_files=lambda p: sorted(Path(p.weights).rglob("*.json"))
    )
    reg = Registry(STAGES=stages, make_source=engine_toy.make_source)
    keys, infos = [], []
    for root in (tmp_path / "m1" / "model", tmp_path / "m2"):
        (root / "sub").mkdir(parents=True)
        (root / "config.json").write_text("{}")
        (root / "sub" / "w.json").write_text("[1]")
        cfg = compose(cfg_dir, [f"stages.weighted.params.weights={root}"], registry=reg)
        plan = plan_dataset(cfg, cfg.datasets["alpha"], FileHashCache(tmp_path / "h.json", readonly=True))
        keys.append(plan.stages["weighted"].key)
        infos.append(plan.stages["weighted"].key_info())
    assert keys[0] == keys[1]
    assert sorted(infos[0]["hashed_files"]) == ["weights/config.json", "weights/sub/w.json"]
    assert infos[0]["params"]["weights"] == infos[1]["params"]["weights"] and str(tmp_path) not in str(infos[0])
    # key.json holds exactly what went into the key
    info = infos[0]
    assert cache_key("weighted", 1, "alpha", info["params"], info["inputs"], info["hashed_files"]) == keys[0]


def test_file_hash_caches_of_two_processes_keep_each_others_entries(tmp_path):
    a, b = tmp_path / "a.bin", tmp_path / "b.bin"
    a.write_bytes(b"a")
    b.write_bytes(b"b")
    path = tmp_path / "hashes.json"
    first, second = FileHashCache(path), FileHashCache(path)  # both read the (absent) file first
    first.sha256(a)
    second.sha256(b)
    first.save()
    second.save()
    assert sorted(json.loads(path.read_text())) == sorted([os.path.abspath(a), os.path.abspath(b)])
