"""`python -m endo3r.data.check`: a quick, read-only look at raw datasets before a long `make prepare-data`.

    python -m endo3r.data.check mix=hybrid                  # every dataset of configs/mixes/hybrid.yaml
    python -m endo3r.data.check dataset=scared root=/data/scared frames=all
    python -m endo3r.data.check datasets=[scared,hamlyn] frames=10
    python -m endo3r.data.check mix=hybrid dataset=c3vd       # one dataset of a mix (the next command says --datasets)
    python -m endo3r.data.check mix=synthetic datasets.synthetic.source.root=data/raw/synthetic_debug \
        datasets.synthetic.source.generate.frames=12          # the `make prepare-data` overrides, as prepare takes them

`make prepare-data`'s key=value overrides besides the check's own options (`mix=`, `datasets.<id>.source.*`,
`datasets.<id>.exclude`, `stages.*`, `cache_root=`, ...) and `--datasets a,b` are accepted too (prepare's run flags,
`--workers`, `--only`, `--verify`, ..., are not): the check composes the real prepare config with them
(`pipeline.config.compose`), checks the sources it names and leaves its excluded sequences out, so the two steps
take the same overrides.

Each dataset is opened exactly as the evaluation opens it (`endo3r.evaluation.evaluate.open_eval_dataset`: the
dataset yaml's adapter, `source.root` with `${oc.env:ENDO3R_RAW,...}`, `source.options`), and every sequence is
streamed through its adapter; the selected frames (`frames=ends`: the first and last, `all`, or every N-th) get
the full checks of `check_sequence`. One table is printed (dataset | sequence | frames | size | has | status), then
"N of M sequences ok" and the `make prepare-data` command to run next (`endo3r.cli.prepare_line`: the make form in a
clone run from its own `.venv`, else this interpreter's): with every prepare override and run flag given, the
configs folder when it is not the default one (`--configs-dir`), and for a generated dataset whose root was
rendered with other settings than its config asks for (its `generate.json`), the overrides that match them (a note
in the table says so). That command is composed and planned before it is printed
(reading only), so a command that cannot work is never printed as the next one. Exit status 0 when everything is ok,
else 1. Nothing is written anywhere.
"""

from __future__ import annotations

import logging
import shlex
import sys
from collections.abc import Iterable
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from endo3r import paths
from endo3r.cli import configs_arguments, error_line, mix_line, prepare_line
from endo3r.cli import next_command as project_command
from endo3r.data._common import check_K
from endo3r.data.schema import BrokenSequence, DataError, Frame, Sequence
from pipeline.config import did_you_mean, read_mix
from pipeline.progress import progress_bar

logger = logging.getLogger(__name__)

ROT_TOL = 1e-4
"""Tolerance of the rotation checks on T_wc (orthonormality and det = 1)."""
FIELDS = ("K", "depth_gt", "T_wc", "timestamps")
"""Per-frame fields reported in the `has` column, in order."""


@dataclass
class CheckOptions:
    """Command-line options of `python -m endo3r.data.check` (key=value)."""

    mix: str | None = None
    """Check the datasets of configs/mixes/<mix>.yaml; null = prepare.yaml's mix unless dataset(s) are given."""
    dataset: str | None = None
    """Check only this dataset (configs/datasets/<id>.yaml; with mix=, one the mix lists)."""
    datasets: list[str] = field(default_factory=list)
    """Check only these datasets (with mix=, ones the mix lists)."""
    frames: str = "ends"
    """Frames given the full checks: ends (first and last), all, or N (every N-th, from frame 0)."""
    configs_dir: str = ""
    """The configs folder (datasets/, mixes/, prepare.yaml); "" = `endo3r.paths.configs_dir()`."""
    root: str | None = None
    """Raw root of the single dataset checked (overrides its yaml's source.root); null = the yaml's."""


@dataclass
class SequenceReport:
    """What `check_sequence` found in one sequence."""

    dataset: str
    """Dataset id."""
    id: str
    """Sequence id."""
    frames: int
    """Frames the adapter lists (`len(seq)`)."""
    checked: int = 0
    """Frames given the full per-frame checks."""
    size: tuple[int, int] | None = None
    """(W, H) of frame 0's left image; None when no frame was read."""
    camera: str = "mono"
    """What the rig is: mono, stereo (raw, with calibration), rectified stereo, omni (+ ' + omni' when both)."""
    has: dict[str, int] = field(default_factory=dict)
    """Field name (`right`, `K`, `depth_gt`, `T_wc`, `timestamps`) -> how many checked frames carry it."""
    depth_valid: float | None = None
    """Mean fraction of depth_gt pixels > 0 over the checked frames that have depth; None without depth."""
    error: str | None = None
    """The first problem found (naming the file or sequence folder and frame); None = ok."""

    @property
    def ok(self) -> bool:
        """True when no problem was found."""
        return self.error is None


