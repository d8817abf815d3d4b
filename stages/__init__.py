"""The project's data-prep registry for the generic engine (`configs/prepare.yaml: registry: stages`).

`STAGES` lists every stage (module name == stage name == config name == cache folder); `make_source` turns a
dataset yaml's `source:` block into the engine's raw Source over the dataset adapters of `endo3r.data`.

Adding a stage `<name>`:

1. `stages/<name>.py` with a `Params` dataclass (keyed; a one-line docstring per field), optionally a `Runtime`
   dataclass (device, threads, batch size: never keyed), `run_unit(ctx: pipeline.UnitContext) -> dict` and
   `SPEC = pipeline.StageSpec(name="<name>", version=1, inputs=(...), Params=Params, Runtime=Runtime,
   run_unit=run_unit)`. `run_unit` processes one sequence: `ctx.inputs["raw"]` is the adapter's `Sequence`,
   `ctx.inputs["<upstream>"]` a `pipeline.UpstreamUnit`, and every file it writes goes under `ctx.out_dir`; the
   returned dict (JSON-serialisable) is the unit's `info`. Write one `<name>.h5` with
   `endo3r.backends.h5io.FramesH5Writer` (frame by frame, written atomically), because downstream stages open an
   upstream's file by that name with `stages._io.upstream_h5(ctx.inputs["<upstream>"], "<upstream>")`
   (`.read(array, t)`, `.length(array)`, `.attrs`); the arrays each stage writes are listed under "Output per
   unit" in its module docstring (e.g. `rectify.h5`: `left` (T, H, W, 3) uint8, attribute `K`).
2. Register it: import the module below and add it to the tuple `STAGES` is built from. An unregistered name in a
   dataset's `stages:` fails with "unknown stage".
3. Optionally `configs/stages/<name>.yaml` with `params:` / `runtime:` defaults (without it the dataclass
   defaults apply; a misspelt key fails listing the valid ones).
4. Add `<name>` to `stages:` of each `configs/datasets/<id>.yaml` that needs it (its `inputs` must be listed there
   too); `make prepare-data` then runs it after its inputs and `make status` gets a column for it. Training only
   sees what `pack` writes into the shards, so a stage whose output should reach the losses also needs `pack` to
   read it (a new input of `pack` and a field of its samples).

Bump `version` whenever the meaning of the output changes; list the backend modules `run_unit` calls in
`StageSpec.code`, so `strict_code` notices edits to them. Give `StageSpec.check_params` a function that refuses a
param value no unit can run with (naming its `stages.<name>.params.<key>`): it runs when the dataset is planned, so
a misspelt backend is one error before anything is rendered or run, and `make check-data` reports it too.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from pipeline import StageSpec
from pipeline.keys import to_jsonable
from pipeline.plan import PendingRaw
from stages import optical_flow, pack, rectify, stereo_depth, video_depth

log = logging.getLogger(__name__)

STAGES: dict[str, StageSpec] = {m.SPEC.name: m.SPEC for m in (rectify, stereo_depth, optical_flow, video_depth, pack)}


@dataclass
class GenerateConfig:
    """`source.generate` of the synthetic dataset: sequences rendered on first use when the root has none."""

    sequences: int = 2
    """Number of sequences (seeds 0 .. sequences-1)."""
    frames: int = 48
    """Frames per sequence."""
    width: int = 320
    """Raw image width."""
    height: int = 256
    """Raw image height."""
    realism: dict = field(default_factory=dict)
    """Camera realism of the sequences: `SyntheticConfig` fields of `endo3r.data.synthetic.REALISM_FIELDS` (e.g.
    {fov_radius: 0.9, noise_photons: 400, jpeg_quality: 80}); empty = the clean default rendering."""


@dataclass
class SourceConfig:
    """Schema of a dataset yaml's `source:` block."""

    adapter: str = "???"
    """Adapter id (a key of endo3r.data.ADAPTERS)."""
    root: str = "???"
    """Raw dataset folder."""
    options: dict = field(default_factory=dict)
    """The adapter's Options fields (file patterns that vary between releases)."""
    generate: GenerateConfig | None = None
    """Synthetic only: render sequences into `root` on first use."""


