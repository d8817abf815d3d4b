"""`make eval`: run a model online over a dataset's sequences and score depth and trajectory (`.protocols`, `.pose`).

    python -m endo3r.evaluation.evaluate dataset=<id> ckpt=<file> [model=full protocol=released policy=endo3r
        frame_source=rectified|raw mix=... cache_root=... prepare_overrides=[k=v,...]
        max_frames=... out=outputs/eval/<id>_<label> root=... device=cuda fps_frames=50
        label=<method name for endo3r.evaluation.report>]

Which frames are scored (`frame_source`):

- `rectified` (the default for every dataset a mix prepares with the `rectify` stage): the stage's `rectify.h5`
  from the prepared cache, found by recomputing its key exactly as training finds its shards (same mix, cache
  root and prepare overrides; for a `ckpt` in a training run folder, `runs/<mix>/<exp>/checkpoints/*.ckpt`, the
  ones left unset come from the run's `config.yaml`): the rectified, undistorted left view at the working size,
  `depth_gt` in that frame (pixels outside `valid_area` masked) and `T_wc` re-based on the rectified frame 0.
  These are the frames the network is trained on, and the released Endo3R SCARED protocol scores
  `left_rectified` against `depthmap_rectified`, so raw distorted frames would measure a different task.
- `raw`: the adapter's own left frames and GT (distorted and unrectified for raw stereo rigs); the default for a
  dataset no mix prepares (e.g. Hamlyn, whose release is already rectified).

Every sequence's left frames go through `endo3r.reconstruct.Reconstructor` (resized to the model input) and the
predicted `T_wc` is compared with the GT `T_wc`. The camera's K is estimated from the predicted pointmaps, as the paper
evaluates (no calibration): the principal point sits at the image centre of the network's convention
(`ModelConfig.principal_point`, from its checkpoint: ((W-1)/2, (H-1)/2) for this project's networks, (W/2, H/2) for
the public ones), so a dataset whose K has it elsewhere (a rectified rig's often does) scores below what its
calibration would allow, by design (`intrinsics=` is refused here).
The GT depth goes where each protocol scores: for protocols on the prediction's grid it is cropped and resized (nearest
by pixel centres, `DEPTH_NEAREST`) the way the predictor fits its input (`Predictor.input_fit`: the Reconstructor's
centre crop, or a resize of the whole frame); for protocols at the GT's resolution (`per_frame_median`,
EndoDAC) it is kept as it is and scored frame by frame as predictions arrive (a streaming predictor holds at most its
lag of full-resolution GT frames). A protocol with an input crop (`endo3r.evaluation.crops`, e.g. EndoDAC's Hamlyn /
C3VD boxes) gets its own predictor run on the cropped frames where the crop applies (a frame the crop does not fit fails
that protocol alone, under `depth_failed`; any other failure of the cropped run, e.g. a 1-frame sequence, fails the
sequence with its own reason); pose metrics come from the uncropped run when there is one. Writes
`<out>/summary.json` (config, evaluated frames, the checkpoint's training step when it records one, overall, per
sequence), `<out>/sequences/<id>.json` and
`<out>/results.md`. Every depth
average over frames (per sequence and overall) comes with `ci95`, its 95% Student-t interval over those frames as
EndoDAC prints it (`endo3r.evaluation.metrics.metric_intervals`: n, t, and per metric half_width / lo / hi, null
when undefined, e.g. n < 2). The pose numbers carry the same `ci95` record (`endo3r.evaluation.pose`: over snippets
for the snippet ATE / RE, over frame pairs for RPE, none for the whole-trajectory ATE); the overall one pools all
sequences' snippets, and for RPE is the interval of the frame-weighted mean of the sequences' RMSEs.

The function-level API takes any `Predictor`, so an oracle or another method is scored by the same code.
"""

from __future__ import annotations

import json
import logging
import math
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path, PurePosixPath
from typing import Protocol

import cv2
import numpy as np
from omegaconf import DictConfig, OmegaConf

from endo3r import paths
from endo3r.backends.rectify import DEPTH_NEAREST, crop_resize
from endo3r.data.schema import DataError, Sequence
from endo3r.evaluation.crops import CropDoesNotFit, InputCrop, input_crop_for
from endo3r.evaluation.labels import checkpoint_label, folder_name, run_folder
from endo3r.evaluation.metrics import DEPTH_METRICS
from endo3r.evaluation.pose import POSE_METRICS, StillGroundTruth, pool_pose_intervals, pose_errors
from endo3r.evaluation.protocols import (
    DepthProtocol,
    FrameAccumulator,
    SequenceDepthResult,
    check_fit,
    combine_sequences,
    evaluate_sequence,
    get_protocol,
    resolve_protocols,
)
from endo3r.evaluation.rectified import (
    FRAME_SOURCES,
    RectifiedSequence,
    locate_rectified,
    mixes_listing,
    open_rectified,
)
from endo3r.export.staging import CARRY, RUN, StagedFolder, check_not_cwd
from endo3r.model.checkpoint import LoadReport
from endo3r.options import ReconstructorOptions, check_network_options, parse_options, run_cli
from endo3r.provenance import provenance
from pipeline import stop
from pipeline.progress import progress_bar
from pipeline.store import first_few

logger = logging.getLogger(__name__)


@dataclass
class SequencePrediction:
    """What a method predicts for one sequence, at its own resolution (H, W)."""

    depth: np.ndarray
    """(T, H, W) z-depth per frame (any scale)."""
    T_wc: np.ndarray
    """(T, 4, 4) camera-to-world per frame (any world frame and scale)."""
    pose_ok: np.ndarray | None = None
    """(T,) bool, False where the method could not estimate the camera; None = all fine."""


@dataclass
class FramePrediction:
    """What a streaming method predicts for one frame."""

    depth: np.ndarray
    """(H, W) z-depth (any scale)."""
    T_wc: np.ndarray
    """(4, 4) camera-to-world (any world frame and scale)."""
    pose_ok: bool | None = None
    """False where the method could not estimate the camera; None = it does not say."""


class Predictor(Protocol):
    """A method under evaluation: fixed output size, one call per sequence (its state starts fresh).

    Optional members, read with `getattr`: `stream(images) -> Iterator[FramePrediction]`, yielding frame k's
    prediction once it is final (used instead of `__call__` when present, so GT at full resolution is dropped
    frame by frame), and `input_fit` (`endo3r.evaluation.protocols.PREDICTION_FITS`; default 'centre_crop': the
    prediction shows the centre of the frame cropped to its aspect, as `crop_resize` does).
    """

    size_hw: tuple[int, int]
    """(H, W) of the predicted depth maps."""

    def __call__(self, images: Iterable[np.ndarray]) -> SequencePrediction:
        """Predict a whole sequence from its RGB uint8 (H0, W0, 3) frames, consumed lazily in order."""
        ...


class ReconstructorPredictor:
    """`Predictor` over `endo3r.reconstruct.Reconstructor` (the online Endo3R loop)."""

    input_fit = "centre_crop"
    """The Reconstructor crops the frame's centre to its aspect, then resizes."""

    def __init__(self, reconstructor):
        self.rec = reconstructor
        self.size_hw = tuple(reconstructor.size_hw)

    def stream(self, images: Iterable[np.ndarray]) -> Iterator[FramePrediction]:
        """Each frame's depth and camera as soon as the online loop has it (one frame behind the input, two with
        `pipeline=true`)."""
        from endo3r.reconstruct import StreamInputError

        try:
            for r in self.rec.stream(images):  # keep only what is scored: a long sequence's pointmaps never pile up
                yield FramePrediction(depth=r.depth, T_wc=r.T_wc, pose_ok=bool(r.pose_ok))
        except StreamInputError as err:  # the sequence's own frames (a 1-frame unit): it fails, the others go on
            raise DataError(str(err)) from err

    def __call__(self, images: Iterable[np.ndarray]) -> SequencePrediction:
        frames = list(self.stream(images))
        return SequencePrediction(
            depth=np.stack([f.depth for f in frames]),
            T_wc=np.stack([f.T_wc for f in frames]),
            pose_ok=np.array([f.pose_ok for f in frames]),
        )


