"""Evaluation input from the prepared cache: the `rectify` stage's frames, the ones the network is trained on.

Training reads the `pack` shards, which are built from `rectify.h5` (rectified, undistorted left view at the working
size, `depth_gt` moved into the rectified left frame, `T_wc` re-based on the rectified frame 0); the released Endo3R
SCARED protocol likewise scores `left_rectified` against `depthmap_rectified` (its `eval/eval.py`). This module
finds a dataset's `rectify` output exactly as the training DataModule finds its `pack` output (the prepare
composition of the same mix, cache root and `key=value` overrides, so the cache key is the one `make prepare-data`
produced) and exposes every unit as an `endo3r.data.schema.Sequence`, so the evaluation code is the same for raw
and rectified frames.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from endo3r.backends.h5io import FramesH5
from endo3r.data.schema import DataError, Frame, Sequence
from pipeline.config import read_mix

logger = logging.getLogger(__name__)

STAGE = "rectify"
"""The stage whose output is evaluated (stages/rectify.py)."""
FILE_NAME = f"{STAGE}.h5"
"""Its per-unit file."""
FRAME_SOURCES = ("raw", "rectified")
"""Values of the evaluation's `frame_source` option."""


def prepare_command(mix: str, dataset: str, overrides: list[str], configs_dir: Path | str | None = None) -> str:
    """The prepare command that writes `dataset`'s `rectify` output of `mix` under these overrides, reading the
    configs folder the evaluation reads."""
    from endo3r.cli import prepare_line

    return prepare_line(mix, ["--only", STAGE, "--datasets", dataset, *overrides], configs_dir=configs_dir)


def mixes_listing(dataset: str, configs_dir: Path) -> list[str]:
    """Names of the mixes (configs/mixes/*.yaml) whose `datasets` list `dataset`, sorted.

    Raises:
        ValueError: a mix file `read_mix` refuses (naming it and what is wrong): the prepare it would send the user
            to would refuse it too.
    """
    configs_dir = Path(configs_dir)
    names = []
    for path in sorted((configs_dir / "mixes").glob("*.yaml")):
        entries, _ = read_mix(configs_dir, path.stem)
        if any(name == dataset for name, _ in entries):
            names.append(path.stem)
    return names


@dataclass
class RectifiedCache:
    """A dataset's finished `rectify` output for the current configs."""

    dataset: str
    """Dataset id."""
    mix: str
    """The prepare mix whose composition gave the key."""
    key: str
    """Full cache key of the stage output."""
    folder: Path
    """`<cache_root>/<dataset>/rectify/<key16>/`: one sub-folder per unit."""
    units: list[str]
    """Unit (sequence) ids, sorted."""
    params: dict
    """The stage's resolved params (width, height, alpha)."""
    overrides: list[str] = field(default_factory=list)
    """The prepare overrides the key was computed with (beyond mix=)."""

    @property
    def size_hw(self) -> tuple[int, int]:
        """(H, W) of the rectified frames (the working size)."""
        return int(self.params["height"]), int(self.params["width"])

    def describe(self) -> dict:
        """What summary.json records about the evaluated frames."""
        return {
            "source": "rectified",
            "stage": STAGE,
            "dataset": self.dataset,
            "mix": self.mix,
            "cache_folder": str(self.folder),
            "key16": self.key[:16],
            "key": self.key,
            "working_size_hw": list(self.size_hw),
            "params": dict(self.params),
            "prepare_overrides": list(self.overrides),
        }


def _prepare_overrides(
    dataset: str, cache_root: str | None, root: str | None, overrides: list[str] | tuple[str, ...]
) -> list[str]:
    out = [] if cache_root is None else [f"cache_root={cache_root}"]
    if root is not None:  # the raw fingerprint enters the key: the same folder `make prepare-data` read
        out.append(f"datasets.{dataset}.source.root={root}")
    return out + list(overrides)


