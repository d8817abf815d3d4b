"""A stale reason names what changed in the raw fingerprint: the files ("raw data changed"), the adapter or one of
its resolved source options (`source option baseline_mm: 4.0 -> 8.0`), or both."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from hamlyn_toy import write_hamlyn_configs, write_hamlyn_root
from test_engine_run import Toy

from pipeline.cli import main
from pipeline.config import compose
from pipeline.explain import key_changes, raw_changes
from pipeline.keys import canonical_json, fingerprint_entries, raw_fingerprint, sha256_text
from pipeline.status import collect_status
from stages import make_source

TINY = ["stages.rectify.params.width=64", "stages.rectify.params.height=48", "progress=false"]
OPT = "datasets.hamlyn.source.options."


def _record(files: str = "f1", adapter: str = "hamlyn", **options) -> dict:
    return {
        "files": files,
        "info": {"adapter": adapter, "options": {"baseline_mm": 4.0, "image_ext": ".jpg", **options}},
    }


def _key_info(raw_source: dict | None, raw_key: str) -> dict:
    info = {"stage": "rectify", "version": 1, "params": {"width": 64}, "inputs": {"raw": raw_key}, "hashed_files": {}}
    if raw_source is not None:
        info["raw_source"] = raw_source
    return info


# ---- key_changes on hand-made records ------------------------------------------------------------------------


def test_an_option_change_is_named_with_its_old_and_new_value():
    assert raw_changes(_record(), _record(baseline_mm=8.0)) == ["source option baseline_mm: 4.0 -> 8.0"]
    assert raw_changes(_record(), _record(image_ext=".png", crop=[1, 2])) == [
        "source option crop: (unset) -> [1, 2]",
        'source option image_ext: ".jpg" -> ".png"',
    ]
    # through key_changes, at the place of the raw input
    old, new = _key_info(_record(), "aa"), _key_info(_record(baseline_mm=8.0), "bb")
    new["params"] = {"width": 32}
    assert key_changes(old, new) == ["width: 64 -> 32", "source option baseline_mm: 4.0 -> 8.0"]


def test_changed_files_say_raw_data_changed_and_both_say_both():
    assert raw_changes(_record(), _record(files="f2")) == ["raw data changed"]
    assert raw_changes(_record(), _record(files="f2", baseline_mm=None)) == [
        "raw data changed",
        "source option baseline_mm: 4.0 -> null",
    ]


def test_an_adapter_change_names_the_adapter_not_the_other_adapters_options():
    other = {"files": "f1", "info": {"adapter": "c3vd", "options": {"depth_scale_mm": 0.01}}}
    assert raw_changes(_record(), other) == ['adapter: "hamlyn" -> "c3vd"']
    assert raw_changes(_record(), {**other, "files": "f2"}) == ["raw data changed", 'adapter: "hamlyn" -> "c3vd"']


def test_records_without_the_parts_fall_back_to_raw_data_changed():
    # a key.json written before raw_source was stored
    assert key_changes(_key_info(None, "aa"), _key_info(_record(), "bb")) == ["raw data changed"]
    assert raw_changes(_record(), None) == ["raw data changed"]
    # a source that gained fingerprint_info
    assert raw_changes({"files": "f1", "info": None}, _record()) == [
        "how the raw data is read changed (source fingerprint_info added or removed)"
    ]
    # the fingerprint differs but neither part does (another way of computing it): still not silent
    assert raw_changes(_record(), _record()) == ["raw data changed"]
    # unchanged raw input: nothing, whatever the parts say
    assert key_changes(_key_info(_record(), "aa"), _key_info(_record(files="x"), "aa")) == []


# ---- the parts of the fingerprint ----------------------------------------------------------------------------


class _FilesOnly:
    """The same files as a source, without its fingerprint_info."""

    def __init__(self, source):
        self.source = source

    def files(self, unit):
        return self.source.files(unit)


def test_the_files_part_is_the_fingerprint_of_the_files_alone(hamlyn_root):
    source = make_source("d", {"adapter": "hamlyn", "root": str(hamlyn_root), "options": {"baseline_mm": 4}})
    units = source.units()
    fp = raw_fingerprint(source, units)
    files_only = raw_fingerprint(_FilesOnly(source), units)
    assert files_only.info is None and files_only.key == files_only.files == fp.files
    assert fp.info == source.fingerprint_info() and fp.info["options"]["baseline_mm"] == 4.0
    # the key hashes both: the files' rows under "units" and the info, exactly
    all_files = [os.path.abspath(p) for u in units for p in source.files(u)]
    base = os.path.commonpath(sorted({os.path.dirname(p) for p in all_files}))
    rows = {u: fingerprint_entries(source.files(u), base) for u in units}
    assert fp.files == sha256_text(canonical_json({"units": rows}))
    assert fp.key == sha256_text(canonical_json({"units": rows, "info": source.fingerprint_info()}))


# ---- status on a tiny Hamlyn dataset -------------------------------------------------------------------------


@pytest.fixture()
def hamlyn_root(tmp_path) -> Path:
    """One tiny rectified Hamlyn sequence without extrinsics.txt, so `baseline_mm` decides the baseline."""
    return write_hamlyn_root(tmp_path / "hamlyn")


@pytest.fixture()
def hamlyn_configs(tmp_path) -> Path:
    """The project's configs plus a mix of Hamlyn alone."""
    return write_hamlyn_configs(tmp_path)


