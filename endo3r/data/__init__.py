"""Raw-dataset adapters: `open_dataset(adapter, root, options)` lists a dataset's sequences.

Each adapter class takes `(root, options)` (options: the fields of its module's `Options` dataclass, as set
under `source.options` in `configs/datasets/<id>.yaml`) and has `sequences() -> list[Sequence]`.

Adding a dataset `<id>` (every step is needed; `python -m endo3r.data.check dataset=<id> root=<folder>` checks the
first three without a mix):

1. `endo3r/data/<id>.py`: a module docstring stating the layout it reads; an `Options` dataclass (a one-line
   docstring per field; build it with `endo3r.data._common.parse_options(Options, options, "<id>")`, which rejects
   unknown keys listing the valid ones) also set as the class attribute `Options`; the adapter class taking
   `(root, options=None)`. `sequences()` returns `endo3r.data.schema.Sequence` subclasses implementing `__len__` and
   `_iter_frames` (yielding `Frame`s: RGB uint8 (H, W, 3), `K` (3, 3) at that resolution, `depth_gt` mm, `T_wc`
   camera-to-world in mm and OpenCV axes; None for what the dataset lacks) and, where the default (every visible
   file under `Sequence.root`) is wrong, `files()` for the raw fingerprint. An adapter that recognises a sequence
   folder by one file (a pose file, a model folder) also has `skipped_folders() -> list[(Path, why)]`, the
   folders its glob matches but `sequences()` leaves out, which `check-data` reports. Build each sequence through
   `schema.isolate(...)` so one whose files are broken fails alone; raise `DataError` naming the file and frame.
   `endo3r/data/_common.py` has the file helpers (`glob_visible`, `sorted_by_number`, `read_image_rgb`, ...).
2. Register the class here: import it and add `"<id>": Class` to `ADAPTERS` (the key is `source.adapter`).
3. `configs/datasets/<id>.yaml` with `name: <id>` (must equal the file name), `source: {adapter, root, options}`
   (`stages.SourceConfig`), `stages:` and per-dataset `params:`. `pack` reads `rectify`, `optical_flow` and
   `video_depth` (and `stereo_depth` where listed), so every dataset lists those three; `video_depth`'s default
   backend needs Depth Anything V2 weights, so a dataset without them sets `params.video_depth.backend: none` (or
   `stereo` for stereo data). `params.pack.supervision: {conf, flow, depth, metric}` switches loss terms off; a flag
   whose labels are missing (`conf` without depth and `T_wc`, `depth` without pseudo-depth) is cleared by `pack`.
4. List `{name: <id>, weight: w}` under `datasets:` of a `configs/mixes/<mix>.yaml`; then `make check-data
   MIX=<mix>` and `make prepare-data MIX=<mix>`. `endo3r.data.layouts` writes synthetic clips in the real
   layouts (and `endo3r.data.synthetic.generate` gives the frames and ground truth) for a test of the adapter.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from endo3r.data.autolaparo import AutoLaparoDataset
from endo3r.data.c3vd import C3vdDataset
from endo3r.data.cholec80 import Cholec80Dataset
from endo3r.data.endomapper import EndomapperDataset
from endo3r.data.endovis17 import EndoVis17Dataset
from endo3r.data.endovis18 import EndoVis18Dataset
from endo3r.data.hamlyn import HamlynDataset
from endo3r.data.scared import ScaredDataset
from endo3r.data.schema import DataError, Frame, Sequence, StereoCalibration
from endo3r.data.stereomis import StereoMisDataset
from endo3r.data.synthetic_npz import SyntheticNpzDataset
from endo3r.data.videos import VideosDataset

ADAPTERS: dict[str, type] = {
    "scared": ScaredDataset,
    "hamlyn": HamlynDataset,
    "c3vd": C3vdDataset,
    "stereomis": StereoMisDataset,
    "endomapper": EndomapperDataset,
    "cholec80": Cholec80Dataset,
    "autolaparo": AutoLaparoDataset,
    "endovis17": EndoVis17Dataset,
    "endovis18": EndoVis18Dataset,
    "synthetic_npz": SyntheticNpzDataset,
    "videos": VideosDataset,
}
"""Adapter name (`source.adapter` in a dataset yaml) -> adapter class."""


def open_dataset(adapter: str, root: Path, options: Mapping[str, Any] | None = None) -> list[Sequence]:
    """List the sequences of a raw dataset.

    Args:
        adapter: a key of `ADAPTERS`.
        root: the dataset's raw root folder.
        options: the adapter's `Options` fields (a dict or an omegaconf DictConfig), or None for defaults.

    Returns:
        The dataset's sequences, each read lazily.

    Raises:
        ValueError: unknown adapter or option.
        DataError: missing or malformed raw files; two folders giving one sequence id.
    """
    cls = adapter_class(adapter)
    if options is not None and not isinstance(options, dict):
        from omegaconf import DictConfig, OmegaConf

        if isinstance(options, DictConfig):
            options = OmegaConf.to_container(options, resolve=True)
    seqs = cls(Path(root), options).sequences()
    seen: dict[str, Sequence] = {}
    for s in seqs:
        # ids drop separators (SCARED's `dataset_1/keyframe_1` and a re-packaged `dataset1/keyframe1` are both
        # `dataset1_keyframe1`): everything keyed by id (cache units, evaluation) would silently keep one of them
        first = seen.setdefault(s.id, s)
        if first is not s:
            raise DataError(
                f"{adapter}: sequence id {s.id!r} from two folders, {first.root} and {s.root}; remove one, or narrow "
                "the adapter's globs (source.options) so that only one matches"
            )
    return seqs


def adapter_class(name: str, key: str = "source.adapter") -> type:
    """The adapter class registered as `name` in `ADAPTERS`.

    Args:
        name: the adapter id (`source.adapter` of a dataset yaml).
        key: where `name` was set, for the message (e.g. "configs/datasets/<id>.yaml: source.adapter").

    Raises:
        ValueError: `name` is not registered; the message names `key`, the known adapters and what to add where
            if `name` is a new adapter.
    """
    cls = ADAPTERS.get(name)
    if cls is None:
        raise ValueError(f"{key}: unknown adapter {name!r}; expected one of {sorted(ADAPTERS)}; {_register_hint(name)}")
    return cls


def _register_hint(adapter: str) -> str:
    """What to add where for an adapter id that is not in `ADAPTERS` (a new adapter's missing registration)."""
    module = Path(__file__).with_name(f"{adapter}.py")
    register = "import its adapter class in endo3r/data/__init__.py and add it to ADAPTERS there"
    if module.is_file():
        return f"endo3r/data/{adapter}.py exists but is not registered: {register}"
    return (
        f"if {adapter!r} is a new dataset (not a misspelt one), write its adapter in endo3r/data/{adapter}.py and "
        f"{register} (the key is `source.adapter` of configs/datasets/<id>.yaml)"
    )


__all__ = ["ADAPTERS", "DataError", "Frame", "Sequence", "StereoCalibration", "adapter_class", "open_dataset"]