def locate_rectified(
    dataset: str,
    configs_dir: Path | str,
    mix: str | None = None,
    cache_root: str | None = None,
    root: str | None = None,
    overrides: list[str] | tuple[str, ...] = (),
) -> RectifiedCache:
    """Find `dataset`'s finished `rectify` output by recomputing its cache key from the current configs.

    Args:
        dataset: dataset id (configs/datasets/<id>.yaml).
        configs_dir: the configs folder (holding prepare.yaml, mixes/, datasets/, stages/).
        mix: the prepare mix to compose; None = every mix listing the dataset, the first with a finished output.
        cache_root: the cache folder `make prepare-data` wrote to; None = prepare.yaml's `cache_root`.
        root: raw dataset folder (`datasets.<id>.source.root`); None = the dataset yaml's.
        overrides: further prepare `key=value` overrides (the ones `make prepare-data` was given).

    Raises:
        ValueError: no mix lists the dataset, the given mix does not, or its stages lack `rectify`.
        FileNotFoundError: the output is missing, partial or damaged; the message holds the command that makes it.
    """
    import pipeline
    from pipeline.keys import HASH_CACHE_NAME, FileHashCache
    from pipeline.plan import damaged_units, load_final, plan_dataset
    from pipeline.status import stage_status

    configs_dir = Path(configs_dir)
    listing = mixes_listing(dataset, configs_dir)
    if mix is None:
        if not listing:
            raise ValueError(
                f"dataset={dataset!r}: no mix in {configs_dir / 'mixes'} lists it, so `make prepare-data` never "
                "rectifies it; evaluate its adapter frames with frame_source=raw, or add it to a mix and prepare it"
            )
        candidates = listing
    elif mix not in listing:
        raise ValueError(f"config key mix={mix!r}: it does not list dataset {dataset!r}; mixes that do: {listing}")
    else:
        candidates = [mix]
    extra = _prepare_overrides(dataset, cache_root, root, overrides)
    problems = []
    for name in candidates:
        cfg = pipeline.compose(configs_dir, [f"mix={name}", *extra])
        ds = cfg.datasets[dataset]
        if STAGE not in ds.stages:
            raise ValueError(f"configs/datasets/{dataset}.yaml: its stages {ds.stages} do not include {STAGE!r}")
        command = prepare_command(name, dataset, extra, configs_dir)
        hashes = FileHashCache(cfg.cache_root / HASH_CACHE_NAME, readonly=True)
        try:
            plan = plan_dataset(cfg, ds, hashes, stages=[STAGE])  # the later stages' weights do not matter here
        except FileNotFoundError as err:
            # the sources already name the dataset ("dataset 'x': raw folder ... does not exist")
            prefix = f"dataset {dataset!r}: "
            what = str(err) if str(err).startswith(prefix) else prefix + str(err)
            raise FileNotFoundError(
                f"{what}; then make the rectified frames with: {command}{_overrides_hint(overrides)}"
            ) from err
        rect = plan.stages[STAGE]
        records = load_final(rect)
        if records is not None and set(plan.units) <= set(records):
            bad = damaged_units({u: records[u] for u in plan.units}, rect.dirs.final, rehash=False)
            if not bad:
                logger.info("evaluating the rectified frames of %s (mix %s) in %s", dataset, name, rect.dirs.final)
                return RectifiedCache(
                    dataset=dataset,
                    mix=name,
                    key=rect.key,
                    folder=rect.dirs.final,
                    units=list(plan.units),
                    params=dict(rect.params_json),
                    overrides=extra,
                )
        problems.append((name, rect.dirs.final, rect.key[:16], stage_status(rect, plan.units).cell, command))
    name, final, key16, state, command = problems[0]
    others = "" if len(problems) == 1 else f" (also tried mixes {[p[0] for p in problems[1:]]})"
    raise FileNotFoundError(
        f"dataset {dataset!r}: the {STAGE} stage output for the current configs (mix {name!r}, key {key16}) is "
        f"{state} at {final}{others}; make it with: {command}   (or evaluate the raw adapter frames: frame_source=raw)"
        f"{_overrides_hint(overrides)}"
    )


def _overrides_hint(overrides: list[str] | tuple[str, ...]) -> str:
    """A reminder for a lookup without prepare overrides: a cache prepared with some has other keys."""
    if overrides:
        return ""
    return (
        "; if the data was prepared with key=value overrides (a training run's data.prepare_overrides), pass the "
        "same ones as prepare_overrides=[k=v,...], or a ckpt inside its run folder (runs/<mix>/<exp>/checkpoints/)"
    )