def _source_config(dataset: str, cfg: dict) -> SourceConfig:
    valid = [f.name for f in fields(SourceConfig)]
    unknown = sorted(set(cfg) - set(valid))
    if unknown:
        raise ValueError(f"configs/datasets/{dataset}.yaml: source has unknown key(s) {unknown}; valid keys: {valid}")
    gen = cfg.get("generate")
    if gen is not None:
        gvalid = [f.name for f in fields(GenerateConfig)]
        if set(gen) - set(gvalid):
            raise ValueError(
                f"configs/datasets/{dataset}.yaml: source.generate has unknown key(s) {sorted(set(gen) - set(gvalid))};"
                f" valid keys: {gvalid}"
            )
        gen = GenerateConfig(**gen)
        if gen.realism is None:  # `realism:` with every entry commented out
            gen.realism = {}
        if not isinstance(gen.realism, dict):
            raise ValueError(
                f"configs/datasets/{dataset}.yaml: source.generate.realism must be a mapping of SyntheticConfig "
                f"fields to values, got {gen.realism!r}"
            )
        from endo3r.data.synthetic import REALISM_FIELDS

        bad = sorted(set(gen.realism) - set(REALISM_FIELDS))
        if bad:
            raise ValueError(
                f"configs/datasets/{dataset}.yaml: source.generate.realism has unknown key(s) {bad}; valid keys: "
                f"{list(REALISM_FIELDS)}"
            )
    for key in ("adapter", "root"):
        if not cfg.get(key):
            raise ValueError(f"configs/datasets/{dataset}.yaml: source.{key} is required")
    return SourceConfig(
        adapter=cfg["adapter"], root=str(cfg["root"]), options=dict(cfg.get("options") or {}), generate=gen
    )


GENERATED_WITH = "generate.json"
"""File in a generated root recording the `GenerateConfig` its sequences were rendered with."""


def generated_with_conflict(root: Path, gen: GenerateConfig, dataset: str | None = None) -> str | None:
    """Why `root` cannot take sequences rendered with `gen` (its clips have other settings), or None. Reads only.

    The message names both ways out: the overrides that match the rendered sequences (`generate_overrides`; keys
    under `datasets.<dataset>.` when `dataset` is given, else the yaml's `source.generate.` keys), and deleting the
    root so the config's settings are rendered."""
    have = rendered_settings(root)
    want = generate_settings(gen)
    if have is None or have == want:
        return None
    changed = sorted(k for k in want.keys() | have.keys() if have.get(k) != want.get(k))
    if (root / GENERATED_WITH).exists():
        what = f"{root}: its sequences were rendered with {have}, source.generate now asks for {want}"
        what += f" (changed: {changed})"
    else:
        # Sequences from before the record existed: writing `want` over them would hide that they differ.
        what = (
            f"{root}: holds sequences without a {GENERATED_WITH} (rendered with {have}), source.generate asks for "
            f"{want} (changed: {changed})"
        )
    matching = generate_overrides(have, gen, dataset)
    delete = f"delete {root} to render them again at the config's settings (or point source.root at another folder)"
    if matching is None:
        return f"{what}; no override reproduces the rendered settings: {delete}"
    return f"{what}; either pass the overrides that match the rendered sequences: {' '.join(matching)}, or {delete}"


def rendered_settings(root: Path) -> dict | None:
    """The settings the sequences in a generated root were rendered with (`generate.json`, or read off the clips of
    a root from before the record existed), or None when the root holds no sequences and no record. Reads only."""
    record = root / GENERATED_WITH
    if record.exists():
        return json.loads(record.read_text())
    return _unrecorded_sequences(root)