def frame_selection(frames: str | int, n: int) -> set[int]:
    """The 0-based indices `frames` selects out of `n` frames.

    Args:
        frames: 'ends' (0 and n-1), 'all', or a positive int N / its string (0, N, 2N, ...).
        n: frames in the sequence.

    Raises:
        ValueError: any other value (names the `frames` config key).
    """
    if frames == "ends":
        return {0, n - 1} if n > 0 else set()
    if frames == "all":
        return set(range(n))
    try:
        step = int(frames)
    except (TypeError, ValueError):
        step = 0
    if isinstance(frames, bool) or step < 1 or str(step) != str(frames).strip():
        raise ValueError(f"config key frames={frames!r}: expected ends, all or a positive integer N (every N-th frame)")
    return set(range(0, n, step))


def _camera(seq: Sequence) -> str:
    if seq.rectified:
        kind = "rectified stereo"
    elif seq.stereo is not None:
        kind = "stereo"
    else:
        kind = "mono"
    if seq.omni is not None:
        return f"{kind} + omni"
    if seq.colmap_camera is not None:  # a distorting COLMAP lens model, undistorted by rectify
        return f"{kind} + {seq.colmap_camera.model} lens"
    return kind


def _check_image(image: np.ndarray | None, what: str, where: str) -> None:
    if image is None:
        raise DataError(f"{where}: no {what}")
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        desc = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
        raise DataError(f"{where}: {what} is {desc}, expected RGB uint8 (H, W, 3)")


def _check_depth(depth: np.ndarray, hw: tuple[int, int], where: str) -> float:
    """Check one depth_gt map; returns its fraction of pixels > 0."""
    depth = np.asarray(depth)
    if depth.shape != hw:
        raise DataError(f"{where}: depth_gt has shape {depth.shape}, expected the image's (H, W) = {hw}")
    finite = np.isfinite(depth)
    if not finite.all():
        raise DataError(
            f"{where}: depth_gt has {int((~finite).sum())} non-finite pixels, expected finite mm (0 = unknown)"
        )
    if (depth < 0).any():
        raise DataError(
            f"{where}: depth_gt has {int((depth < 0).sum())} negative pixels (min {depth.min():g}), expected >= 0"
        )
    return float((depth > 0).mean())