@dataclass
class SequenceEval:
    """Everything measured on one sequence."""

    id: str
    """Sequence id."""
    frames: int
    """Frames fed to the predictor."""
    depth: dict[str, dict] = field(default_factory=dict)
    """Protocol name -> {'frames', 'gt_frames', 'coverage', 'metrics', 'ci95' (t-intervals of the metrics over the
    frames, `endo3r.evaluation.metrics.metric_intervals`), 'scales', ...}; empty without GT depth."""
    pose: dict | None = None
    """Pose metrics (GT units, degrees) and their 'ci95' record (`endo3r.evaluation.pose.PoseErrors.intervals`),
    None without GT `T_wc` on every frame or with < 3 frames, and where `pose_error` or `pose_gt_error` says why."""
    pose_ok_frames: int | None = None
    """Frames whose camera the predictor estimated (None when it does not say)."""
    input_hw: list[int] | None = None
    """(H, W) of the frames fed to the predictor (before its own resize)."""
    pose_error: str | None = None
    """Why pose metrics are missing although GT T_wc exists: the predictor gave a non-finite T_wc (None: it did not)."""
    pose_gt_error: str | None = None
    """Why the GT T_wc cannot score any estimate (a GT camera that never moves has no Sim(3) scale to fit), so the
    pose metrics are missing through no fault of the predictor (None: the GT could score it)."""
    depth_errors: dict[str, str] = field(default_factory=dict)
    """Protocol name -> why it could not score this sequence (its input crop does not fit the frames); the other
    protocols are scored, and the overall numbers of these leave the sequence out."""


@dataclass
class _PendingFrame:
    """GT of one frame fed to the predictor, waiting for its prediction."""

    depth_small: np.ndarray | None
    """GT depth on the prediction's grid (protocols scored there), or None."""
    depth_full: np.ndarray | None
    """GT depth at its own resolution (protocols scored at the GT's), or None."""
    T_wc: np.ndarray | None
    """GT camera-to-world."""


def _stream(
    seq: Sequence,
    crop: InputCrop | None,
    size_hw: tuple[int, int],
    max_frames: int | None,
    sink: dict,
    keep_small: bool,
    keep_full: bool,
    fit: str = "centre_crop",
) -> Iterator[np.ndarray]:
    """Yield the (cropped) left images while queueing only the GT the evaluation needs in `sink['pending']`; the GT
    on the prediction's grid is brought there as the predictor brings its input (`fit`, its `input_fit`)."""
    for k, frame in enumerate(seq.frames()):
        if max_frames is not None and k >= max_frames:
            break
        where = f"{seq.root}: sequence {seq.id!r} frame {frame.index}"
        if frame.image is None:
            raise DataError(f"{where} has no image")
        image, depth = frame.image, frame.depth_gt
        if crop is not None:
            image, depth = crop.apply(image, depth, where)
        sink.setdefault("input_hw", list(image.shape[:2]))
        small = full = None
        if depth is not None:
            depth = np.asarray(depth, dtype=np.float32)
            small = _on_prediction_grid(depth, size_hw, fit) if keep_small else None
            full = np.array(depth) if keep_full else None  # a copy: a view would pin the whole raw frame
        sink["pending"].append(_PendingFrame(small, full, frame.T_wc))
        yield image


def _on_prediction_grid(depth: np.ndarray, size_hw: tuple[int, int], fit: str) -> np.ndarray:
    """GT depth moved onto the prediction's (H, W) grid, nearest by pixel centres: the centre crop to its aspect
    and resize of the Reconstructor's input (`crop_resize`), or a resize of the whole frame (fit 'resize')."""
    if fit == "centre_crop":
        return crop_resize(depth, size_hw, DEPTH_NEAREST)
    if depth.shape[:2] == tuple(size_hw):
        return depth
    return cv2.resize(depth, (size_hw[1], size_hw[0]), interpolation=DEPTH_NEAREST)


def _frame_predictions(predictor: Predictor, images: Iterator[np.ndarray]) -> Iterator[FramePrediction]:
    """The predictor's outputs frame by frame: its `stream` when it has one, else its whole-sequence result."""
    stream = getattr(predictor, "stream", None)
    if callable(stream):
        yield from stream(images)
        return
    pred = predictor(images)
    if pred.depth.shape[0] != pred.T_wc.shape[0]:
        raise ValueError(f"the predictor returned {pred.depth.shape[0]} depth maps but {pred.T_wc.shape[0]} poses")
    for k in range(pred.depth.shape[0]):
        ok = None if pred.pose_ok is None else bool(pred.pose_ok[k])
        yield FramePrediction(depth=pred.depth[k], T_wc=pred.T_wc[k], pose_ok=ok)


@dataclass
class _Run:
    """One predictor pass over a sequence (one input crop) and what it scored."""

    frames: int
    """Frames fed to the predictor."""
    input_hw: list[int] | None
    """(H, W) of the frames it was fed (after the crop)."""
    T_wc: np.ndarray
    """(T, 4, 4) predicted camera-to-world."""
    T_wc_gt: list
    """GT camera-to-world per frame (None where unknown)."""
    pose_ok: list
    """Per frame: whether the predictor estimated the camera (None: it does not say)."""
    depth: dict[str, SequenceDepthResult]
    """Protocol name -> its result on this run."""
    has_gt_depth: bool
    """Some frame had GT depth."""


def _run_predictor(
    seq: Sequence, predictor: Predictor, protos: list[DepthProtocol], crop: InputCrop | None, max_frames: int | None
) -> _Run:
    """Feed one sequence (cropped by `crop`) to the predictor and score `protos` on it."""
    size_hw = tuple(predictor.size_hw)
    fit = getattr(predictor, "input_fit", "centre_crop")
    check_fit(fit, "the predictor's input_fit")
    on_pred = [p for p in protos if p.score_at == "prediction"]
    accs = {p.name: FrameAccumulator(p, fit) for p in protos if p not in on_pred}
    sink: dict = {"pending": deque()}
    images = _stream(seq, crop, size_hw, max_frames, sink, keep_small=bool(on_pred), keep_full=bool(accs), fit=fit)
    preds, gts, T_wc, T_gt, ok = [], [], [], [], []
    has_gt = False
    fed = 0
    for fp in _frame_predictions(predictor, images):
        if not sink["pending"]:
            raise ValueError(f"sequence {seq.id!r}: the predictor returned more predictions than the frames it was fed")
        gt = sink["pending"].popleft()
        fed += 1
        if gt.depth_full is not None or gt.depth_small is not None:
            has_gt = True
        if gt.depth_full is not None:
            for acc in accs.values():
                acc.add(fp.depth, gt.depth_full)
        if gt.depth_small is not None:
            preds.append(fp.depth)
            gts.append(gt.depth_small)
        T_wc.append(np.asarray(fp.T_wc))
        T_gt.append(gt.T_wc)
        ok.append(fp.pose_ok)
    if sink["pending"]:
        raise ValueError(
            f"sequence {seq.id!r}: the predictor returned {fed} predictions for {fed + len(sink['pending'])} frames"
        )
    depth = {name: acc.result() for name, acc in accs.items()}
    if preds:
        depth.update({p.name: evaluate_sequence(preds, gts, p) for p in on_pred})
    return _Run(
        frames=fed,
        input_hw=sink.get("input_hw"),
        T_wc=np.stack(T_wc) if T_wc else np.zeros((0, 4, 4)),
        T_wc_gt=T_gt,
        pose_ok=ok,
        depth=depth,
        has_gt_depth=has_gt,
    )


def _input_crop(proto: DepthProtocol, seq: Sequence) -> tuple[InputCrop | None, str | None]:
    """The crop a protocol applies to a sequence, and why a crop the protocol names was not applied (or None)."""
    if proto.input_crop == "none":
        return None, None
    crop = input_crop_for(proto.input_crop, seq.dataset, seq.id)
    if crop is not None and isinstance(seq, RectifiedSequence):
        # the boxes are pixels of the raw release; the rectify stage resampled these frames to the working grid
        note = (
            f"{proto.input_crop} crop of {seq.dataset} not applied: it is defined on the raw release's frames and "
            "these are the rectify stage's (evaluate frame_source=raw to reproduce it)"
        )
        logger.warning("sequence %s, protocol %s: %s", seq.id, proto.name, note)
        return None, note
    return crop, None