def _touch_a_raw_file(root: Path) -> None:
    first = sorted(p for p in root.rglob("*") if p.is_file())[0]
    st = first.stat()
    os.utime(first, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))


def test_status_names_the_option_the_files_or_both(hamlyn_root, hamlyn_configs, tmp_path, capsys):
    cache = tmp_path / "cache"
    common = ["mix=h", f"cache_root={cache}", f"datasets.hamlyn.source.root={hamlyn_root}", *TINY]
    args = ["--configs-dir", str(hamlyn_configs)]
    assert main(["prepare", *args, *common, f"{OPT}baseline_mm=4.0", "--only", "rectify"]) == 0

    def rectify_cell(*extra: str) -> str:
        (row,) = [r for r in collect_status(compose(hamlyn_configs, [*common, *extra])) if r.stage == "rectify"]
        return row.cell

    assert rectify_cell(f"{OPT}baseline_mm=4.0") == "cached"
    assert rectify_cell(f"{OPT}baseline_mm=8.0") == "stale (source option baseline_mm: 4.0 -> 8.0)"
    # the status command prints it too
    capsys.readouterr()
    assert main(["status", *args, *common, f"{OPT}baseline_mm=8.0"]) == 0
    assert "stale (source option baseline_mm: 4.0 -> 8.0)" in capsys.readouterr().out

    _touch_a_raw_file(hamlyn_root)
    assert rectify_cell(f"{OPT}baseline_mm=4.0") == "stale (raw data changed)"
    assert rectify_cell(f"{OPT}baseline_mm=8.0") == "stale (raw data changed; source option baseline_mm: 4.0 -> 8.0)"

    # a folder whose key.json predates the stored parts gives today's text
    (folder,) = [p for p in (cache / "hamlyn" / "rectify").iterdir() if not p.name.startswith(".")]
    key_file = folder / "key.json"
    info = json.loads(key_file.read_text())
    assert info["raw_source"]["info"]["options"]["baseline_mm"] == 4.0
    del info["raw_source"]
    key_file.write_text(json.dumps(info))
    assert rectify_cell(f"{OPT}baseline_mm=8.0") == "stale (raw data changed)"


def test_a_source_without_fingerprint_info_says_raw_data_changed(tmp_path):
    toy = Toy(tmp_path)
    assert toy.run().ok
    key = json.loads((toy.final("count") / "key.json").read_text())
    assert key["raw_source"]["info"] is None and key["raw_source"]["files"] == key["inputs"]["raw"]
    assert "raw_source" not in json.loads((toy.final("double") / "key.json").read_text())  # reads no raw input
    _touch_a_raw_file(toy.raw)
    assert toy.states() == {"count": "stale (raw data changed)", "double": "stale (input count changed)"}