def generate_overrides(have: dict, gen: GenerateConfig, dataset: str | None = None) -> list[str] | None:
    """`key=value` overrides that turn `gen` into the settings `have` (what `rendered_settings` read), only for the
    settings that differ ([] when none do); None when no override can (a realism setting `have` lacks cannot be
    removed by an override, which merges; clips of unknown realism).

    Args:
        have: rendered settings {frames, width, height, realism}.
        gen: the generate config to override.
        dataset: the dataset id; the keys are then `datasets.<dataset>.source.generate.<k>` (prepare overrides),
            else `source.generate.<k>` (the yaml's keys).
    """
    prefix = f"datasets.{dataset}.source.generate." if dataset else "source.generate."
    want = generate_settings(gen)
    out = [f"{prefix}{k}={have[k]}" for k in ("frames", "width", "height") if k in have and have[k] != want[k]]
    realism = have.get("realism", {})
    if not isinstance(realism, dict) or "unknown" in realism or set(want["realism"]) - set(realism):
        return None
    changed = {k: v for k, v in realism.items() if want["realism"].get(k) != v}
    out += [f"{prefix}realism.{k}={json.dumps(v)}" for k, v in sorted(changed.items())]
    return out


def generate_settings(gen: GenerateConfig) -> dict:
    """What `generate.json` records: everything but the sequence count (more seeds may be added later)."""
    return {"frames": gen.frames, "width": gen.width, "height": gen.height, "realism": dict(gen.realism)}


