"""The stage graph of one dataset: topological order from each stage's inputs, and --only / --from selection."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

from pipeline.stage import RAW, StageSpec


def stage_order(
    dataset: str, stages: Sequence[str], specs: Mapping[str, StageSpec], where: str | None = None
) -> list[str]:
    """Topological order of a dataset's stages (ties keep the listed order).

    Args:
        dataset: dataset name (for messages).
        stages: the dataset's `stages:` list.
        specs: every registered stage.
        where: what the messages start with (the yaml that lists the stages); None = configs/datasets/<dataset>.yaml.

    Raises:
        ValueError: unknown stage (listing the valid ones), an input missing from the list, a duplicate, a cycle.
    """
    where = where or f"configs/datasets/{dataset}.yaml: stages"
    seen: set[str] = set()
    for s in stages:
        if s not in specs:
            raise ValueError(f"{where}: unknown stage {s!r}; valid stages: {sorted(specs)}")
        if s in seen:
            raise ValueError(f"{where}: stage {s!r} is listed twice")
        seen.add(s)
    for s in stages:
        for i in specs[s].upstream:
            if i not in seen:
                raise ValueError(
                    f"{where}: stage {s!r} reads {i!r}, which is not in this dataset's stages {list(stages)}"
                )
    order: list[str] = []
    done: set[str] = set()
    pending = list(stages)
    while pending:
        ready = [s for s in pending if all(i in done for i in specs[s].inputs_in(stages) if i != RAW)]
        if not ready:
            raise ValueError(f"{where}: the inputs of {pending} form a cycle")
        order.append(ready[0])
        done.add(ready[0])
        pending.remove(ready[0])
    return order


def downstream_of(start: str, order: Sequence[str], specs: Mapping[str, StageSpec]) -> list[str]:
    """`start` and every stage of `order` that depends on it, directly or not, in order."""
    reached = {start}
    for s in order:
        if any(i in reached for i in specs[s].inputs_in(order) if i != RAW):
            reached.add(s)
    return [s for s in order if s in reached]


def parse_stage_list(text: str | None, specs: Mapping[str, StageSpec], flag: str) -> list[str] | None:
    """Parse `--only a,b` / `--from a`; an unknown name fails listing the valid ones."""
    if text is None:
        return None
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise ValueError(f"{flag}: empty stage list")
    for n in names:
        if n not in specs:
            raise ValueError(f"{flag}: unknown stage {n!r}; valid stages: {sorted(specs)}")
    return names


def select(
    order: Sequence[str],
    specs: Mapping[str, StageSpec],
    only: Iterable[str] | None = None,
    from_: str | None = None,
    force: bool = False,
) -> tuple[list[str], set[str]]:
    """Which stages of one dataset to run, and which of them to recompute from scratch.

    `--from X` selects X and everything downstream of it, forced; `--only` restricts to the named stages;
    `--force` forces every selected stage.

    Returns:
        (selected stages in order, forced subset)
    """
    selected = list(order)
    forced: set[str] = set()
    if from_ is not None:
        selected = downstream_of(from_, order, specs) if from_ in order else []
        forced = set(selected)
    if only is not None:
        keep = set(only)
        selected = [s for s in selected if s in keep]
    if force:
        forced = set(selected)
    return selected, forced & set(selected)