def _check_T_wc(T_wc: np.ndarray, where: str) -> None:
    T = np.asarray(T_wc, dtype=np.float64)
    if T.shape != (4, 4):
        raise DataError(f"{where}: T_wc has shape {T.shape}, expected (4, 4)")
    if not np.all(np.isfinite(T)):
        raise DataError(f"{where}: T_wc is not finite: {T.tolist()}")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=ROT_TOL):
        raise DataError(f"{where}: T_wc's last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    R = T[:3, :3]
    ortho = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if ortho > ROT_TOL or abs(det - 1.0) > ROT_TOL:
        raise DataError(
            f"{where}: T_wc's rotation is not a rotation (max |R^T R - I| = {ortho:.2e}, det = {det:.6f}; "
            f"expected orthonormal to {ROT_TOL:g} with det 1)"
        )


def _check_frame(frame: Frame, first_hw: tuple[int, int] | None, where: str, report: SequenceReport) -> tuple:
    """Full checks of one frame; once all pass, counts its fields into `report`. Returns its (H, W)."""
    _check_image(frame.image, "left image", where)
    hw = tuple(frame.image.shape[:2])
    if first_hw is not None and hw != first_hw:
        raise DataError(f"{where}: image is {hw[1]}x{hw[0]}, frame 0 is {first_hw[1]}x{first_hw[0]} (expected equal)")
    if frame.image_right is not None:
        _check_image(frame.image_right, "right image", where)
        if frame.image_right.shape != frame.image.shape:
            rh, rw = frame.image_right.shape[:2]
            raise DataError(f"{where}: right image is {rw}x{rh}, left is {hw[1]}x{hw[0]} (expected equal)")
    if frame.K is not None:
        check_K(frame.K, f"{where}: K", DataError)
    valid = None if frame.depth_gt is None else _check_depth(frame.depth_gt, hw, where)
    if frame.T_wc is not None:
        _check_T_wc(frame.T_wc, where)

    present = {
        "right": frame.image_right is not None,
        "K": frame.K is not None,
        "depth_gt": valid is not None,
        "T_wc": frame.T_wc is not None,
        "timestamps": frame.timestamp is not None,
    }
    for name in (n for n, p in present.items() if p):
        report.has[name] = report.has.get(name, 0) + 1
    if valid is not None:
        n = report.has["depth_gt"]  # a running mean over the checked frames that have depth
        report.depth_valid = valid if n == 1 else report.depth_valid + (valid - report.depth_valid) / n
    return hw


def check_sequence(seq: Sequence, frames: str | int = "ends") -> SequenceReport:
    """Stream one sequence through its adapter and check it; never raises for bad data.

    Every frame is decoded by the adapter (the `Sequence` interface is sequential), and the cheap checks run on
    all of them: frame indices 0, 1, 2, ..., timestamps strictly increasing, as many frames as `len(seq)`. The
    frames `frames` selects also get the full checks: left image RGB uint8 (H, W, 3) of frame 0's size, right image
    (if any) of the same size, `K` 3x3 finite with positive focals and a last row [0, 0, 1] (`check_K`, the check
    of every K the package reads), `depth_gt` finite >= 0 of the image's (H, W), `T_wc` finite with a rotation
    (orthonormal to 1e-4, det 1).

    Args:
        seq: an adapter's sequence (a `BrokenSequence` reports its listing error).
        frames: 'ends', 'all' or N (see `frame_selection`).

    Returns:
        The report; `error` holds the first problem (the adapter's DataError names the file and frame, the checks
        here name the sequence folder and frame), None when the sequence is ok.

    Raises:
        ValueError: an invalid `frames` (a configuration mistake, not bad data).
    """
    n = len(seq)
    selected = frame_selection(frames, n)
    report = SequenceReport(dataset=seq.dataset, id=seq.id, frames=n, camera=_camera(seq))
    if isinstance(seq, BrokenSequence):
        report.error = str(seq.error) if seq.error is not None else f"{seq.root}: unreadable sequence"
        return report
    first_hw = None
    last_t = None
    k = -1
    try:
        for k, frame in enumerate(seq.frames()):
            where = f"{seq.root} (frame {k})"
            if frame.index != k:
                raise DataError(f"{where}: adapter yielded frame index {frame.index}, expected {k} (frames in order)")
            if frame.timestamp is not None:
                if not np.isfinite(frame.timestamp) or (last_t is not None and frame.timestamp <= last_t):
                    raise DataError(
                        f"{where}: timestamp {frame.timestamp!r} s after {last_t!r} s (expected finite, increasing)"
                    )
                last_t = frame.timestamp
            if k == 0 and (err := seq.rectified_pair_error(frame)) is not None:
                raise err  # rectify would refuse the sequence: a prepare needs both
            if k in selected:  # always holds frame 0, so first_hw is set before any size comparison
                hw = _check_frame(frame, first_hw, where, report)
                if first_hw is None:
                    first_hw = hw
                    report.size = (hw[1], hw[0])
                report.checked += 1
            last = frame
        # a container that over-states its count by at most the sequence's slack (mono videos) is not an error:
        # the adapter ends where decoding ends, and so does every stage
        if 0 < n - (k + 1) <= seq.length_slack:
            report.frames = k + 1
            if k not in selected and k >= 0:  # the real last frame stands in for the listed one
                _check_frame(last, first_hw, f"{seq.root} (frame {k})", report)
                report.checked += 1
        elif k + 1 != n:
            raise DataError(f"{seq.root} (sequence {seq.id}): the adapter yielded {k + 1} frames, it lists {n}")
        if n == 0:
            raise DataError(f"{seq.root} (sequence {seq.id}): no frames")
    except DataError as err:
        report.error = str(err)
    except Exception as err:  # an adapter bug on odd data must not hide the other sequences either
        report.error = f"{type(err).__name__} in the adapter: {err} ({seq.root}, after {k + 1} frame(s) read)"
        logger.exception("sequence %s/%s: unexpected error", seq.dataset, seq.id)
    return report


@dataclass
class DatasetIssue:
    """A dataset that could not be listed at all (missing root, bad yaml, no sequences)."""

    dataset: str
    """Dataset id."""
    message: str
    """What is wrong, naming the folder or file."""
    fatal: bool = True
    """False for a root that `make prepare-data` fills itself (the generated synthetic dataset) and for a note
    beside readable sequences (folders the adapter did not read as sequences)."""
    skipped: int = 0
    """How many folders the note says the adapter left out (0 for every other issue)."""


def _mixes_hint(datasets: list[str], configs_dir: Path) -> str:
    """A hint naming the mixes that list every one of `datasets` (their prepare makes them), or ""."""
    found = _common_mixes(datasets, configs_dir)
    if not found:
        return ""
    listing = f" (the mixes listing it: {', '.join(found)})" if len(found) > 1 else ""
    command = mix_line("check", found[0], configs_dir=configs_dir)
    return f"; check it with the mix that prepares it: mix={found[0]} ({command}){listing}"


def mix_datasets(mix: str, configs_dir: Path) -> list[str]:
    """Dataset ids listed by configs/mixes/<mix>.yaml, in order.

    Raises:
        ValueError: whatever `read_mix` refuses (no such mix, a misspelt key, a bad entry or weight), in its words:
            the check reads the mix as the prepare it precedes does, so it cannot pass a mix that prepare refuses.
    """
    entries, _ = read_mix(Path(configs_dir), mix)
    return [name for name, _ in entries]


@dataclass
class _Source:
    """What the check needs of a dataset yaml's `source:` block."""

    root: Path
    """The resolved raw root (or the `root=` override)."""
    generated: bool
    """Whether `make prepare-data` renders the root (`source.generate`)."""
    adapter: str | None
    """`source.adapter`; None when the yaml has none (the evaluation's opening then says so)."""
    options: dict
    """`source.options` (resolved)."""
    generate: dict | None = None
    """`source.generate` (resolved; None for a dataset that is not generated)."""


def _composed_source(dataset: str, source: dict, root: str | None) -> _Source:
    """A `_Source` of the resolved `source:` mapping of a composed prepare config (`DatasetConfig.source`)."""
    generate = source.get("generate")
    return _Source(
        Path(str(root if root is not None else source.get("root"))),
        generate is not None,
        None if source.get("adapter") is None else str(source["adapter"]),
        dict(source.get("options") or {}),
        None if generate is None else dict(generate),
    )


def dataset_yaml_path(dataset: str, configs_dir: Path) -> Path:
    """Where `dataset`'s config lies: `<configs_dir>/datasets/<dataset>.yaml`."""
    return Path(configs_dir) / "datasets" / f"{dataset}.yaml"


def read_dataset_yaml(dataset: str, configs_dir: Path) -> DictConfig:
    """`<configs_dir>/datasets/<dataset>.yaml`, read (the data check's and the evaluation's one reader).

    Raises:
        ValueError: no such yaml, with the closest dataset id and the ones there are.
    """
    path = dataset_yaml_path(dataset, configs_dir)
    if not path.is_file():
        known = sorted(p.stem for p in path.parent.glob("*.yaml"))
        raise ValueError(f"dataset={dataset!r}: no {path}{did_you_mean(dataset, known)}; known datasets: {known}")
    return OmegaConf.load(path)


def _source(dataset: str, configs_dir: Path, root: str | None) -> _Source:
    """The `source:` block of configs/datasets/<dataset>.yaml, with `root` (when given) instead of its root."""
    source = read_dataset_yaml(dataset, configs_dir).get("source") or OmegaConf.create({})
    return _yaml_source(source, dataset_yaml_path(dataset, configs_dir), root)


def _yaml_source(source: DictConfig, path: Path, root: str | None) -> _Source:
    """A `_Source` of the `source:` node read from the dataset yaml at `path` (named in the message)."""
    try:
        if root is None:
            root = source.root  # resolves ${oc.env:ENDO3R_RAW,...} here, as the evaluation does
        options = OmegaConf.to_container(source.get("options") or OmegaConf.create({}), resolve=True)
    except Exception as err:
        raise ValueError(f"{path}: expected source.root and source.options ({err})") from err
    adapter = source.get("adapter")
    generate = source.get("generate")
    generate = None if generate is None else OmegaConf.to_container(generate, resolve=True)
    return _Source(Path(str(root)), generate is not None, None if adapter is None else str(adapter), options, generate)


def _yaml_source_with(dataset: str, configs_dir: Path, overrides: list[str]) -> dict:
    """The resolved `source:` of configs/datasets/<dataset>.yaml with the `datasets.<dataset>.source.*` overrides
    applied, as `DatasetConfig.source` holds it for a dataset a mix lists."""
    path = dataset_yaml_path(dataset, configs_dir)
    source = read_dataset_yaml(dataset, configs_dir).get("source") or OmegaConf.create({})
    _yaml_source(source, path, None)  # the yaml's own errors, named as for any dataset
    prefix = f"datasets.{dataset}.source."
    mine = [o[len(prefix) :] for o in overrides if o.startswith(prefix)]
    try:
        return OmegaConf.to_container(OmegaConf.merge(source, OmegaConf.from_dotlist(mine)), resolve=True)
    except Exception as err:
        given = ", ".join(prefix + m for m in mine)
        raise ValueError(f"endo3r.data.check: {given}: not valid for {path} ({err})") from err


_PROBE_CHILDREN = 20
"""At most this many sub-folders of a root are tried as the real root (a wrong root may be a big folder)."""


def _recursive(options: dict) -> bool:
    """Whether an adapter's options hold a recursive glob (`**`): such an adapter is never tried on a folder above
    the root, which could be a whole disk."""
    values = [v for value in options.values() for v in (value if isinstance(value, list) else [value])]
    return any(isinstance(v, str) and "**" in v for v in values)


def _sequences_in(adapter: str, options: dict, folder: Path) -> int:
    """How many sequences `adapter` lists in `folder` (0 when it lists none or cannot read the folder)."""
    from endo3r.data import open_dataset

    previous = logging.root.manager.disable
    logging.disable(logging.INFO)  # a probe's own listing messages are not the user's dataset
    try:
        return len(open_dataset(adapter, folder, options))
    except (DataError, ValueError, OSError):
        return 0
    finally:
        logging.disable(previous)


def _root_hint(dataset: str, src: _Source) -> str:
    """A hint ("; but <folder> holds N sequence(s) ...") when a folder next to a root the adapter cannot list (its
    parent, its grandparent or one of its sub-folders) is a root it can: the usual wrong-root mistakes; else ""."""
    if src.adapter is None:
        return ""
    root = src.root
    candidates: list[Path] = []
    if not _recursive(src.options):
        candidates += [p for p in root.parents[:2] if p.is_dir()]
    if root.is_dir():
        children = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
        candidates += children[:_PROBE_CHILDREN]
    for folder in candidates:
        n = _sequences_in(src.adapter, src.options, folder)
        if n:
            return (
                f"; but {folder} holds {n} {dataset} sequence(s): is that the raw root? (pass dataset={dataset} "
                f"root={folder}, or make source.root resolve to it: ENDO3R_RAW {paths.raw_env()})"
            )
    return ""


def _skipped_note(dataset: str, src: _Source) -> DatasetIssue | None:
    """A non-fatal note listing the folders the adapter leaves out (one whose identifying file, e.g. a pose or
    calibration file, went missing vanishes from the dataset without an error), or None."""
    from endo3r.data import adapter_class

    if src.adapter is None:
        return None
    cls = adapter_class(src.adapter, f"dataset {dataset}: source.adapter")
    if not hasattr(cls, "skipped_folders"):
        return None
    skipped = cls(src.root, src.options).skipped_folders()
    if not skipped:
        return None
    listed = "; ".join(f"{path}: {why}" for path, why in skipped)
    return DatasetIssue(
        dataset,
        f"{len(skipped)} folder(s) not read as sequences ({listed}); if one is a sequence, add what it lacks",
        fatal=False,
        skipped=len(skipped),
    )


def check_dataset(
    dataset: str,
    frames: str | int = "ends",
    configs_dir: Path | None = None,
    root: str | None = None,
    source: dict | None = None,
    exclude: list[str] | None = None,
) -> tuple[list[SequenceReport], DatasetIssue | None]:
    """Open one dataset as the evaluation does and check every sequence (a progress bar over sequences).

    `source` (the resolved `source:` of a composed prepare config, with its overrides) replaces the yaml's root and
    options; `root` (when given) replaces the root of either; `exclude` (that config's `datasets.<id>.exclude`)
    replaces the yaml's `exclude:` -- excluded sequences are not checked, as prepare does not read them.

    Returns:
        (one report per sequence, None), (the reports, a non-fatal note) when the adapter leaves folders out that
        look like sequences (`skipped_folders()` of the adapter), or ([], the issue) when the dataset cannot be
        listed (with a hint when a folder next to the root is one the adapter can list).
    """
    from endo3r.evaluation.evaluate import open_eval_dataset

    configs_dir = paths.resolve_configs_dir(configs_dir)
    try:
        src = _source(dataset, configs_dir, root) if source is None else _composed_source(dataset, source, root)
        raw_root, generated = src.root, src.generated
        blocked = next((p for p in (raw_root, *raw_root.parents) if p.exists() and not p.is_dir()), None)
        if blocked is not None:  # nothing can be read or rendered there: not "not rendered yet"
            return [], DatasetIssue(
                dataset, f"raw folder {raw_root}: {blocked} is a file, expected a folder (ENDO3R_RAW {paths.raw_env()})"
            )
        if not raw_root.is_dir():
            if generated:
                return [], DatasetIssue(
                    dataset, f"{raw_root} does not exist yet; `make prepare-data` renders it on first use", False
                )
            # the hint names the dataset: root= alone is refused when a mix checks several
            hint = f"or pass dataset={dataset} root=<folder>"
            return [], DatasetIssue(
                dataset,
                f"raw folder {raw_root} does not exist (ENDO3R_RAW {paths.raw_env()}; {hint})"
                + _root_hint(dataset, src),
            )
        try:
            if source is None:
                seqs = open_eval_dataset(dataset, None if root is None else str(root), configs_dir=Path(configs_dir))
            else:
                seqs = open_eval_dataset(
                    dataset, str(raw_root), options=src.options, configs_dir=Path(configs_dir), exclude=exclude
                )
        except DataError as err:  # the adapter lists nothing: say what the folder holds and where the layout is
            if not any(not p.name.startswith(".") for p in raw_root.iterdir()):
                message = f"raw folder {raw_root} is empty"
            else:
                message = str(err)
            if src.adapter is not None:
                message += f" (layout read: see endo3r/data/{src.adapter}.py)"
            return [], DatasetIssue(dataset, message + _root_hint(dataset, src))
        note = _skipped_note(dataset, src)
        if exclude:
            left_out = f"{len(exclude)} sequence(s) excluded, not checked (exclude: {', '.join(exclude)})"
            note = DatasetIssue(dataset, left_out, fatal=False) if note is None else note
            if note.message != left_out:
                note.message = f"{note.message}; {left_out}"
    except (DataError, ValueError, OSError) as err:
        return [], DatasetIssue(dataset, str(err))
    reports = [check_sequence(s, frames) for s in progress_bar(seqs, desc=f"check {dataset}", unit="seq")]
    for r in reports:  # the config's dataset id (scared_test), not the adapter's (scared): the table names what to fix
        r.dataset = dataset
    return reports, note


def _has_text(r: SequenceReport) -> str:
    parts = [r.camera]
    for name in FIELDS:
        count = r.has.get(name, 0)
        if count == 0:
            continue
        label = name
        if name == "depth_gt" and r.depth_valid is not None:
            label = f"depth_gt ({100 * r.depth_valid:.0f}% valid)"
        parts.append(label if count == r.checked else f"{label} {count}/{r.checked}")
    return ", ".join(parts)


def format_table(reports: Iterable[SequenceReport], issues: Iterable[DatasetIssue] = ()) -> str:
    """The plain-text table: dataset | sequence | frames | size | has | status (one line per dataset issue)."""
    rows = [("dataset", "sequence", "frames", "size", "has", "status")]
    for r in reports:
        size = f"{r.size[0]}x{r.size[1]}" if r.size else "-"
        rows.append((r.dataset, r.id, str(r.frames), size, _has_text(r), "ok" if r.ok else r.error))
    for issue in issues:
        rows.append((issue.dataset, "-", "-", "-", "-", issue.message))
    widths = [max(len(row[c]) for row in rows) for c in range(5)]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row[:5], widths)) + "  " + row[5] for row in rows]
    lines.insert(1, "-" * min(160, len(lines[0]) + 10))
    return "\n".join(lines)


