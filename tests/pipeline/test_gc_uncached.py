"""`gc` names the datasets it keeps because their keys are unknown only when they have cache folders; datasets
with nothing cached are one summary line."""

from __future__ import annotations

from test_engine_run import Toy

from pipeline.cli import main
from pipeline.gc import find_garbage


def _mix_of_missing_datasets(toy: Toy, tmp_path, names: list[str]) -> None:
    """A second mix listing datasets whose raw folders do not exist (their keys cannot be computed here)."""
    for name in names:
        (toy.cfg_dir / "datasets" / f"{name}.yaml").write_text(
            f"name: {name}\nsource: {{root: {tmp_path / 'missing' / name}}}\nstages: [count]\n"
        )
    entries = "".join(f"  - {{name: {n}, weight: 1.0}}\n" for n in names)
    (toy.cfg_dir / "mixes" / "other.yaml").write_text(f"datasets:\n{entries}")


def test_only_datasets_with_cache_folders_get_a_kept_line(tmp_path, capsys):
    toy = Toy(tmp_path)
    toy.run()
    _mix_of_missing_datasets(toy, tmp_path, ["beta", "gamma", "delta"])
    (toy.cache / "gamma" / "count" / "0123456789abcdef").mkdir(parents=True)  # only gamma has something cached
    (toy.cache / "delta").mkdir()  # an empty dataset folder holds nothing to keep

    found = find_garbage(toy.cfg_dir)
    assert [s.split(" ")[0] for s in found.skipped] == ["gamma"]
    assert found.uncached == ["beta", "delta"]

    capsys.readouterr()
    assert main(["gc", "--configs-dir", str(toy.cfg_dir)]) == 0
    out = capsys.readouterr().out.splitlines()
    kept = [line for line in out if line.startswith("kept (keys unknown)")]
    assert len(kept) == 1 and kept[0].startswith("kept (keys unknown): gamma (mix other: ")
    assert "2 dataset(s) of recorded mixes have no cache folders (nothing to keep): beta, delta" in out
    assert (toy.cache / "gamma" / "count" / "0123456789abcdef").is_dir()  # a dry run, and kept anyway


def test_no_summary_line_when_every_dataset_plans(tmp_path, capsys):
    toy = Toy(tmp_path)
    toy.run()
    assert find_garbage(toy.cfg_dir).uncached == []
    assert main(["gc", "--configs-dir", str(toy.cfg_dir)]) == 0
    assert "no cache folders" not in capsys.readouterr().out
