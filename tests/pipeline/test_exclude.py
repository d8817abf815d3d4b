"""`exclude:` of a dataset: the failure summary says how to leave failed units out, the override it prints works
when pasted (the dataset then finishes, every other unit reused), a misspelt or all-excluding list is an error,
and status / prepare say what is excluded."""

from __future__ import annotations

import json
import logging
import re
import shlex
from pathlib import Path

import pytest
from test_engine_run import Toy

from pipeline.cli import main
from pipeline.config import compose
from pipeline.keys import FileHashCache
from pipeline.plan import plan_dataset
from pipeline.runner import PrepareResult, StageOutcome, exclude_hint, summary


def _prepare(toy: Toy, capsys, *overrides: str) -> tuple[int, list[str]]:
    """Run `python -m pipeline prepare` on the toy configs; exit code and printed lines."""
    capsys.readouterr()
    rc = main(
        [
            "prepare",
            "--configs-dir",
            str(toy.cfg_dir),
            f"stages.count.runtime.calls_dir={toy.calls}",
            f"stages.double.runtime.calls_dir={toy.calls}",
            *overrides,
        ]
    )
    return rc, capsys.readouterr().out.splitlines()


def _pasted_override(lines: list[str]) -> str:
    """The override the exclude hint prints, as the shell would hand it to the command."""
    (hint,) = [ln for ln in lines if ln.startswith("  to leave them out:")]
    (arg,) = shlex.split(re.fullmatch(r".*\(or pass (.+)\)", hint).group(1))
    return arg


def _manifest_units(folder: Path) -> list[str]:
    return [u["id"] for u in json.loads((folder / "manifest.json").read_text())["units"]]


def test_failed_unit_hint_override_finishes_the_dataset_and_reuses_the_other_units(tmp_path, capsys):
    toy = Toy(tmp_path, n_units=3)
    rc, lines = _prepare(toy, capsys, "stages.count.runtime.fail_units=[u1]")
    assert rc == 1
    yaml_path = toy.cfg_dir / "datasets" / "alpha.yaml"
    fail = lines.index("FAILED count[alpha]: 2/3 units done")
    assert lines[fail + 1] == "  unit u1: RuntimeError: injected failure in unit u1"
    hint = f"  to leave them out: add exclude: [u1] in {yaml_path} (or pass 'datasets.alpha.exclude=[u1]')"
    assert hint in lines and lines.index(hint) > fail + 1
    assert "SKIPPED double[alpha]: input count not finished" in lines
    assert toy.called("count") == ["u0", "u1", "u2"] and toy.called("double") == []

    toy.reset_calls()
    override = _pasted_override(lines)
    assert override == "datasets.alpha.exclude=[u1]"
    # the same failing runtime: u1 is left out, so nothing fails any more
    rc, lines = _prepare(toy, capsys, "stages.count.runtime.fail_units=[u1]", override)
    assert rc == 0, lines
    assert toy.called("count") == []  # u0 and u2 are hard-linked from the first run's partial folder
    assert toy.called("double") == ["u0", "u2"]
    assert "count[alpha]: 2 reused, 0 ran (units with unchanged inputs were taken from older keys)" in lines
    assert _manifest_units(toy.final("count")) == ["u0", "u2"]
    assert _manifest_units(toy.final("double")) == ["u0", "u2"]
    # u2 holds 20 and 21: double = 2 * 41
    assert (toy.final("double") / "u2" / "value.txt").read_text() == "82\n"
    assert not (toy.final("double") / "u1").exists()


def test_exclude_in_the_yaml_gives_new_keys_and_reuses_every_kept_unit(tmp_path):
    toy = Toy(tmp_path, n_units=3)
    assert toy.run().ok
    old_key = toy.final("double").name
    yaml_path = toy.cfg_dir / "datasets" / "alpha.yaml"
    yaml_path.write_text(yaml_path.read_text() + "exclude: [u0]\n")
    toy.reset_calls()
    res = toy.run()
    assert res.ok and res.excluded == {"alpha": ["u0"]}
    assert toy.called("count") == [] and toy.called("double") == []
    for stage in ("count", "double"):
        o = res.get("alpha", stage)
        assert o.state == "done" and o.total == 2 and o.reused == ["u1", "u2"] and o.ran == []
    finals = [p for p in toy.stage_root("double").iterdir() if not p.name.startswith(".") and "." not in p.name]
    (new,) = [p for p in finals if p.name != old_key]
    assert _manifest_units(new) == ["u1", "u2"]


def test_hint_lists_earlier_exclusions_and_quotes_ids_yaml_would_misread(tmp_path, capsys):
    toy = Toy(tmp_path, n_units=2)
    for unit in ("007", "a b"):
        (toy.raw / unit).mkdir()
        (toy.raw / unit / "f0.txt").write_text("5")
    rc, lines = _prepare(toy, capsys, "stages.count.runtime.fail_units=['007']", "datasets.alpha.exclude=['a b']")
    assert rc == 1
    yaml_path = toy.cfg_dir / "datasets" / "alpha.yaml"
    # an override replaces the list, so it holds the units excluded already; YAML would read a bare 007 as 7
    hint = f'  to leave them out: set exclude: ["007", a b] in {yaml_path} '
    hint += "(or pass 'datasets.alpha.exclude=[\"007\", a b]')"
    assert hint in lines
    rc, lines = _prepare(toy, capsys, "stages.count.runtime.fail_units=['007']", _pasted_override(lines))
    assert rc == 0, lines
    assert _manifest_units(toy.final("double")) == ["u0", "u1"]