def next_command(
    mix: str | None,
    datasets: list[str],
    root: str | None,
    configs_dir: Path,
    only: bool = True,
    overrides: Iterable[str] = (),
) -> str:
    """The `make prepare-data` command (`endo3r.cli.prepare_line`) that prepares what was checked (`only`: just
    `datasets` of the mix) from the configs folder checked (named when it is not the default one), with the prepare
    `overrides` (in order; prepare's run flags may be among them) after the root override."""
    args: list[str] = []
    if mix is None:
        mix = _common_mix(datasets, configs_dir)
        if mix is None:
            # the evaluation's spelling of the folder
            configs = [f"configs_dir={configs_dir}"] if configs_arguments(configs_dir) else []
            evaluate = project_command("eval", *configs, "dataset=<id>", "...")
            return (
                f"nothing to prepare: no mix in {Path(configs_dir) / 'mixes'} lists {', '.join(datasets)} (add them to "
                f"one; a dataset no mix lists is evaluated on its raw frames: {evaluate})"
            )
    if only:
        args += ["--datasets", ",".join(datasets)]
    if root is not None:
        args.append(f"datasets.{datasets[0]}.source.root={root}")
    args += list(overrides)
    return prepare_line(mix, args, configs_dir=configs_dir)


def _common_mixes(datasets: list[str], configs_dir: Path) -> list[str]:
    """The mixes listing every one of `datasets`, sorted by name."""
    from endo3r.evaluation.rectified import mixes_listing

    return sorted(set.intersection(*(set(mixes_listing(d, configs_dir)) for d in datasets))) if datasets else []