def cap_adapter(seq: Sequence, adapter: str | None) -> str | None:
    """The adapter id whose per-dataset depth caps (`DATASET_MAX_DEPTH_MM`) apply to a sequence.

    An adapter's own sequence carries its adapter id in `Sequence.dataset`, the key its input crop is looked up by,
    so the cap uses it too; the rectify stage's frames carry the dataset config's name there (`c3vd_test`), so for
    them the caller's `adapter` (the config's `source.adapter`) decides, falling back to `Sequence.dataset`.
    """
    if isinstance(seq, RectifiedSequence):
        return adapter if adapter is not None else seq.dataset
    return seq.dataset


def _dataset_yaml_path(dataset: str, configs_dir: Path | None = None) -> Path:
    """Where `dataset`'s config lies: `<configs_dir>/datasets/<dataset>.yaml` (None: the default configs folder)."""
    from endo3r.data.check import dataset_yaml_path

    return dataset_yaml_path(dataset, paths.resolve_configs_dir(configs_dir))


def read_dataset_yaml(dataset: str, configs_dir: Path | None = None) -> DictConfig:
    """`configs/datasets/<dataset>.yaml`, read (callers pass it on rather than reading it again).

    Raises:
        ValueError: no such yaml, with the closest dataset id and the ones there are.
    """
    from endo3r.data.check import read_dataset_yaml as read

    return read(dataset, paths.resolve_configs_dir(configs_dir))


def dataset_adapter(dataset: str, configs_dir: Path | None = None, dataset_cfg: DictConfig | None = None) -> str:
    """`source.adapter` of `configs/datasets/<dataset>.yaml` (the dataset config's name when the yaml has none).

    Args:
        dataset: dataset id.
        configs_dir: the configs folder (None: the default one); not read when `dataset_cfg` is given.
        dataset_cfg: the yaml, already read (`read_dataset_yaml`).
    """
    if dataset_cfg is None:
        path = _dataset_yaml_path(dataset, configs_dir)
        if not path.is_file():
            return dataset
        dataset_cfg = OmegaConf.load(path)
    source = dataset_cfg.get("source", None)
    adapter = source.get("adapter", None) if source is not None else None
    return str(adapter) if adapter else dataset


def evaluate_sequence_prediction(
    seq: Sequence,
    predictor: Predictor,
    protocols: list[str],
    max_frames: int | None = None,
    dataset: str | None = None,
    protocol_params: Mapping | None = None,
    snippet_length: int = 5,
) -> tuple[SequenceEval, dict[str, SequenceDepthResult]]:
    """Run `predictor` over one sequence and score it (once per distinct input crop the protocols need).

    Args:
        dataset: adapter id of the data (`source.adapter`): the depth caps of rectified frames (see `cap_adapter`;
            an adapter's own sequences use their `Sequence.dataset`).

    Returns:
        (the sequence's summary, protocol -> its full depth result for frame-weighted combination).
    """
    protos = [get_protocol(name, cap_adapter(seq, dataset), protocol_params) for name in protocols]
    groups: dict[InputCrop | None, list[DepthProtocol]] = {}
    notes: dict[str, str] = {}
    for proto in protos:
        crop, note = _input_crop(proto, seq)
        groups.setdefault(crop, []).append(proto)
        if note:
            notes[proto.name] = note
    if not groups:
        groups[None] = []
    # the uncropped run first: its cameras are the ones the pose metrics score
    order = sorted(groups, key=lambda c: c is not None)
    runs = {}
    crop_errors: dict[str, str] = {}
    for crop in order:
        if crop is not None:
            logger.info("sequence %s: predicting on frames cropped to %s", seq.id, crop.describe())
        try:
            runs[crop] = _run_predictor(seq, predictor, groups[crop], crop, max_frames)
        except CropDoesNotFit as err:  # another DataError of a cropped run (a frame with no image) fails the sequence
            names = [p.name for p in groups[crop]]
            why = f"protocol(s) {names} not scored: the {groups[crop][0].input_crop} input crop does not fit ({err})"
            # frames that do not fit one protocol's crop (e.g. a resized copy of the release) cost that protocol only
            logger.error("sequence %s: %s", seq.id, why)
            crop_errors.update(dict.fromkeys(names, why))
    if not runs:  # no other run to score or to take the cameras from: the sequence fails
        raise DataError("; ".join(sorted(set(crop_errors.values()))))
    order = [c for c in order if c in runs]
    main_run = runs[order[0]]
    n = main_run.frames
    out = SequenceEval(id=seq.id, frames=n, input_hw=main_run.input_hw, depth_errors=crop_errors)
    if all(v is not None for v in main_run.pose_ok):
        out.pose_ok_frames = int(sum(main_run.pose_ok))
    depth_results: dict[str, SequenceDepthResult] = {}
    if any(r.has_gt_depth for r in runs.values()):
        for crop in order:
            run = runs[crop]
            for proto in groups[crop]:
                res = run.depth[proto.name]
                depth_results[proto.name] = res
                out.depth[proto.name] = {
                    "frames": res.frames,
                    "gt_frames": res.gt_frames,
                    "coverage": res.coverage,
                    "metrics": res.metrics,
                    "ci95": res.intervals(),
                    "scales": res.scales,
                    "score_at": proto.score_at,
                    "input_crop": None if crop is None else crop.describe(),
                    "input_hw": run.input_hw,
                    **({"input_crop_note": notes[proto.name]} if proto.name in notes else {}),
                }
    else:
        logger.warning("sequence %s: no ground-truth depth; depth metrics skipped", seq.id)
    T_gt = main_run.T_wc_gt
    has_gt_pose = n >= 3 and all(T is not None for T in T_gt)
    finite = np.isfinite(np.asarray(main_run.T_wc, dtype=np.float64)).reshape(n, -1).all(axis=1) if n else []
    bad_pose = np.flatnonzero(~np.asarray(finite, dtype=bool))
    if has_gt_pose and len(bad_pose):
        # A method that lost its camera failed on this sequence: recorded (and daggered in the report) rather than
        # stopping the run or silently leaving the sequence out of the pose numbers.
        out.pose_error = f"non-finite predicted T_wc at {len(bad_pose)} frame(s): {bad_pose[:20].tolist()}"
        logger.error("sequence %s: %s; pose metrics skipped", seq.id, out.pose_error)
    elif has_gt_pose:
        try:
            errors = pose_errors(main_run.T_wc, np.stack(T_gt), track_length=snippet_length)
        except StillGroundTruth as err:
            # The GT's own failure (no Sim(3) scale to score against), kept apart from a camera the method lost;
            # any other ValueError (a snippet length, a shape) is a mistake of the call and goes up as one.
            out.pose_gt_error = str(err)
            logger.error("sequence %s: %s; pose metrics skipped", seq.id, out.pose_gt_error)
        else:
            out.pose = {**asdict(errors.metrics()), "ci95": errors.intervals()}
    else:
        logger.warning("sequence %s: no ground-truth T_wc on every frame (or < 3 frames); pose metrics skipped", seq.id)
    return out, depth_results