def _check_generated_with(root: Path, gen: GenerateConfig, dataset: str | None = None) -> None:
    """Refuse to mix sequences of different generator settings in one root (only missing ones are ever rendered);
    record the settings when the root has no record yet."""
    conflict = generated_with_conflict(root, gen, dataset)
    if conflict is not None:
        raise ValueError(conflict)
    record = root / GENERATED_WITH
    if record.exists():
        return
    root.mkdir(parents=True, exist_ok=True)
    # Per-process name: shards of a batch job may materialise the same shared root at once.
    tmp = record.with_name(f"{record.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(generate_settings(gen), indent=2, sort_keys=True))
    os.replace(tmp, record)


def _unrecorded_sequences(root: Path) -> dict | None:
    """Settings of sequences already in `root` when it has no record (None when it has none): frames and size
    from the first one; realism {} (the renderer before the record existed had none) unless it carries a
    field-of-view mask, which only a realism setting gives."""
    import numpy as np

    found = sorted(root.glob("sequence_*.npz")) if root.is_dir() else []
    if not found:
        return None
    with np.load(found[0], allow_pickle=False) as data:
        if "image_size" in data.files and "timestamps" in data.files:  # small members: no image decompressed
            (w, h), frames = (int(v) for v in data["image_size"]), int(data["timestamps"].shape[0])
        else:
            frames, h, w = data["left"].shape[:3]
        realism = {"unknown": f"{found[0].name} has a fov_mask"} if "fov_mask" in data.files else {}
    return {"frames": frames, "width": w, "height": h, "realism": realism}


def sequence_path(root: Path, seed: int) -> Path:
    """Where the sequence of `seed` lives in a generated root."""
    return root / f"sequence_{seed:04d}.npz"


def missing_seeds(root: Path, gen: GenerateConfig) -> list[int]:
    """Seeds of `gen` whose sequence file is not in `root` yet (all of them when `root` does not exist)."""
    return [seed for seed in range(gen.sequences) if not sequence_path(root, seed).exists()]


def render_sequence(root: Path, seed: int, gen: GenerateConfig, progress: bool = True) -> Path:
    """Render the sequence of `seed` and write it to `sequence_path(root, seed)` atomically (`save_npz`), keeping a
    file another process wrote there meanwhile: a sequence enters the cache keys by its mtime, so it is never replaced.

    `progress` shows a bar over the rendered frames (`PrepareConfig.progress`)."""
    from endo3r.data.synthetic import SyntheticConfig, generate, save_npz

    clip = generate(
        SyntheticConfig(num_frames=gen.frames, seed=seed, width=gen.width, height=gen.height, **dict(gen.realism)),
        progress=progress,
    )
    return save_npz(clip, sequence_path(root, seed), replace=False)


def generate_synthetic(
    root: Path, gen: GenerateConfig, progress: bool = True, dataset: str | None = None
) -> list[Path]:
    """Render the synthetic dataset's missing sequences (one .npz per seed) into `root`.

    Each file appears under its final name only once complete, so an interrupted run (Ctrl-C, a kill) leaves the
    finished sequences and a rerun renders only the missing ones. Processes started at once on one root (the shards
    of a batch job) render one at a time under `<root>/.render.lock`, each re-checking what is missing once it holds
    it, so all of them fingerprint the same files. A root with nothing missing is only read (it may be read-only).
    `progress` shows the renderer's frame bars (`PrepareConfig.progress`). `dataset` (its id) spells the overrides a
    conflict names as prepare overrides.

    Returns:
        The path of every sequence, rendered now or before.

    Raises:
        ValueError: `root` holds sequences rendered with other settings (its generate.json says which).
    """
    from endo3r.data.synthetic import render_lock

    if not missing_seeds(root, gen):
        _check_generated_with(root, gen, dataset)
    else:
        with render_lock(root):
            _check_generated_with(root, gen, dataset)
            todo = missing_seeds(root, gen)  # again: another process may have rendered them while this one waited
            for n, seed in enumerate(todo, start=1):
                path = sequence_path(root, seed)
                log.info("rendering synthetic sequence %d of %d (seed %d) into %s", n, len(todo), seed, path)
                render_sequence(root, seed, gen, progress=progress)
    paths = [sequence_path(root, seed) for seed in range(gen.sequences)]
    log.info("synthetic dataset: %d sequences in %s", len(paths), root)
    return paths


def _listed_units(adapter: str, root: Path, options: dict, extra: list[str]) -> list[str] | None:
    """The unit ids the `synthetic_npz` adapter will list once the files named `extra` exist in `root` too, or
    None for another adapter or a glob that is not a plain pattern of top-level names (not worth predicting)."""
    from fnmatch import fnmatchcase

    from endo3r.data._common import safe_id
    from endo3r.data.synthetic_npz import SyntheticNpzDataset

    if adapter != "synthetic_npz":
        return None
    adapter_ = SyntheticNpzDataset(root, options)
    glob = adapter_.options.glob
    if "/" in glob or "**" in glob:
        return None
    names = set(extra) | ({e.name for e in os.scandir(root) if e.is_file()} if root.is_dir() else set())
    clips = [Path(n) for n in names if fnmatchcase(n, glob) and adapter_.is_clip(Path(n))]  # the adapter's rules
    return sorted(safe_id(c.stem) for c in clips)


def resolved_options(dataset: str, cfg: SourceConfig) -> dict[str, Any]:
    """The adapter's `Options` of `cfg.options` with defaults filled in, as a JSON-ready dict.

    Raises:
        ValueError: unknown adapter or option (naming the dataset yaml and the valid ones).
    """
    from endo3r.data import adapter_class
    from endo3r.data._common import parse_options

    adapter = adapter_class(cfg.adapter, f"configs/datasets/{dataset}.yaml: source.adapter")
    options = parse_options(adapter.Options, cfg.options, cfg.adapter)
    return to_jsonable(options)


class DatasetSource:
    """The engine's view of a raw dataset: units are the adapter's sequence ids (sequences opened lazily)."""

    def __init__(self, dataset: str, cfg: SourceConfig):
        self.dataset = dataset
        self.cfg = cfg
        self._seqs: dict[str, Any] | None = None

    def _check_root(self) -> Path:
        """The raw root; ValueError when it, or a folder above it, is a file (e.g. ENDO3R_RAW set to a file)."""
        root = Path(self.cfg.root)
        first = next((p for p in (root, *root.parents) if p.exists()), None)
        if first is not None and not first.is_dir():
            where = f"source.root {root}" if first == root else f"source.root {root}: {first}"
            raise ValueError(
                f"dataset {self.dataset!r}: {where} is a file, expected a folder (check ENDO3R_RAW or "
                f"datasets.{self.dataset}.source.root)"
            )
        return root

    def materialize(self, progress: bool = True) -> None:
        """Render a generated dataset's missing sequences (`source.generate`); real datasets have nothing to do.

        Args:
            progress: show the renderer's progress bars (the engine passes `PrepareConfig.progress`).
        """
        if self.cfg.generate is not None:
            generate_synthetic(self._check_root(), self.cfg.generate, progress=progress, dataset=self.dataset)
            self._seqs = None

    def to_materialize(self) -> PendingRaw | None:
        """What `materialize()` would still render (None when nothing), without writing anything.

        Raises:
            ValueError: the root holds sequences of other generator settings (what `materialize` would raise).
        """
        gen = self.cfg.generate
        if gen is None:
            return None
        root = self._check_root()
        # checked even when every seed is there: `materialize` refuses such a root, so a dry run must not call it cached
        conflict = generated_with_conflict(root, gen, self.dataset) if root.is_dir() else None
        if conflict is not None:
            raise ValueError(conflict)
        todo = missing_seeds(root, gen)
        if not todo:
            return None
        count = f"{len(todo)} sequences" if len(todo) == gen.sequences else f"{len(todo)} of {gen.sequences} sequences"
        realism = f", realism {dict(gen.realism)}" if gen.realism else ""
        what = f"{count} x {gen.frames} frames ({gen.width}x{gen.height}{realism})"
        if root.is_dir():
            problem = f"raw folder {root} is not fully rendered yet (the first `make prepare-data` renders {what})"
        else:  # the wording of an absent raw folder, as every dataset has it
            problem = f"raw folder {root} does not exist (the first `make prepare-data` renders it: {what})"
        units = _listed_units(self.cfg.adapter, root, self.cfg.options, [sequence_path(root, s).name for s in todo])
        return PendingRaw(action="rendered", description=f"{what} into {root}", units=units, problem=problem)

    def _sequences(self) -> dict[str, Any]:
        if self._seqs is None:
            from endo3r.data import adapter_class, open_dataset

            # first: a misspelt adapter would otherwise surface as a missing root pointing at its (absent) module
            adapter_class(self.cfg.adapter, f"configs/datasets/{self.dataset}.yaml: source.adapter")
            root = self._check_root()  # a file there is no "does not exist": the user would look for a folder
            if not root.is_dir():
                how = (
                    "the first `make prepare-data` renders it"
                    if self.cfg.generate is not None
                    else f"set ENDO3R_RAW or datasets.{self.dataset}.source.root=<folder>; layout: see "
                    f"endo3r/data/{self.cfg.adapter}.py"
                )
                raise FileNotFoundError(f"dataset {self.dataset!r}: raw folder {root} does not exist ({how})")
            seqs = open_dataset(self.cfg.adapter, root, self.cfg.options)
            self._seqs = {s.id: s for s in seqs}
        return self._seqs

    def fingerprint_info(self) -> dict[str, Any]:
        """What, besides the raw files, decides what the stages read from them: the adapter and its options.

        The options are resolved (the adapter's `Options` dataclass with its defaults filled in), so writing a
        default explicitly keeps the key, while e.g. hamlyn's `baseline_mm` or c3vd's `depth_scale_mm` turn the same
        files into other depths and must give another key. Every option is kept: none only tunes listing speed or
        logging (`count_slack` of the video adapters decides whether a short video is accepted, which is a meaning).
        `source.generate` stays out: it says how missing files are rendered, and the rendered files are fingerprinted.

        Returns:
            {"adapter": str, "options": {field: value}} (JSON types).

        Raises:
            ValueError: unknown adapter, or an option it does not have (naming the valid ones).
        """
        return {"adapter": self.cfg.adapter, "options": resolved_options(self.dataset, self.cfg)}

    def units(self) -> list[str]:
        return sorted(self._sequences())

    def files(self, unit: str) -> list[Path]:
        return self._sequences()[unit].files()

    def open(self, unit: str):
        return self._sequences()[unit]

    def __getstate__(self):  # worker processes reopen the dataset themselves
        return {"dataset": self.dataset, "cfg": self.cfg, "_seqs": None}


def make_source(dataset: str, source_cfg: dict) -> DatasetSource:
    """The Source of a dataset from its yaml `source:` block (validated here: the engine treats it as opaque)."""
    return DatasetSource(dataset, _source_config(dataset, dict(source_cfg)))