def _common_mix(datasets: list[str], configs_dir: Path) -> str | None:
    """The first (by name) mix listing every one of `datasets`, or None."""
    common = _common_mixes(datasets, configs_dir)
    return common[0] if common else None


_CHECK_KEYS = frozenset(f.name for f in fields(CheckOptions))
"""The check's own option names; `mix` is shared with `make prepare-data`."""


PREPARE_RUN_FLAGS = {
    "--only": True,
    "--from": True,
    "--force": False,
    "--dry-run": False,
    "--verify": False,
    "--no-reuse": False,
    "--workers": True,
    "--shard": True,
    "--wait-shards": True,
    "--strict-code": False,
}
"""`python -m pipeline prepare`'s flags that say how a prepare runs, not which raw data it reads (flag -> whether it
takes a value): the check skips them, so one ARGS serves both targets (a test keeps this in step with the parser)."""


def split_arguments(argv: list[str]) -> tuple[list[str], list[str], list[str] | None, list[str]]:
    """Separate the check's options from `make prepare-data`'s arguments.

    A `key=value` whose key is an option of `CheckOptions` is the check's; one with a dotted key
    (`datasets.<id>.source.root=...`, `stages.<s>.params.<f>=...`) or a top-level prepare.yaml key (`cache_root`,
    `workers`, ...) is a prepare override; `--datasets a,b` (prepare's flag) names the datasets, `--configs-dir D`
    is the check's `configs_dir=D`, and prepare's run flags (`PREPARE_RUN_FLAGS`: `--only`, `--workers 4`, ...) are
    skipped with a warning (and kept for the printed prepare command). Anything else is left to the check's option
    parser, which names the valid keys.

    Returns:
        (check options, prepare overrides in order, the `--datasets` ids or None, the skipped run flags as the
        words they were given in).

    Raises:
        ValueError: `--datasets` without a value.
    """
    from pipeline.config import PrepareFile

    prepare_keys = {f.name for f in fields(PrepareFile)} - _CHECK_KEYS
    check, overrides, flag, flags = [], [], None, []
    items = iter(argv)
    for arg in items:
        if arg == "--datasets":
            flag = next(items, None)
            if flag is None or flag.startswith("-"):
                raise ValueError("endo3r.data.check: --datasets takes comma-separated dataset ids, e.g. --datasets a,b")
            continue
        if arg.startswith("--datasets="):
            flag = arg.partition("=")[2]
            continue
        name, eq, value = arg.partition("=")
        if name == "--configs-dir":
            value = value if eq else next(items, None)
            if value is None:
                raise ValueError("endo3r.data.check: --configs-dir takes a folder")
            check.append(f"configs_dir={value}")
            continue
        if name in PREPARE_RUN_FLAGS:
            flags.append(arg)
            if not eq and PREPARE_RUN_FLAGS[name]:
                flags.append(next(items, ""))
            continue
        if eq and name not in _CHECK_KEYS and ("." in name or name in prepare_keys):
            overrides.append(arg)
        else:
            check.append(arg)
    if flags:
        logger.warning("ignored prepare run flag(s) %s: check-data reads the raw data only", shlex.join(flags))
    datasets = None if flag is None else [d.strip() for d in flag.split(",") if d.strip()]
    return check, overrides, datasets, flags


