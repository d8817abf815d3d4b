"""The real `synthetic` mix prepared into a benchmark's own cache (bench/loader.py, bench/train_step.py)."""

from __future__ import annotations

from pathlib import Path

from _results import RESULTS

REPO = RESULTS.parents[1]


def prepare_synthetic(cache: Path, frames: int, extra: list[str] | None = None) -> list[str]:
    """Prepare the synthetic mix at its default settings under `cache` (a cached rerun costs seconds).

    Args:
        cache: cache root; the raw clips are rendered into `cache/raw/synthetic` on first use.
        frames: frames per synthetic sequence (the mix renders two).
        extra: further prepare overrides (e.g. a smaller working resolution for a CPU dry run).

    Returns:
        The prepare overrides used, for `data.prepare_overrides` (so the training keys find these shards).
    """
    from pipeline import RunOptions, compose, prepare

    overrides = [
        f"datasets.synthetic.source.root={cache / 'raw' / 'synthetic'}",
        f"datasets.synthetic.source.generate.frames={frames}",
        *(extra or []),
    ]
    result = prepare(compose(REPO / "configs", ["mix=synthetic", f"cache_root={cache}", *overrides]), RunOptions())
    if not result.ok:
        failed = [(o.stage, o.state, o.failed) for o in result.outcomes if o.state != "cached"]
        raise SystemExit(f"preparing the synthetic mix under {cache} failed: {failed}")
    return overrides