def evaluate_sequences(
    sequences: list[Sequence],
    predictor: Predictor,
    protocols: list[str] | str = "released",
    max_frames: int | None = None,
    dataset: str | None = None,
    protocol_params: Mapping | None = None,
    snippet_length: int = 5,
    strict: bool = False,
) -> dict:
    """Score a predictor on a list of sequences.

    A sequence whose raw data is broken (`DataError`: a missing or unreadable frame, a malformed file) is recorded
    under 'failed' with its error and the others are still scored, so one bad file among 22 does not cost the
    other 21; the overall numbers then cover fewer sequences, which the summary and `endo3r.evaluation.report`
    say. `strict` re-raises instead.

    Args:
        sequences: adapter sequences (`endo3r.data.open_dataset`).
        predictor: the method (see `Predictor`).
        protocols: depth protocol name(s) of `endo3r.evaluation.protocols.PROTOCOLS`, or 'all'.
        max_frames: frames per sequence (from the start); None = all.
        dataset: adapter id of the data (`source.adapter` of the dataset yaml, not the yaml's name): selects the
            depth caps of rectified frames; an adapter's own sequences use their `Sequence.dataset` (`cap_adapter`).
        protocol_params: DepthProtocol field overrides applied to every protocol.
        snippet_length: frames per snippet of the snippet ATE.
        strict: stop at the first broken sequence.

    Returns:
        {'overall': {'depth': {protocol: metrics + frames}, 'pose': frame-weighted mean pose metrics + frames,
            sequences and 'ci95' (t-intervals over every sequence's snippets / pairs pooled)},
         'sequences': {id: SequenceEval as a dict}, 'failed': {id: error message},
         'pose_failed': {id: why its poses could not be scored (non-finite predicted T_wc)},
         'pose_gt_failed': {id: why its GT poses cannot score any estimate (a GT camera that never moves)},
         'depth_failed': {id: {protocol: why that protocol could not score it (its input crop does not fit)}}}.

    Raises:
        DataError: every sequence failed (or the first that failed, with `strict`); none had ground truth to score
            (no depth frame scored and no sequence with GT poses: a summary of empty columns). Sequences with GT
            poses but a non-finite predicted camera are a result, not this error: they are under 'pose_failed'
            (and sequences whose GT poses cannot score any estimate under 'pose_gt_failed').
        ValueError: from `pose_errors` other than its still-GT one (e.g. snippet_length < 2).
    """
    names = resolve_protocols(protocols, protocol_params)  # before any work: a misspelt name or field
    per_seq: dict[str, SequenceEval] = {}
    depth_by_proto: dict[str, list[SequenceDepthResult]] = {n: [] for n in names}
    failed: dict[str, str] = {}
    for seq in progress_bar(sequences, desc="evaluate", unit="seq"):
        try:
            res, depth = evaluate_sequence_prediction(
                seq, predictor, names, max_frames, dataset, protocol_params, snippet_length
            )
        except DataError as err:
            if strict:
                raise
            logger.error("sequence %s: %s; skipped (strict=true stops here instead)", seq.id, err)
            failed[seq.id] = str(err)
            continue
        per_seq[seq.id] = res
        for name, d in depth.items():
            depth_by_proto[name].append(d)
    if not per_seq:
        raise DataError(f"every sequence failed: {failed}")
    overall_pose = None
    posed = [s for s in per_seq.values() if s.pose is not None]
    if posed:
        total = sum(s.pose["frames"] for s in posed)
        overall_pose = {k: sum(s.pose["frames"] * s.pose[k] for s in posed) / total for k in POSE_METRICS}
        overall_pose.update(frames=total, sequences=len(posed))
        weights = [s.pose["frames"] for s in posed]  # the printed overall's weights
        overall_pose["ci95"] = pool_pose_intervals([s.pose["ci95"] for s in posed], overall_pose, weights=weights)
    overall_depth = {n: combine_sequences(r) for n, r in depth_by_proto.items()}
    pose_failed = {sid: s.pose_error for sid, s in per_seq.items() if s.pose_error}
    pose_gt_failed = {sid: s.pose_gt_error for sid, s in per_seq.items() if s.pose_gt_error}
    if overall_pose is None and (pose_failed or pose_gt_failed):
        # GT poses were there and none could be scored (the method lost a camera on each, or the GT cannot score
        # any estimate): that is the result, so the summary is written
        why = [_lost_cameras(len(pose_failed))] if pose_failed else []
        why += [_gt_cannot_score(len(pose_gt_failed))] if pose_gt_failed else []
        logger.warning("%s; the overall numbers have no pose metrics", "; ".join(why))
    elif overall_pose is None and not any(d["frames"] for d in overall_depth.values()):
        _nothing_scored(per_seq, failed)
    return {
        "overall": {"depth": overall_depth, "pose": overall_pose},
        "sequences": {sid: asdict(s) for sid, s in per_seq.items()},
        "failed": failed,
        "pose_failed": pose_failed,
        "pose_gt_failed": pose_gt_failed,
        "depth_failed": {sid: dict(s.depth_errors) for sid, s in per_seq.items() if s.depth_errors},
    }


def _lost_cameras(count: int) -> str:
    """What a run says of the `count` sequences under 'pose_failed': one non-finite predicted T_wc is enough (a
    trajectory with a hole cannot be aligned as a whole), so it does not say every camera failed."""
    return f"{count} sequence(s) had GT poses but a non-finite predicted camera on some frame(s)"


def _gt_cannot_score(count: int) -> str:
    """What a run says of the `count` sequences under 'pose_gt_failed': their GT poses, not the method, failed."""
    return f"{count} sequence(s) have GT poses that cannot score any estimate (no pose metrics)"


def _nothing_scored(per_seq: dict[str, SequenceEval], failed: dict[str, str]) -> None:
    """DataError for a run with no depth frame and no pose scored: its summary would be a row of empty columns that
    reads as a result (a release without its depth folders, a dataset with no GT at all)."""
    with_depth = [sid for sid, s in per_seq.items() if s.depth]
    empty = f"; {len(with_depth)} had depth maps without a valid pixel ({first_few(with_depth)})" if with_depth else ""
    lost = f"; {len(failed)} more failed ({first_few(sorted(failed))})" if failed else ""
    raise DataError(
        f"nothing was scored: none of the {len(per_seq)} sequence(s) read has ground-truth depth or ground-truth "
        f"poses on every frame{empty}{lost}; the warnings above say what each lacks (a depth folder the adapter did "
        "not find, say: see its depth option, e.g. source_options.depth_dir)"
    )


FPS_WARMUP = 2
"""Frames that start an FPS stream untimed (allocation, autotuning); `fps_frames` must exceed it."""


def measure_fps(reconstructor, images: list[np.ndarray], warmup: int = FPS_WARMUP) -> dict[str, float]:
    """Frames per second of `Reconstructor.step` (network, cameras and memory check) on a stream of frames.

    The first `warmup` frames start the stream but are not timed (allocation, autotuning); the memory is reset
    before and after.

    Returns:
        {'fps', 'ms_per_frame', 'network_ms', 'cameras_ms', 'memory_observe_ms', 'frames'}; means over timed frames.
    """
    if len(images) <= warmup:
        raise ValueError(f"measure_fps: need more than warmup={warmup} frames, got {len(images)}")
    reconstructor.reset()
    parts = {"network": 0.0, "cameras": 0.0, "memory_observe": 0.0}
    elapsed = 0.0
    for k, image in enumerate(progress_bar(images, desc="fps", unit="frame")):
        t0 = reconstructor._clock()
        reconstructor.step(image)
        dt = reconstructor._clock() - t0
        if k >= warmup:
            elapsed += dt
            for key in parts:
                parts[key] += reconstructor.timings.get(key, 0.0)
    reconstructor.reset()
    timed = len(images) - warmup
    out = {"fps": timed / elapsed if elapsed > 0 else float("inf"), "ms_per_frame": 1e3 * elapsed / timed}
    out.update({f"{key}_ms": 1e3 * v / timed for key, v in parts.items()})
    out["frames"] = timed
    return out


def fps_images(seqs: list, failed: dict, count: int) -> list[np.ndarray] | None:
    """Up to `count` frames of the first scored sequence (not in `failed`) that has more than `FPS_WARMUP`
    frames to time within them; None when no sequence has.

    Raises:
        DataError: a frame without an image, or of another size than the first (frames past the scored
            `max_frames` were never checked by the scoring), naming the sequence and frame.
    """
    for seq in seqs:
        if seq.id in failed:  # a broken sequence would raise here, after the scoring
            continue
        images = []
        for _, frame in zip(range(count), seq.frames()):
            where = f"{seq.root}: sequence {seq.id!r} frame {frame.index}"
            if frame.image is None:
                raise DataError(f"{where} has no image to time")
            if images and frame.image.shape != images[0].shape:
                raise DataError(f"{where}: image is {frame.image.shape}, the sequence's first {images[0].shape}")
            images.append(frame.image)
        if len(images) > FPS_WARMUP:
            return images
    return None


def fps_with_without_flow(make_reconstructor: Callable[[str | None], object], images: list[np.ndarray], flow: str):
    """FPS of the online loop with the flow network of the memory check and without it.

    Args:
        make_reconstructor: flow backend name (or None) -> a fresh `Reconstructor`.
        images: frames to stream.
        flow: the flow backend of the 'with' run ('dis', 'raft', ...).

    Returns:
        {'with_flow': measure_fps(...), 'without_flow': measure_fps(...), 'flow': flow}.
    """
    return {
        "flow": flow,
        "with_flow": measure_fps(make_reconstructor(flow), images),
        "without_flow": measure_fps(make_reconstructor(None), images),
    }