def generate_match(dataset: str, src: _Source) -> tuple[DatasetIssue | None, list[str]]:
    """For a generated dataset whose root holds sequences rendered with other settings than its `source.generate`
    asks for (`generate.json`, or the clips of a root from before the record): a note saying so and the prepare
    overrides that match the rendered settings (a fatal issue and [] when no override can); (None, []) otherwise.
    Reads only."""
    if src.generate is None or not src.root.is_dir():
        return None, []
    from stages import generate_overrides, generate_settings, generated_with_conflict, make_source, rendered_settings

    source = {"adapter": src.adapter or "?", "root": str(src.root), "options": src.options, "generate": src.generate}
    try:
        gen = make_source(dataset, source).cfg.generate
    except ValueError as err:
        return DatasetIssue(dataset, str(err)), []
    have = rendered_settings(src.root)
    if have is None:
        return None, []
    matching = generate_overrides(have, gen, dataset)
    if matching == []:
        return None, []
    if matching is None:  # prepare's own refusal, word for word
        return DatasetIssue(dataset, generated_with_conflict(src.root, gen, dataset) or ""), []
    what = f"{src.root} was rendered with {have}, source.generate asks for {generate_settings(gen)}"
    delete = f"delete {src.root} to render the config's settings, or point source.root at another folder"
    note = f"{what}: the command below passes the overrides that match the rendered sequences (or {delete})"
    return DatasetIssue(dataset, note, fatal=False), matching