class RectifiedSequence(Sequence):
    """One unit of the `rectify` output as a lazily read sequence (frames decoded one at a time).

    Frames carry the rectified left image, `K` at the working size, `depth_gt` (mm, rectified left frame; 0 where
    unknown, outside `valid_area` or non-finite), `T_wc` (re-based on the rectified frame 0) and timestamps.
    """

    def __init__(self, dataset: str, unit: str, folder: Path):
        """
        Args:
            dataset: dataset id.
            unit: unit (sequence) id.
            folder: the unit's folder holding `rectify.h5`.

        Raises:
            DataError: the file is missing or its arrays disagree in length or shape.
        """
        path = Path(folder) / FILE_NAME
        if not path.is_file():
            raise DataError(f"{path}: missing (expected the {STAGE} output of sequence {unit!r})")
        super().__init__(dataset=dataset, id=unit, root=Path(folder), rectified=True)
        self.path = path
        with h5py.File(path, "r") as f:  # metadata once; frames are read lazily through FramesH5
            shapes = {name: f[name].shape for name in f.keys()}
            valid = np.asarray(f["valid_area"][()], bool) if "valid_area" in f else None
            attrs = dict(f.attrs)
        left = shapes.get("left")
        if left is None or len(left) != 4 or left[-1] != 3:
            raise DataError(f"{path}: expected a 'left' array (T, H, W, 3), got {left} (arrays: {sorted(shapes)})")
        self._n = int(left[0])
        self.size_hw = (int(left[1]), int(left[2]))
        """(H, W) of the rectified frames."""
        for name in ("depth_gt", "T_wc", "timestamps"):
            if name in shapes and shapes[name][0] != self._n:
                raise DataError(f"{path}: '{name}' has {shapes[name][0]} frames, 'left' has {self._n}")
        if "depth_gt" in shapes and tuple(shapes["depth_gt"][1:]) != self.size_hw:
            raise DataError(f"{path}: 'depth_gt' frames are {shapes['depth_gt'][1:]}, expected {self.size_hw}")
        if valid is not None and valid.shape != (1, *self.size_hw):
            raise DataError(
                f"{path}: 'valid_area' is {valid.shape}, expected (1, {self.size_hw[0]}, {self.size_hw[1]})"
            )
        self.valid_area = None if valid is None else valid[0]
        """(H, W) bool: rectified pixels that see the raw image (None: all of them)."""
        self.K = None if "K" not in attrs else np.asarray(attrs["K"], np.float64)
        """(3, 3) intrinsics at the working size, when the dataset knows them."""
        self.kind = str(attrs.get("kind", ""))
        """stereo / rectified / mono: what the stage did."""
        self._arrays = set(shapes)
        self._h5 = FramesH5(path)

    def __len__(self) -> int:
        return self._n

    def files(self) -> list[Path]:
        return [self.path]

    def _depth(self, k: int) -> np.ndarray:
        depth = np.asarray(self._h5.read("depth_gt", k), np.float32)
        keep = np.isfinite(depth) & (depth > 0)
        if self.valid_area is not None:
            # Outside the raw image the rectified GT is extrapolated or empty: it must never be scored.
            keep &= self.valid_area
        return np.where(keep, depth, 0.0).astype(np.float32)

    def _iter_frames(self) -> Iterator[Frame]:
        has_depth, has_pose, has_time = (name in self._arrays for name in ("depth_gt", "T_wc", "timestamps"))
        try:
            for k in range(self._n):
                yield Frame(
                    index=k,
                    image=np.asarray(self._h5.read("left", k), np.uint8),
                    K=None if self.K is None else self.K.copy(),
                    depth_gt=self._depth(k) if has_depth else None,
                    T_wc=np.asarray(self._h5.read("T_wc", k), np.float64) if has_pose else None,
                    timestamp=float(self._h5.read("timestamps", k)) if has_time else None,
                )
        finally:
            self._h5.close()


def open_rectified(cache: RectifiedCache, only: list[str] | None = None) -> list[RectifiedSequence]:
    """The units of a located `rectify` output as sequences (all, or the ids in `only`, in that order).

    Raises:
        ValueError: an id of `only` that is not a unit of the output.
    """
    if only:
        missing = sorted(set(only) - set(cache.units))
        if missing:
            raise ValueError(
                f"sequences={missing} not in the rectified output of {cache.dataset!r} at {cache.folder}; "
                f"available: {cache.units}"
            )
    ids = list(only) if only else cache.units
    return [RectifiedSequence(cache.dataset, u, cache.folder / u) for u in ids]