@dataclass
class EvalConfig(ReconstructorOptions):
    """Command-line options of `python -m endo3r.evaluation.evaluate` (key=value)."""

    dataset: str = "???"
    """Dataset id: configs/datasets/<id>.yaml."""
    protocol: str = "released"
    """Depth protocol: released, per_frame_median, scale_shift_disparity, or all."""
    protocol_params: dict = field(default_factory=dict)
    """DepthProtocol field overrides (e.g. {cap_unit_mm: 1.0}, {max_depth: 100})."""
    max_frames: int | None = None
    """Frames per sequence (from the start); null = all."""
    sequences: list[str] = field(default_factory=list)
    """Only these sequence ids; empty = all."""
    frame_source: str | None = None
    """Frames scored: rectified (the prepared `rectify` output) or raw (the adapter's); null = rectified when a
    mix prepares the dataset with the rectify stage (the frames the network trains on), else raw."""
    mix: str | None = None
    """frame_source=rectified: prepare mix whose composition keys the cache; null = the ckpt's training run's mix (when
    it lists the dataset), else the mixes listing the dataset."""
    cache_root: str | None = None
    """frame_source=rectified: the cache folder `make prepare-data` wrote; null = the ckpt's training run's cache_root,
    else configs/prepare.yaml's cache_root."""
    prepare_overrides: list[str] = field(default_factory=list)
    """frame_source=rectified: the `key=value` overrides `make prepare-data` was given (so the cache keys match);
    empty = the ckpt's training run's data.prepare_overrides (ckpt=<run_dir>/checkpoints/*.ckpt beside config.yaml)."""
    root: str | None = None
    """Raw dataset root; null = source.root of the dataset yaml (frame_source=rectified: it enters the cache key)."""
    configs_dir: str = ""
    """The configs folder (datasets, mixes, prepare.yaml); "" = the ckpt's training run's, else the default one
    (`endo3r.paths.configs_dir()`: $ENDO3R_CONFIGS, a checkout's configs/, or the installed copy)."""
    source_options: dict = field(default_factory=dict)
    """frame_source=raw: adapter Options over the dataset yaml's `source.options` (another release's folder names, e.g.
    `{left_dir: cropped01, depth_dir: depth_cropped01}` for Hamlyn; the adapter's Options list the keys). Refused with
    rectified frames, as mix, cache_root and prepare_overrides are with raw ones: the other source would ignore them."""
    snippet_length: int = 5
    """Frames per snippet of the snippet ATE."""
    strict: bool = False
    """Stop at the first sequence whose raw data is broken (default: record it under `failed` and go on)."""
    fps_frames: int = 0
    """Measure FPS with and without flow on this many frames (more than 2: two are warm-up) of the first scored
    sequence long enough; 0 = skip."""
    out: str | None = None
    """Output folder (a previous evaluation there is replaced whole); null = outputs/eval/<dataset>_<label>, the label
    (below) or else the checkpoint's run or file name (`random-init` for random weights). Checked before the model
    loads: not a file, the working folder or above it, and its folder writable (the run is staged beside it)."""
    label: str | None = None
    """Method name of this run in results tables (endo3r.evaluation.report); null = the checkpoint's file name."""


def resolve_frame_source(
    dataset: str, frame_source: str | None, configs_dir: Path | None = None, dataset_cfg: DictConfig | None = None
) -> str:
    """The frame source to score: `frame_source` itself, or its default for the dataset (see `EvalConfig.frame_source`).

    `dataset_cfg` is the dataset's yaml when the caller has read it already (`read_dataset_yaml`).

    Raises:
        ValueError: an unknown frame source; an unknown dataset id.
    """
    if frame_source is not None:
        if frame_source not in FRAME_SOURCES:
            raise ValueError(f"config key frame_source={frame_source!r}: expected one of {list(FRAME_SOURCES)}")
        return frame_source
    configs_dir = paths.resolve_configs_dir(configs_dir)
    if dataset_cfg is None:
        dataset_cfg = read_dataset_yaml(dataset, configs_dir)
    stages = dataset_cfg.get("stages") or []
    # Only a dataset that `make prepare-data` prepares (listed by a mix) can have the rectified frames training saw.
    return "rectified" if "rectify" in stages and mixes_listing(dataset, Path(configs_dir)) else "raw"