def _replace_keys(overrides: list[str], replacements: list[str]) -> list[str]:
    """`overrides` without those whose key one of `replacements` sets, then `replacements`."""
    keys = {r.partition("=")[0] for r in replacements}
    return [o for o in overrides if o.partition("=")[0] not in keys] + list(replacements)


def plan_problem(configs_dir: Path, mix: str, overrides: list[str], names: list[str]) -> str | None:
    """Why `make prepare-data MIX=<mix> ARGS=<overrides>` cannot plan the datasets `names`, or None: the prepare
    config must compose and each dataset's source must open and say what it would render (a generated root of other
    settings is refused here, as prepare refuses it), and each of its stages must accept its params and find the
    weights files they name (`pipeline.plan.stage_files`). Reads only: nothing is rendered or hashed."""
    from pipeline.config import compose
    from pipeline.plan import apply_exclude, exclude_where, stage_files

    try:
        cfg = compose(Path(configs_dir), [f"mix={mix}", *overrides])
    except ValueError as err:
        return str(err)
    for name in names:
        if name not in cfg.datasets:
            return f"mix {mix} does not list dataset {name}"
        try:
            ds = cfg.datasets[name]
            for stage in ds.stages:
                stage_files(cfg.registry.STAGES[stage], ds.params[stage])
            source = cfg.registry.make_source(name, ds.source)
            pending = getattr(source, "to_materialize", None)
            if (pending() if pending is not None else None) is None:  # listable now: its exclusions must name units
                apply_exclude(sorted(source.units()), ds.exclude, name, exclude_where(cfg, name))
        except (ValueError, DataError, OSError) as err:
            return f"dataset {name}: {err}"
    return None


