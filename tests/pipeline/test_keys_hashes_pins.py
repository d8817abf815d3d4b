"""How keyed files (weights) are hashed and named in the cache key: a same-size edit is rehashed, a file is named
after the deepest param folder holding it, two unnamed files with one base name are refused, and the raw
fingerprint ignores the order a source lists its files in. Each of these keeps a changed input from keeping the old
key, or an unchanged one from getting a new key."""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass

import pytest

from pipeline.keys import FileHashCache, hash_param_files, raw_fingerprint


def test_a_same_size_edit_of_a_weights_file_is_rehashed(tmp_path):
    w = tmp_path / "weights.pth"
    w.write_bytes(b"aaaa")
    os.utime(w, ns=(10**9, 10**9))
    cache = FileHashCache(tmp_path / ".file_hashes.json")
    assert cache.sha256(w) == hashlib.sha256(b"aaaa").hexdigest()
    w.write_bytes(b"bbbb")  # same size, new content and mtime (a fine-tuned checkpoint of the same shape)
    os.utime(w, ns=(2 * 10**9, 2 * 10**9))
    assert cache.sha256(w) == hashlib.sha256(b"bbbb").hexdigest()  # a stale hash would keep the old cache key
    cache.save()
    again = FileHashCache(tmp_path / ".file_hashes.json")  # and the saved entry is the new one
    assert again.sha256(w) == hashlib.sha256(b"bbbb").hexdigest()


@dataclass
class _Params:
    data_root: str
    model: str


def test_a_file_is_named_after_the_deepest_param_folder_holding_it(tmp_path):
    model = tmp_path / "root" / "models" / "dav2"
    model.mkdir(parents=True)
    (model / "config.json").write_text("{}")
    params = _Params(data_root=str(tmp_path / "root"), model=str(model))
    out = hash_param_files("video_depth", params, [model / "config.json"], FileHashCache(tmp_path / "h.json"))
    assert list(out) == ["model/config.json"], out  # not "data_root/models/dav2/config.json"


def test_two_unnamed_files_with_one_base_name_are_refused(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    (tmp_path / "a" / "w.pth").write_bytes(b"1")
    (tmp_path / "b" / "w.pth").write_bytes(b"2")
    params = _Params(data_root="", model="")
    # both would be `file:w.pth`: one's hash would silently replace the other's, so editing it would keep the key
    with pytest.raises(ValueError, match="two files named 'file:w.pth'"):
        hash_param_files(
            "s", params, [tmp_path / "a" / "w.pth", tmp_path / "b" / "w.pth"], FileHashCache(tmp_path / "h")
        )


class _ListedSource:
    def __init__(self, files):
        self._files = files

    def files(self, unit):
        return list(self._files)


def test_the_raw_fingerprint_does_not_depend_on_the_order_a_source_lists_files(tmp_path):
    files = []
    for name in ("b.png", "a.png", "c.png"):
        (tmp_path / name).write_bytes(name.encode())
        files.append(tmp_path / name)
    one = raw_fingerprint(_ListedSource(files), ["u"])
    other = raw_fingerprint(_ListedSource(sorted(files)), ["u"])  # e.g. os.listdir order on another file system
    assert one.key == other.key and one.units == other.units