def test_hint_once_per_dataset_with_the_failed_units_of_all_its_stages():
    outcomes = [
        StageOutcome("alpha", "count", "failed", done=1, total=3, failed={"u2": "boom"}),
        StageOutcome("alpha", "weighted", "failed", done=1, total=3, failed={"u0": "bad", "u2": "boom"}),
        StageOutcome("beta", "count", "failed", message="ValueError: no raw data"),  # no unit to leave out
    ]
    res = PrepareResult(outcomes=outcomes, cache_root=Path("/c"), configs_dir=Path("cfg"))
    lines = summary(res, None)
    hints = [ln for ln in lines if "to leave them out" in ln]
    assert hints == [exclude_hint(res, "alpha", ["u0", "u2"])]
    assert (
        lines.index(hints[0])
        == lines.index("  unit u2: boom", lines.index("FAILED weighted[alpha]: 1/3 units done")) + 1
    )
    want = "  to leave them out: add exclude: [u0, u2] in cfg/datasets/alpha.yaml "
    assert hints[0] == want + "(or pass 'datasets.alpha.exclude=[u0, u2]')"


def _plan(toy: Toy, *overrides: str):
    cfg = toy.cfg(*overrides)
    return plan_dataset(cfg, cfg.datasets["alpha"], FileHashCache(toy.cache / "h.json", readonly=True))


def test_misspelt_exclude_names_the_key_and_the_closest_units(tmp_path, capsys):
    toy = Toy(tmp_path, n_units=3)
    yaml_path = toy.cfg_dir / "datasets" / "alpha.yaml"
    with pytest.raises(ValueError) as err:
        _plan(toy, "datasets.alpha.exclude=[uu1]")
    msg = str(err.value)
    assert f"key 'exclude' of {yaml_path} (or datasets.alpha.exclude=[...])" in msg
    assert "'uu1' (closest listed: u1)" in msg and "its units: u0, u1, u2" in msg
    # prepare stops the dataset (nothing runs) and says why; status shows it as the dataset's note
    rc, lines = _prepare(toy, capsys, "datasets.alpha.exclude=[uu1]")
    assert rc == 1 and toy.called("count") == []
    assert any("closest listed: u1" in ln and ln.startswith("FAILED count[alpha]") for ln in lines)
    assert main(["status", "--configs-dir", str(toy.cfg_dir), "datasets.alpha.exclude=[uu1]"]) == 0
    out = capsys.readouterr().out
    assert "note: dataset alpha: cannot be planned: ValueError: dataset 'alpha':" in out and "uu1" in out


def test_excluding_every_unit_is_an_error(tmp_path):
    toy = Toy(tmp_path, n_units=2)
    with pytest.raises(ValueError, match=r"excludes every one of its 2 unit\(s\)"):
        _plan(toy, "datasets.alpha.exclude=[u0,u1]")


def test_exclude_must_be_a_list_of_ids(tmp_path):
    toy = Toy(tmp_path, n_units=2)
    with pytest.raises(ValueError, match="alpha.yaml: exclude: '' is not a unit id"):
        toy.cfg("datasets.alpha.exclude=['']")
    cfg = toy.cfg("datasets.alpha.exclude=[u1,u0,u1]")
    assert cfg.datasets["alpha"].exclude == ["u0", "u1"]
    assert compose(toy.cfg_dir).datasets["alpha"].exclude == []


def test_status_note_and_the_prepare_log_line(tmp_path, capsys, caplog):
    toy = Toy(tmp_path, n_units=3)
    assert main(["status", "--configs-dir", str(toy.cfg_dir), "datasets.alpha.exclude=[u2,u0]"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "note: dataset alpha: 2 unit(s) excluded (exclude: u0, u2)" in out
    assert main(["status", "--configs-dir", str(toy.cfg_dir)]) == 0
    assert "excluded" not in capsys.readouterr().out
    with caplog.at_level(logging.INFO, logger="pipeline.runner"):
        assert toy.run("datasets.alpha.exclude=[u2,u0]").ok
    notes = [r.getMessage() for r in caplog.records if "excluded" in r.getMessage()]
    assert notes == ["dataset alpha: 2 unit(s) excluded (exclude: u0, u2)"]
    assert toy.called("count") == ["u1"]


def test_raw_evaluation_leaves_excluded_sequences_out_unless_asked_for(tmp_path):
    from endo3r.data.synthetic import SyntheticConfig, generate, save_npz
    from endo3r.evaluation.evaluate import open_eval_dataset

    root = tmp_path / "raw"
    for i in range(2):
        save_npz(generate(SyntheticConfig(num_frames=2, width=32, height=24, seed=i)), root / f"sequence_{i:04d}.npz")
    cfg_dir = tmp_path / "configs" / "datasets"
    cfg_dir.mkdir(parents=True)
    (cfg_dir / "synthetic.yaml").write_text(
        f"name: synthetic\nsource: {{adapter: synthetic_npz, root: {root}}}\nstages: [rectify]\n"
        "exclude: [sequence_0001]\n"
    )
    seqs = open_eval_dataset("synthetic", configs_dir=cfg_dir.parent)
    assert [s.id for s in seqs] == ["sequence_0000"]
    assert [s.id for s in open_eval_dataset("synthetic", only=["sequence_0001"], configs_dir=cfg_dir.parent)] == [
        "sequence_0001"
    ]
    (cfg_dir / "synthetic.yaml").write_text((cfg_dir / "synthetic.yaml").read_text().replace("_0001]", "_001]"))
    with pytest.raises(ValueError, match=r"'sequence_001' \(closest listed: sequence_0001"):
        open_eval_dataset("synthetic", configs_dir=cfg_dir.parent)