def main(argv: list[str] | None = None, prog: str = "endo3r.data.check") -> int:
    """CLI entry: key=value options (see `CheckOptions`) and `make prepare-data`'s overrides (`split_arguments`);
    prints the table; returns 0 if all ok, else 1. `prog` is the command as its --help and option errors name it
    (`endo3r check` from the front end)."""
    from endo3r.options import parse_options
    from pipeline.config import compose

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    check_argv, overrides, flag, run_flags = split_arguments(list(argv or []))
    opts = parse_options(CheckOptions, check_argv, prog)
    configs_dir = Path(opts.configs_dir) if opts.configs_dir else paths.configs_dir()
    if flag is not None:
        if opts.dataset is not None or opts.datasets:
            raise ValueError("endo3r.data.check: give --datasets or dataset= / datasets=, not two of them")
        opts.datasets = flag
    if opts.dataset is not None and opts.datasets:
        raise ValueError("endo3r.data.check: give dataset= or datasets=, not both")
    mix = opts.mix
    only = [opts.dataset] if opts.dataset is not None else list(opts.datasets)
    if mix is None and not only:
        mix = str(OmegaConf.load(configs_dir / "prepare.yaml").get("mix", "synthetic"))
    names = only
    if mix is not None:
        listed = mix_datasets(mix, configs_dir)
        # dataset(s) with a mix (`make check-data MIX=hybrid ARGS=dataset=scared`): just those, prepared by that mix
        missing = [d for d in only if d not in listed]
        if missing:
            hint = _mixes_hint(missing, configs_dir)
            raise ValueError(f"endo3r.data.check: mix={mix} does not list {missing}; it lists {listed}{hint}")
        names = only or listed
    if opts.root is not None and len(names) != 1:
        raise ValueError(
            f"endo3r.data.check: root= overrides one dataset's raw folder, but {len(names)} are checked "
            f"({', '.join(names)}); pass dataset=<id> root=<folder>"
        )
    frame_selection(opts.frames, 1)  # a bad frames= fails before any work

    # The sources are those of the prepare config the next command composes, so both steps read the same roots.
    prepare_mix = mix if mix is not None else _common_mix(names, configs_dir)
    sources: dict[str, dict] = {}
    if overrides and prepare_mix is None:
        # a dataset no mix lists (Hamlyn) is read with its yaml's source: its own source keys still apply to it
        alone = [o for o in overrides if not any(o.startswith(f"datasets.{n}.source.") for n in names)]
        if alone:
            raise ValueError(
                f"endo3r.data.check: {alone[0]!r} is a `make prepare-data` override, but no mix in "
                f"{configs_dir / 'mixes'} lists {', '.join(names)}; pass mix=<name>, or check a raw folder alone "
                f"with dataset=<id> root=<dir> (and datasets.<id>.source.* keys)"
            )
        sources = {n: _yaml_source_with(n, configs_dir, overrides) for n in names}
    root_override = [] if opts.root is None else [f"datasets.{names[0]}.source.root={opts.root}"]
    excludes: dict[str, list[str]] = {}
    problem = None
    if prepare_mix is not None:
        try:
            cfg = compose(configs_dir, [f"mix={prepare_mix}", *root_override, *overrides])
            sources = {n: cfg.datasets[n].source for n in names if n in cfg.datasets}
            excludes = {n: list(cfg.datasets[n].exclude) for n in names if n in cfg.datasets}
        except ValueError as err:
            if overrides:
                raise  # the overrides given are wrong: say so now, as prepare would
            problem = str(err)  # the configs themselves: the datasets are still checked, from their yamls

    reports: list[SequenceReport] = []
    issues: list[DatasetIssue] = []
    matching: list[str] = []
    for name in names:
        got, issue = check_dataset(
            name, opts.frames, configs_dir, opts.root, source=sources.get(name), exclude=excludes.get(name)
        )
        reports += got
        if issue is not None:
            issues.append(issue)
        try:
            src = (
                _composed_source(name, sources[name], opts.root)
                if name in sources
                else _source(name, configs_dir, opts.root)
            )
        except ValueError:
            continue  # check_dataset reported it
        note, extra = generate_match(name, src)
        if note is not None:
            issues.append(note)
        matching += extra
    print(format_table(reports, issues))
    n_ok = sum(r.ok for r in reports)
    fatal = [i for i in issues if i.fatal]
    print()
    summary = f"{n_ok} of {len(reports)} sequences ok"
    if fatal:
        summary += f"; {len(fatal)} dataset(s) not readable: {', '.join(i.dataset for i in fatal)}"
    skipped = sum(i.skipped for i in issues)
    if skipped:
        summary += f"; {skipped} folder(s) not read as sequences (see the table)"
    print(summary)
    given = _replace_keys(overrides, matching)
    command = next_command(mix, names, opts.root, configs_dir, only=bool(only), overrides=[*given, *run_flags])
    if prepare_mix is not None and problem is None and not fatal:
        problem = plan_problem(configs_dir, prepare_mix, [*root_override, *given], names)
    everything_ok = n_ok == len(reports) and not fatal and problem is None
    if problem is not None:  # never print a command as the next step that would fail at once
        print(f"prepare cannot work yet: {problem}")
    elif everything_ok:
        print(f"next: {command}")
    else:
        print(f"fix the problems above, then: {command}")
    return 0 if everything_ok else 1


def cli(argv: list[str] | None = None) -> int:
    """`python -m endo3r.data.check` (`make check-data`): `main`'s status, with input errors (a bad key, an unknown
    mix) printed as one line and exit status 2 instead of a traceback."""
    try:
        return main(list(sys.argv[1:] if argv is None else argv))
    except (ValueError, FileNotFoundError, DataError) as err:
        print(error_line("endo3r.data.check", err), file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(cli())