def training_run_config(ckpt: str | Path | None) -> tuple[Path, dict] | None:
    """The saved training config of the run a checkpoint belongs to, if it lies in a run folder.

    A run folder is `run_dir/` with `run_dir/config.yaml` (`paths.RUN_CONFIG`) and its checkpoints where
    `endo3r.evaluation.labels.run_folder` finds them: `run_dir/checkpoints/<file>.ckpt` and Lightning's SLURM
    `run_dir/hpc_ckpt_<n>.ckpt` (the layout of `endo3r.training.train`, `runs/<mix>/<exp>/` by default).

    Returns:
        (path of config.yaml, its contents resolved), or None for a checkpoint outside a run folder.

    Raises:
        ValueError: a config.yaml that is not a YAML mapping.
    """
    if not ckpt:
        return None
    run = run_folder(Path(ckpt).expanduser())  # `~` as read_checkpoint reads it: no shell expands a key=value's
    path = None if run is None else Path(run) / paths.RUN_CONFIG
    if path is None or not path.is_file():
        return None
    try:
        data = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    except Exception as err:  # yaml and interpolation errors come in several types
        raise ValueError(f"{path}: cannot read the training run's config ({err})") from err
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping (a training run's config), got {type(data).__name__}")
    return path, data


def apply_run_defaults(cfg: EvalConfig, configs_dir: Path | None = None) -> tuple[EvalConfig, dict]:
    """Fill the options the user left unset from the checkpoint's training run folder.

    For a `ckpt` inside a run folder (`training_run_config`), `configs_dir` (when unset) is taken from the run's
    config.yaml first: the dataset id names a yaml of the configs folder the run used, and the default frame source
    is decided from it. A run trained on shards prepared with `data.prepare_overrides` (a raw root, a working size
    ...) has its `rectify` output under the key those overrides give, so for `frame_source=rectified` the
    evaluation must recompute the same key: `prepare_overrides` (when empty), `cache_root` and `mix` (when unset
    and the run's mix lists the dataset) are taken too. A log line says what was taken.

    Args:
        configs_dir: the configs folder when neither the user nor the run names one (None: the default one).

    Returns:
        (the config to use, {'config': path, 'keys': {key: value taken}}; {} when nothing was taken).

    Raises:
        ValueError: a run config.yaml whose keys have the wrong types (naming the file and key).
    """
    return _run_defaults(cfg, configs_dir)[:2]


def _run_defaults(cfg: EvalConfig, configs_dir: Path | None = None) -> tuple[EvalConfig, dict, DictConfig | None]:
    """`apply_run_defaults`, plus the dataset yaml it read from the configs folder it settled on (None: not read),
    so that `main` reads it once."""
    found = training_run_config(cfg.ckpt)
    if found is None:
        return cfg, {}, None
    path, run = found
    data = run.get("data") if isinstance(run.get("data"), dict) else {}
    overrides = data.get("prepare_overrides") or []
    if not isinstance(overrides, list) or not all(isinstance(o, str) for o in overrides):
        raise ValueError(f"{path}: data.prepare_overrides must be a list of key=value strings, got {overrides!r}")
    for key in ("cache_root", "configs_dir", "mix"):
        if run.get(key) is not None and not isinstance(run[key], str):
            raise ValueError(f"{path}: {key} must be a string, got {run[key]!r}")
    taken: dict = {}
    if not cfg.configs_dir and run.get("configs_dir"):
        taken["configs_dir"] = run["configs_dir"]
    run_configs = paths.resolve_configs_dir(taken.get("configs_dir") or cfg.configs_dir or configs_dir)
    dataset_cfg = read_dataset_yaml(cfg.dataset, run_configs) if cfg.frame_source is None else None
    if resolve_frame_source(cfg.dataset, cfg.frame_source, run_configs, dataset_cfg) == "rectified":
        if cfg.root is not None:  # the user's raw root wins over the one the run was prepared from
            overrides = [o for o in overrides if not o.startswith(f"datasets.{cfg.dataset}.source.root=")]
        if not cfg.prepare_overrides and overrides:
            taken["prepare_overrides"] = list(overrides)
        if cfg.cache_root is None and run.get("cache_root"):
            taken["cache_root"] = run["cache_root"]
        if cfg.mix is None and run.get("mix") and run["mix"] in mixes_listing(cfg.dataset, run_configs):
            taken["mix"] = run["mix"]
    if not taken:
        return cfg, {}, dataset_cfg
    logger.info(
        "%s lies in a training run folder: taking %s from %s (pass them to override)",
        cfg.ckpt,
        ", ".join(f"{k}={v}" for k, v in taken.items()),
        path,
    )
    return replace(cfg, **taken), {"config": str(path), "keys": taken}, dataset_cfg


def open_eval_sequences(
    cfg: EvalConfig, configs_dir: Path | None = None, dataset_cfg: DictConfig | None = None
) -> tuple[list[Sequence], dict]:
    """The sequences `cfg` asks to score and a record of which frames they are (for summary.json).

    `dataset_cfg` is the dataset's yaml when the caller has read it already (`read_dataset_yaml`); else it is read
    here when the frame source needs it.

    Raises:
        ValueError: config problems (see `resolve_frame_source`, `open_eval_dataset`, `locate_rectified`).
        FileNotFoundError: frame_source=rectified without a finished rectify output; the message holds the command.
    """
    configs_dir = paths.resolve_configs_dir(configs_dir)
    if dataset_cfg is None and cfg.frame_source in (None, "raw"):  # what the default and the raw frames read
        dataset_cfg = read_dataset_yaml(cfg.dataset, configs_dir)
    source = resolve_frame_source(cfg.dataset, cfg.frame_source, configs_dir, dataset_cfg)
    _check_source_options(cfg, source)
    if source == "raw":
        seqs = open_eval_dataset(
            cfg.dataset, cfg.root, cfg.sequences, cfg.source_options, configs_dir, dataset_cfg=dataset_cfg
        )
        root = cfg.root if cfg.root is not None else dataset_cfg.source.root
        return seqs, {"source": "raw", "dataset": cfg.dataset, "root": str(root)}
    cache = locate_rectified(cfg.dataset, configs_dir, cfg.mix, cfg.cache_root, cfg.root, cfg.prepare_overrides)
    return open_rectified(cache, cfg.sequences), cache.describe()


def _check_source_options(cfg: EvalConfig, source: str) -> None:
    """ValueError for options of the other frame source: each would be ignored, and the run would score frames
    other than those the user asked for without a word."""
    if source == "raw":
        given = [f"{k}={getattr(cfg, k)}" for k in ("mix", "cache_root") if getattr(cfg, k) is not None]
        given += [f"prepare_overrides={cfg.prepare_overrides}"] if cfg.prepare_overrides else []
        if given:
            why = "frame_source=raw"
            if cfg.frame_source is None:
                why = f"the default for {cfg.dataset}, which no mix prepares with the rectify stage"
            raise ValueError(
                f"endo3r.evaluation.evaluate: {', '.join(given)}: only for frame_source=rectified (they pick the "
                f"prepared cache), but these frames are raw ({why}); drop them, or pass frame_source=rectified"
            )
    elif cfg.source_options:
        raise ValueError(
            f"endo3r.evaluation.evaluate: source_options={cfg.source_options}: only for frame_source=raw (the "
            "adapter's frames); the rectified frames are those the prepare read with the dataset yaml's "
            "source.options (another prepare of them: prepare_overrides=[...]); pass frame_source=raw to use them"
        )


def open_eval_dataset(
    dataset: str,
    root: str | None = None,
    only: list[str] | None = None,
    options: Mapping | None = None,
    configs_dir: Path | None = None,
    exclude: list[str] | None = None,
    dataset_cfg: DictConfig | None = None,
) -> list[Sequence]:
    """The sequences of `configs/datasets/<dataset>.yaml`, opened with its adapter (`options` override the yaml's
    `source.options`, e.g. another release's folder names); `dataset_cfg` is that yaml when the caller has read it
    already (`read_dataset_yaml`).

    The yaml's `exclude:` ids (broken sequences `make prepare-data` leaves out; `exclude` given: these instead, e.g.
    a composed prepare config's, command-line overrides included) are left out here too, unless `only` names one
    explicitly; the rectified frames (`locate_rectified`) leave them out through the prepare plan.

    Raises:
        ValueError: unknown dataset id or a yaml without source.adapter / source.root; an unknown sequence id; an
            `exclude:` id the adapter does not list, or one excluding every sequence.
    """
    from endo3r.data import open_dataset
    from pipeline.plan import apply_exclude

    path = _dataset_yaml_path(dataset, configs_dir)  # for the messages
    cfg = dataset_cfg if dataset_cfg is not None else read_dataset_yaml(dataset, configs_dir)
    try:
        adapter = cfg.source.adapter
        given_root = root is not None
        root = root if given_root else cfg.source.root
        options = {**OmegaConf.to_container(cfg.source.get("options", None) or OmegaConf.create({})), **(options or {})}
    except Exception as err:
        raise ValueError(f"{path}: expected source.adapter and source.root ({err})") from err
    where = f"key 'exclude' of {path}"
    if exclude is None:
        exclude = OmegaConf.to_container(cfg).get("exclude") or []
        if not isinstance(exclude, list):
            raise ValueError(f"{path}: exclude: expected a list of sequence ids, e.g. [a, b]; got {exclude!r}")
    else:
        where = f"datasets.{dataset}.exclude (the composed prepare config)"
    exclude = sorted({str(u) for u in exclude})
    if not Path(root).is_dir() and given_root:
        what = "not a folder" if Path(root).exists() else "no such folder"
        raise DataError(f"root={root}: {what} (expected the raw folder of dataset {dataset}; {path} names its adapter)")
    if not Path(root).is_dir():  # the adapter would only say "missing root folder"
        what = "is a file, expected a folder" if Path(root).exists() else "does not exist"
        raise DataError(
            f"{root}: the raw folder of dataset {dataset} {what} (ENDO3R_RAW {paths.raw_env()}); pass "
            f"root=<folder>, or put the dataset there (the layout: {path} names the adapter)"
        )
    seqs = open_dataset(adapter, Path(root), options)
    if exclude:
        kept = set(apply_exclude([s.id for s in seqs], exclude, dataset, where))
    if only:
        by_id = {s.id: s for s in seqs}
        missing = sorted(set(only) - set(by_id))
        if missing:
            raise ValueError(f"sequences={missing} not in dataset {dataset!r}; available: {sorted(by_id)}")
        asked = [s for s in only if exclude and s not in kept]
        if asked:
            logger.warning("sequences=%s: scored although %s excludes them (asked for by name)", asked, path)
        seqs = [by_id[s] for s in only]
    elif exclude:
        logger.info("dataset %s: %d sequence(s) left out (exclude: %s)", dataset, len(exclude), ", ".join(exclude))
        seqs = [s for s in seqs if s.id in kept]
    if not seqs:
        raise DataError(f"{root}: dataset {dataset!r} has no sequences")
    return seqs


def _clean(obj):
    """JSON-safe copy: NaN / inf become null (strict JSON has neither), numpy scalars become Python numbers."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _fmt(v) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.4f}"


def _fmt_ci(depth: dict, metric: str) -> str:
    """'mean ± half-width of its t-interval' (just the mean when the interval is undefined or not recorded)."""
    text = _fmt(depth["metrics"][metric] if "metrics" in depth else depth[metric])
    ci = ((depth.get("ci95") or {}).get("metrics") or {}).get(metric)
    return text if ci is None or text == "-" else f"{text} ± {ci['half_width']:.4f}"


def markdown_table(report: dict) -> str:
    """Depth and pose tables (per sequence and overall) of an `evaluate_sequences` report.

    A side with nothing to show (no sequence with GT depth; no pose scored) is one line saying why instead of a
    table: a heading over an empty table reads as a result that went missing."""
    lines = []
    ev = report.get("evaluated_frames")
    if ev is not None:  # a result must say which frames it scored
        where = ev.get("cache_folder") or ev.get("root")
        lines += [f"Frames: {ev['source']} ({where})", ""]
    return "\n".join(lines + _depth_tables(report) + _pose_table(report)) + "\n"


def _depth_tables(report: dict) -> list[str]:
    """`markdown_table`'s depth part: a table per protocol, or the line saying there is no GT depth."""
    if not any(s["depth"] for s in report["sequences"].values()):
        return ["Depth: not scored, no sequence has ground-truth depth.", ""]
    lines = []
    for proto, overall in report["overall"]["depth"].items():
        lines += [
            f"### Depth, protocol `{proto}`",
            "",
            "| sequence | frames | " + " | ".join(DEPTH_METRICS) + " |",
            "|---|---|" + "---|" * len(DEPTH_METRICS),
        ]
        for sid, s in report["sequences"].items():
            d = s["depth"].get(proto)
            if d is not None:
                lines.append(f"| {sid} | {d['frames']} | " + " | ".join(_fmt_ci(d, m) for m in DEPTH_METRICS) + " |")
        lines.append(
            f"| **all (frame-weighted)** | {overall['frames']} | "
            + " | ".join(_fmt_ci(overall, m) for m in DEPTH_METRICS)
            + " |"
        )
        lines.append("")
    for sid, errors in (report.get("depth_failed") or {}).items():
        lines += [f"Not scored on {sid}: " + "; ".join(sorted(set(errors.values()))), ""]
    lines += ["± : half-width of the 95% Student-t interval of the mean over the row's frames (EndoDAC's).", ""]
    return lines


def _pose_table(report: dict) -> list[str]:
    """`markdown_table`'s pose part: the table, or the line saying why no sequence has pose metrics."""
    p = report["overall"]["pose"]
    if p is None:
        lost, gt_lost = report.get("pose_failed") or {}, report.get("pose_gt_failed") or {}
        why = [f"{_lost_cameras(len(lost))} (summary.json: pose_failed)"] if lost else []
        why += [f"{_gt_cannot_score(len(gt_lost))} (summary.json: pose_gt_failed)"] if gt_lost else []
        if why:
            return [f"Pose: not scored, {'; '.join(why)}."]
        return ["Pose: not scored, no sequence has ground-truth poses on every frame (and 3 frames or more)."]
    lines = [
        "### Pose (Sim(3)-aligned; GT length units, degrees)",
        "",
        "| sequence | frames | " + " | ".join(POSE_METRICS) + " |",
        "|---|---|" + "---|" * len(POSE_METRICS),
    ]
    for sid, s in report["sequences"].items():
        if s["pose"] is not None:
            lines.append(
                f"| {sid} | {s['pose']['frames']} | " + " | ".join(_fmt_ci(s["pose"], k) for k in POSE_METRICS) + " |"
            )
    lines.append(
        f"| **all (frame-weighted)** | {p['frames']} | " + " | ".join(_fmt_ci(p, k) for k in POSE_METRICS) + " |"
    )
    lines += [
        "",
        "± : half-width of the 95% Student-t interval over the row's snippets (snippet_*) or 1-frame pairs (rpe_*,"
        " an RMSE: delta method; the overall row's is that of the frame-weighted mean of the sequences' RMSEs);"
        " ate has none (one Sim(3) fit over all frames).",
    ]
    return lines


_RUN_ENTRIES = frozenset({"summary.json", "results.md", "sequences"})
"""Top-level entries of an evaluation folder that are the run's: a rerun replaces them, with all of sequences/."""


def _eval_entry(rel: PurePosixPath, kind: str) -> str:
    """`StagedFolder.commit`'s verdict on an entry of a previous evaluation folder: the run's, or the user's."""
    return RUN if rel.parts[0] in _RUN_ENTRIES else CARRY


def write_report(report: dict, out: Path, staged: StagedFolder | None = None) -> Path:
    """Write summary.json, sequences/<id>.json and results.md as the folder `out`; returns the summary path.

    The files are written into a staging folder beside `out` and swapped in whole: a previous evaluation there is
    replaced, never mixed with this one (its sequences/ file of a sequence this run did not score would otherwise
    stay beside the new summary), and a failure leaves it as it was. Other files in `out` are carried over.
    `staged` is that staging folder when the caller made it already (`main` does, before the model loads, so that an
    out= it cannot write is refused before the run rather than after it); it is committed or discarded here."""
    staged = staged if staged is not None else StagedFolder(out)
    try:
        (staged.path / "sequences").mkdir()
        clean = _clean(report)
        for sid, s in clean["sequences"].items():
            (staged.path / "sequences" / f"{sid}.json").write_text(json.dumps(s, indent=2))
        (staged.path / "results.md").write_text(markdown_table(report))
        (staged.path / "summary.json").write_text(json.dumps(clean, indent=2))
        staged.commit(_eval_entry)
    except BaseException:
        staged.discard()
        raise
    return Path(out) / "summary.json"


def checkpoint_progress(report: LoadReport | None) -> dict | None:
    """{'global_step', 'epoch'} the loaded checkpoint was saved at (those it records: a Lightning `.ckpt` has both),
    so that evaluations of one `last.ckpt` before and after more training tell apart; None for random weights and
    for files recording neither.

    `report` is `load_network`'s: the step and epoch come from its one read of the file, not from a second.
    """
    if report is None:
        return None
    found = {"global_step": report.global_step, "epoch": report.epoch}
    return {k: v for k, v in found.items() if v is not None} or None


EVAL_FOLDER = Path("outputs/eval")
"""Where `default_out` puts evaluations (relative to the working folder): a folder of evaluations alone."""


def default_out(cfg: EvalConfig) -> Path:
    """`outputs/eval/<dataset>_<label>` (`label`, else the checkpoint's run or file name): evaluations of other
    weights land in folders of their own, side by side for `report outputs/eval/*`."""
    return EVAL_FOLDER / folder_name(f"{cfg.dataset}_{cfg.label or checkpoint_label(cfg.ckpt)}")


def main(argv: list[str] | None = None, prog: str = "endo3r.evaluation.evaluate") -> dict:
    """CLI entry: key=value options (see `EvalConfig`); returns the report written to `<out>/summary.json`. `prog`
    is the command as its --help, option and checkpoint errors name it (`endo3r eval` from the front end); its own
    checks name the module, a name the front end drops from their printed line (`endo3r.cli.error_line`).

    SIGTERM ends it as Ctrl-C does (`pipeline.stop.sigterm_as_ctrl_c`): the staging folder is removed, out= is left
    as it was, and `cli` exits 143."""
    with stop.sigterm_as_ctrl_c():
        return _main(argv, prog)


def _main(argv: list[str] | None, prog: str) -> dict:
    import torch

    from endo3r.options import load_network

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = parse_options(EvalConfig, list(argv or []), prog)
    _check_options(cfg, prog)
    # Everything below up to the load reads only configs and folders: a misspelt dataset, a missing raw folder or
    # prepared cache, an out= that cannot be written is said before a checkpoint of up to 2 GB is read, not after.
    cfg, from_run, dataset_cfg = _run_defaults(cfg)
    configs_dir = Path(cfg.configs_dir) if cfg.configs_dir else None  # the run's, when _run_defaults took it
    if dataset_cfg is None:  # one read in all: frame source, raw root, adapter
        dataset_cfg = read_dataset_yaml(cfg.dataset, configs_dir)
    seqs, evaluated = open_eval_sequences(cfg, configs_dir, dataset_cfg)
    if from_run:
        evaluated["options_from_run"] = from_run
    out = Path(cfg.out) if cfg.out else default_out(cfg)
    replaced = out.is_dir() and (out / "summary.json").is_file()
    # made now, not when the results are written: an out= whose folder cannot be written into (read-only, another
    # live evaluation writing there) is refused before the model loads and the sequences run, not after all of them
    staged = StagedFolder(out)
    try:
        loaded = load_network(cfg, prog)
        report, size_hw = _score(cfg, loaded.model, seqs, dataset_cfg)
        evaluated["prediction_size_hw"] = list(size_hw)
        report["evaluated_frames"] = evaluated
        report["config"] = asdict(cfg)
        report["weights"] = cfg.ckpt or "random"
        progress = checkpoint_progress(loaded.report)
        if progress:
            report["checkpoint"] = progress
        device = torch.device(cfg.device)
        report["device"] = str(device)
        # FPS only compares across runs on the same card, so the table needs the card's name, not just "cuda"
        report["device_name"] = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
        report["provenance"] = provenance(cfg.device)
    except BaseException:
        staged.discard()
        raise
    path = write_report(report, out, staged)
    _print_outcome(report, len(seqs), evaluated["source"], out, path, replaced)
    return report


def _score(cfg: EvalConfig, model, seqs: list[Sequence], dataset_cfg: DictConfig) -> tuple[dict, tuple[int, int]]:
    """`evaluate_sequences` of the Reconstructor `cfg` configures, with its wall time and (`fps_frames`) FPS; and
    the (H, W) it predicts at."""
    from endo3r.options import build_reconstructor
    from endo3r.reconstruct import Reconstructor

    def make(flow: str | None) -> Reconstructor:
        return build_reconstructor(model, cfg, flow=flow)

    predictor = ReconstructorPredictor(make(cfg.flow))
    t0 = time.perf_counter()
    report = evaluate_sequences(
        seqs,
        predictor,
        cfg.protocol,
        cfg.max_frames,
        # the caps belong to the adapter (c3vd_test reads C3VD's 100 mm-saturated GT), as the input crops do
        dataset_adapter(cfg.dataset, dataset_cfg=dataset_cfg),
        cfg.protocol_params,
        cfg.snippet_length,
        cfg.strict,
    )
    report["wall_s"] = time.perf_counter() - t0
    if cfg.fps_frames > 0:
        _add_fps(report, seqs, cfg, make)
    return report, predictor.size_hw


def _check_options(cfg: EvalConfig, prog: str) -> None:
    """Refuse option mistakes before the model loads: each would otherwise fail only at the first sequence, or
    after the scoring (losing it), with a message naming neither the option nor the sequence. `prog` names the
    command in the network options' errors, as `load_network` names it."""
    from endo3r.reconstruct import check_max_frames

    check_network_options(cfg, prog)  # instant: before the data's checks, as at the load
    try:
        resolve_protocols(cfg.protocol, cfg.protocol_params)
        check_max_frames(cfg.max_frames)
    except ValueError as err:
        raise ValueError(f"endo3r.evaluation.evaluate: {err}") from err
    if cfg.snippet_length < 2:
        raise ValueError(
            f"endo3r.evaluation.evaluate: snippet_length={cfg.snippet_length}: expected >= 2 (frames per snippet of "
            "the snippet ATE; the AF-SfMLearner / EndoDAC protocol uses 5)"
        )
    if cfg.fps_frames < 0 or 0 < cfg.fps_frames <= FPS_WARMUP:
        raise ValueError(
            f"endo3r.evaluation.evaluate: fps_frames={cfg.fps_frames}: expected 0 (no FPS) or more than "
            f"{FPS_WARMUP} (the first {FPS_WARMUP} frames are warm-up, not timed)"
        )
    if cfg.out is not None:
        _check_out(cfg.out)
    if cfg.intrinsics is not None:
        # one K for every sequence, at a resolution the evaluated frames (rectified, resized) do not have
        raise ValueError(
            "endo3r.evaluation.evaluate: intrinsics= is a reconstruct option; evaluation estimates K per sequence"
        )


def _check_out(out: str) -> None:
    """ValueError for an out= no run can be written as: a file, a folder below a file, the working folder or one
    above it (`check_not_cwd`, as reconstruct checks it); the rest (a folder above it that cannot be written into) is
    for the staging folder `main` makes before the model loads."""
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise ValueError(f"endo3r.evaluation.evaluate: out={out}: is a file, expected a folder")
    above = next((p for p in path.absolute().parents if p.exists()), None)
    if above is not None and not above.is_dir():
        raise ValueError(f"endo3r.evaluation.evaluate: out={out}: {above} is a file, so no folder can be made below it")
    try:
        check_not_cwd(out)
    except ValueError as err:
        raise ValueError(f"endo3r.evaluation.evaluate: {err}") from err


def _add_fps(report: dict, seqs: list[Sequence], cfg: EvalConfig, make: Callable) -> None:
    """Time the first scored sequence long enough into `report["fps"]` (with and without flow where `cfg.flow`);
    where none can be timed, `report["fps_error"]` says why: raising after the scoring would lose the summary."""
    try:
        images = fps_images(seqs, report["failed"], cfg.fps_frames)
    except DataError as err:
        images, report["fps_error"] = None, f"fps_frames={cfg.fps_frames}: {err}"
    if images is None:
        report.setdefault(
            "fps_error", f"fps_frames={cfg.fps_frames}: no scored sequence has more than {FPS_WARMUP} frames to time"
        )
        logger.error("%s; the summary has no FPS", report["fps_error"])
        return
    if cfg.flow:
        report["fps"] = fps_with_without_flow(make, images, cfg.flow)
    else:
        report["fps"] = {"without_flow": measure_fps(make(None), images)}


def _print_outcome(report: dict, n_seqs: int, source: str, out: Path, path: Path, replaced: bool) -> None:
    """The run's closing lines: the table, where it went, the next command, and a warning per kind of failure."""
    print(markdown_table(report))
    failed = f" ({n_seqs - len(report['failed'])} scored, {len(report['failed'])} failed)" if report["failed"] else ""
    scored = report["sequences"].values()
    # a sequence without GT is scored on what it has: the count says how much of the run the numbers stand on
    depth = sum(1 for s in scored if s["depth"])
    poses = sum(1 for s in scored if s["pose"] is not None or s["pose_error"] or s["pose_gt_error"])
    print(
        f"evaluation of {n_seqs} sequence(s){failed}, {source} frames, written to {path} "
        f"(+ {out / 'results.md'}, {out / 'sequences'}/); ground truth: depth in {depth} of the {len(scored)} scored "
        f"sequence(s), poses in {poses}" + ("; it replaced the evaluation there" if replaced else "")
    )
    from endo3r.cli import next_command

    print(
        f"next: the paper's tables with `{next_command('report', str(out))}` (several runs: {_with_runs_beside(out)})"
    )
    if report["failed"]:
        print(
            f"WARNING: {len(report['failed'])} of {n_seqs} sequence(s) failed and are not in the overall numbers: "
            + "; ".join(f"{k}: {v}" for k, v in report["failed"].items())
        )
    if report["pose_failed"]:
        lost = report["pose_failed"]
        print(
            (
                f"WARNING: {_lost_cameras(len(lost))} (no pose metrics at all): "
                if report["overall"]["pose"] is None
                else f"WARNING: {len(lost)} sequence(s) have no pose metrics: "
            )
            + "; ".join(f"{k}: {v}" for k, v in lost.items())
        )
    if report["pose_gt_failed"]:
        print(
            f"WARNING: {_gt_cannot_score(len(report['pose_gt_failed']))}: "
            + "; ".join(f"{k}: {v}" for k, v in report["pose_gt_failed"].items())
        )
    if report["depth_failed"]:
        print(
            f"WARNING: {len(report['depth_failed'])} sequence(s) are missing from some protocols' numbers: "
            + "; ".join(
                f"{k}: {why}" for k, errors in report["depth_failed"].items() for why in sorted(set(errors.values()))
            )
        )


def _with_runs_beside(out: Path) -> str:
    """The `next:` line's `report` of `out` and the evaluations beside it: of out='s parent folder (report reads
    every summary.json below it) where that is `EVAL_FOLDER` or inside it, a folder of evaluations; any other parent
    (`/data` for out=/data/ev_scared, the checkout, a home folder) may hold far more than evaluations, whose search
    could take long: then of `out`, with the other runs' folders asked for in words outside the command (a
    `<other_out>` placeholder in it would be an input redirection once pasted into a shell)."""
    from endo3r.cli import next_command

    parent, evals = out.absolute().parent.resolve(), (Path.cwd() / EVAL_FOLDER).resolve()
    if parent == evals or evals in parent.parents:
        return f"`{next_command('report', str(out.parent))}`"
    return f"`{next_command('report', str(out))}` with your other runs' out= folders added after {out}"


def cli(argv: list[str] | None = None) -> int:
    """`python -m endo3r.evaluation.evaluate`: `main`, with input errors printed as one line (exit status 2)."""
    return run_cli(main, "endo3r.evaluation.evaluate", argv)


if __name__ == "__main__":
    sys.exit(cli())
