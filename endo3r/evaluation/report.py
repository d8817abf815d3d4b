"""The paper's results tables from evaluation runs: `python -m endo3r.evaluation.report RUN_DIR [RUN_DIR ...]`.

    python -m endo3r.evaluation.report outputs/eval/* [--label NAME ...] [--protocol released]
        [--ate full|snippet] [--fps auto|with_flow|without_flow] [--no-ci] [--out table.md] [--csv table.csv]

Each RUN_DIR is an `endo3r.evaluation.evaluate` output folder (`out=`), or any folder searched recursively for
their `summary.json` (a summary reached twice, e.g. `ev ev/base`, is refused). One row per (method, dataset),
grouped by dataset in the order the runs were given:

- depth table (paper Table 1): AbsRel, SqRel (mm), RMSE (mm), RMSE log, delta < 1.25, FPS;
- pose table (paper Table 2, only for datasets where some run has GT poses): ATE (mm), RPE_r (degrees), RPE_t (mm).

Lengths are in the ground truth's units, millimetres for every adapter of this project. Numbers are printed with 3
decimals (FPS with 2, as the paper does); the best value of each column within a dataset is bold (lower is better,
higher for delta and FPS). Missing metrics print as "-" (Markdown) or an empty cell (CSV, which keeps full
precision so it reads back to the summaries' own numbers). `--out` / `--csv` name files in folders that exist;
each is written through a temporary beside it and a rename, so a previous table is replaced whole or not at all.

Uncertainty: each depth metric is an average over frames, and a summary records the Student-t interval of that
average (`overall.depth[<protocol>].ci95`, EndoDAC's `scipy.stats.t.interval(0.95, n-1, mean, sem)`). The Markdown
prints it as `mean ± half-width` (same decimals; bold judged on the mean; `--no-ci` prints the means alone), the
CSV as separate `<metric>_ci95` half-width columns plus `depth_ci95_n`, after the columns it always had. The pose
columns do the same from `overall.pose.ci95` (`endo3r.evaluation.pose`): RPE over the 1-frame pairs (of the
frame-weighted mean of the sequences' RMSEs), the snippet ATE over all snippets pooled; the whole-trajectory ATE has
none (one Sim(3) fit over every frame), so `--ate full` prints it alone. CSV: `ate_mm_ci95`, `rpe_rot_deg_ci95`,
`rpe_trans_mm_ci95`, `pose_ci95_n` (frame pairs the RPE intervals are over), `snippet_ci95_n` (snippets the
snippet ATE's is over), last. Summaries written before the intervals existed, and intervals undefined (< 2 frames),
print the mean alone / an empty cell.

Failed sequences: a row whose run could not score some sequences (broken raw data, a non-finite camera estimate, an
input crop that does not fit) is marked †, and the notes table lists them (CSV: `failed_sequences`). A sequence whose
GT camera never moves (the summary's `pose_gt_failed`) is the data's failure, alike for every method: its depth is
scored and its poses cannot be, so it is listed there as "(GT camera never moves)" without a † (CSV: the
`gt_still_sequences` column, after all the others).

Which numbers: depth = `overall.depth[<protocol>]` (frame-weighted over sequences); pose = `overall.pose`
(frame-weighted; `--ate full` the Sim(3)-aligned whole-trajectory ATE RMSE, `--ate snippet` the 5-frame snippet ATE
of the SfMLearner line; RPE is always Sim(3)-aligned, delta = 1 frame, RMSE); FPS = `fps.with_flow.fps` or
`fps.without_flow.fps` (`--fps auto`: the loop as the run configured it, i.e. with its flow network when it had one).
Method names: `--label` (one per RUN_DIR, for every summary under it), else the run's recorded `config.label`, else
its checkpoint's name (plus the memory policy when it is not the paper's), else the folder name. A checkpoint's name
is its training run's (`runs/<mix>/<exp>/checkpoints/last.ckpt` is `<exp>`, `<mix>/<exp>` where runs of two mixes
share the `<exp>`), or a released file's stem (`endo3r.pth` is `endo3r`). Two runs of one dataset under one name get
the training step their summaries record (`checkpoint.global_step`, `<exp> (step 800)`) where it differs, else their
folder names.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import logging
import math
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from endo3r.cli import next_command
from endo3r.evaluation.labels import checkpoint_label

logger = logging.getLogger(__name__)

__all__ = [
    "Column",
    "DEPTH_COLUMNS",
    "POSE_COLUMNS",
    "ReportRow",
    "find_summaries",
    "load_summary",
    "summary_row",
    "collect_rows",
    "markdown_report",
    "csv_report",
    "main",
]

ATE_KINDS = {"full": "ate", "snippet": "snippet_ate"}
"""--ate choice -> the key of `overall.pose` it reads."""
FPS_KINDS = ("auto", "with_flow", "without_flow")
"""--fps choices."""


@dataclass(frozen=True)
class Column:
    """One numeric column of a results table."""

    key: str
    """Key of `ReportRow.values`."""
    header: str
    """Markdown header (with its unit)."""
    csv_name: str
    """CSV header (with its unit)."""
    higher_is_better: bool
    """Direction of "best" for the bold value."""
    decimals: int = 3
    """Digits after the point in Markdown."""


DEPTH_COLUMNS = (
    Column("abs_rel", "AbsRel ↓", "abs_rel", False),
    Column("sq_rel", "SqRel (mm) ↓", "sq_rel_mm", False),
    Column("rmse", "RMSE (mm) ↓", "rmse_mm", False),
    Column("rmse_log", "RMSE log ↓", "rmse_log", False),
    Column("delta1", "δ<1.25 ↑", "delta1", True),
    Column("fps", "FPS ↑", "fps", True, decimals=2),
)
"""Paper Table 1 columns, in its order."""

POSE_COLUMNS = (
    Column("ate", "ATE (mm) ↓", "ate_mm", False),
    Column("rpe_rot_deg", "RPE_r (deg) ↓", "rpe_rot_deg", False),
    Column("rpe_trans", "RPE_t (mm) ↓", "rpe_trans_mm", False),
)
"""Paper Table 2 columns, in its order."""


@dataclass
class ReportRow:
    """The table numbers of one evaluation run (one method on one dataset)."""

    label: str
    """Method name."""
    dataset: str
    """Dataset id."""
    summary: Path
    """The summary.json the numbers come from."""
    values: dict[str, float | None] = field(default_factory=dict)
    """Column key -> value (None = not measured)."""
    depth_frames: int | None = None
    """Frames the depth metrics average over (None without depth under the protocol)."""
    depth_coverage: float | None = None
    """Fraction of valid GT pixels the prediction gave a depth for (None when the summary does not record it)."""
    intervals: dict[str, float | None] = field(default_factory=dict)
    """Depth column key -> half-width of the 95% t-interval of its mean over frames (None = not recorded)."""
    interval_frames: int | None = None
    """Frames the intervals are over (None when the summary records none)."""
    pose_intervals: dict[str, float | None] = field(default_factory=dict)
    """Pose column key -> half-width of the 95% t-interval of its value (None = none: the full ATE never has one)."""
    pose_interval_n: int | None = None
    """Frame pairs the RPE intervals are over (None when the summary records none)."""
    snippet_interval_n: int | None = None
    """Snippets the snippet-ATE interval is over (N - 2 per sequence, pooled; None when the summary records none)."""
    pose_frames: int | None = None
    """Poses the pose metrics average over (None without pose)."""
    snippet_length: int | None = None
    """Frames per snippet of the run's snippet ATE (`evaluate snippet_length=`; None when the summary does not say)."""
    fps_kind: str | None = None
    """Which FPS was read: with_flow / without_flow (None without FPS)."""
    flow: str | None = None
    """Flow backend of the FPS run's memory check (None: without flow)."""
    device: str | None = None
    """Device the run used (its GPU's name when recorded)."""
    failed: list[str] = field(default_factory=list)
    """Sequences the run could not score (broken raw data, non-finite predicted poses, or an input crop of the
    protocol that does not fit their frames): numbers cover the rest."""
    gt_still: list[str] = field(default_factory=list)
    """Sequences whose GT camera never moves ('pose_gt_failed'): their depth is scored, their poses cannot score
    any estimate. The data's failure, alike for every method on the dataset, so not one that makes a row daggered."""
    checkpoint_step: int | None = None
    """The training step of the checkpoint evaluated (`checkpoint.global_step` of the summary: a Lightning file's;
    None when it records none)."""
    scored: dict = field(default_factory=dict)
    """What it scored: frame source, its data (rectify cache key or raw root), sequences and frame counts; runs of
    one dataset that differ here (another max_frames, other prepared data) are noted as not comparable as is."""

    def half_width(self, key: str) -> float | None:
        """The recorded t-interval half-width of a depth or pose column (None when there is none)."""
        return self.intervals.get(key) if key in self.intervals else self.pose_intervals.get(key)


def find_summaries(run_dir: str | Path) -> list[Path]:
    """The summary.json of an evaluation folder, or every one below a folder (sorted).

    Raises:
        FileNotFoundError: the path does not exist, is neither a file nor a folder, or holds no summary.json.
        ValueError: its summary.json is a folder, a FIFO or the like.
    """
    from endo3r.export.staging import path_kind  # here: the tables alone import none of the engine

    run_dir = Path(run_dir)
    if run_dir.is_file() and run_dir.name == "summary.json":
        return [run_dir]
    if run_dir.is_file():
        raise FileNotFoundError(f"{run_dir}: is a file, expected an evaluation output folder (or its summary.json)")
    if not run_dir.is_dir():
        kind = path_kind(run_dir)
        what = "no such folder" if kind == "nothing" else f"is {kind}"
        raise FileNotFoundError(f"{run_dir}: {what} (expected an evaluation output folder with summary.json)")
    if (run_dir / "summary.json").is_file():
        return [run_dir / "summary.json"]
    if os.path.lexists(run_dir / "summary.json"):  # searching below would skip it and say there is none
        raise ValueError(
            f"{run_dir / 'summary.json'}: is {path_kind(run_dir / 'summary.json')}, expected the evaluation's summary "
            "file"
        )
    found = sorted(p for p in run_dir.rglob("summary.json") if p.is_file())
    if not found:
        raise FileNotFoundError(
            f"{run_dir}: no summary.json in this folder or below it (expected the out= folder of "
            f"`{next_command('eval')}`)"
        )
    return found


def _is_number(v) -> bool:
    return v is None or (isinstance(v, int | float) and not isinstance(v, bool))


def _require(cond: bool, path: Path, what: str) -> None:
    if not cond:
        raise ValueError(f"{path}: not an evaluation summary: expected {what}")


def load_summary(path: str | Path) -> dict:
    """Read and check a summary.json written by `endo3r.evaluation.evaluate` (old ones included).

    Raises:
        ValueError: invalid JSON, or a shape other than {'overall': {'depth': {protocol: metrics}, 'pose': ...},
            'sequences': {...}, ...}; the message names the file and the part that is wrong.
    """
    from endo3r.evaluation.metrics import DEPTH_METRICS

    path = Path(path)
    try:
        summary = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from err
    _require(isinstance(summary, dict), path, "a JSON object at the top")
    overall = summary.get("overall")
    _require(isinstance(overall, dict), path, "an object 'overall'")
    _require(isinstance(summary.get("sequences"), dict), path, "an object 'sequences'")
    depth = overall.get("depth")
    _require(isinstance(depth, dict), path, "an object 'overall.depth' (protocol -> metrics)")
    for proto, metrics in depth.items():
        _require(isinstance(metrics, dict), path, f"'overall.depth.{proto}' to be an object")
        for m in DEPTH_METRICS:
            _require(m in metrics and _is_number(metrics[m]), path, f"a number or null 'overall.depth.{proto}.{m}'")
        _check_intervals(metrics.get("ci95"), path, f"overall.depth.{proto}.ci95", DEPTH_METRICS)
    pose = overall.get("pose")
    _require(pose is None or isinstance(pose, dict), path, "'overall.pose' to be an object or null")
    if pose is not None:
        for k in ("ate", "rpe_trans", "rpe_rot_deg"):
            _require(k in pose and _is_number(pose[k]), path, f"a number or null 'overall.pose.{k}'")
        _check_intervals(pose.get("ci95"), path, "overall.pose.ci95", (*ATE_KINDS.values(), "rpe_trans", "rpe_rot_deg"))
        _check_samples((pose.get("ci95") or {}).get("samples"), path, "overall.pose.ci95.samples")
    fps = summary.get("fps")
    _require(fps is None or isinstance(fps, dict), path, "'fps' to be an object or absent")
    for kind in ("with_flow", "without_flow"):
        if fps is not None and kind in fps:
            entry = fps[kind]
            _require(isinstance(entry, dict) and _is_number(entry.get("fps")), path, f"a number 'fps.{kind}.fps'")
    for key in ("config", "evaluated_frames"):
        _require(summary.get(key) is None or isinstance(summary[key], dict), path, f"'{key}' to be an object")
    return summary


def _check_intervals(ci, path: Path, where: str, names: Sequence[str]) -> None:
    """A `ci95` record (absent in older summaries): {'n', 'metrics': {name: {'half_width', ...} or null}}."""
    if ci is None:
        return
    _require(isinstance(ci, dict) and isinstance(ci.get("metrics"), dict), path, f"'{where}.metrics' to be an object")
    _require(ci.get("n") is None or _is_number(ci["n"]), path, f"a number or null '{where}.n'")
    for m in names:
        entry = ci["metrics"].get(m)
        _require(
            entry is None or (isinstance(entry, dict) and _is_number(entry.get("half_width"))),
            path,
            f"'{where}.metrics.{m}' to be null or an object with a number 'half_width'",
        )


def _check_samples(samples, path: Path, where: str) -> None:
    """A pose interval's sample records (absent in older summaries): {metric: {'n': number or null, ...} or null}."""
    if samples is None:
        return
    _require(isinstance(samples, dict), path, f"'{where}' to be an object")
    for m, entry in samples.items():
        _require(
            entry is None or (isinstance(entry, dict) and (entry.get("n") is None or _is_number(entry["n"]))),
            path,
            f"'{where}.{m}' to be null or an object with a number or null 'n'",
        )


def _auto_label(summary: dict, path: Path, qualified: bool = False) -> str:
    """config.label, else the checkpoint's name (+ a non-default memory policy), else the run folder's name.

    The checkpoint's name is `endo3r.evaluation.labels.checkpoint_label`'s: a training run's `<exp>` (`<mix>/<exp>`
    with `qualified`) for its last.ckpt, a released file's stem.
    """
    config = summary.get("config") or {}
    if config.get("label"):
        return str(config["label"])
    ckpt = config.get("ckpt") or (summary.get("weights") if summary.get("weights") != "random" else None)
    if ckpt:
        name = checkpoint_label(str(ckpt), qualified=qualified)
    elif config.get("random_init") or summary.get("weights") == "random":
        name = f"random-init {config.get('model') or 'full'}"
    else:
        return path.parent.name
    policy = config.get("policy")
    return name if policy in (None, "endo3r") else f"{name} ({policy})"


def _dataset(summary: dict, path: Path) -> str:
    for where in (summary.get("config") or {}, summary.get("evaluated_frames") or {}):
        if where.get("dataset"):
            return str(where["dataset"])
    logger.warning("%s records no dataset id; listing it as 'unknown'", path)
    return "unknown"


def summary_row(
    summary: dict,
    path: Path,
    protocol: str = "released",
    label: str | None = None,
    ate: str = "full",
    fps: str = "auto",
) -> ReportRow:
    """The table row of one (checked) summary.

    Args:
        summary: a `load_summary` result.
        path: its file (for names and messages).
        protocol: depth protocol whose overall metrics fill the depth columns.
        label: method name; None = `_auto_label`.
        ate: 'full' (Sim(3) whole-trajectory ATE) or 'snippet' (5-frame snippet ATE).
        fps: 'auto', 'with_flow' or 'without_flow'.
    """
    if ate not in ATE_KINDS:
        raise ValueError(f"ate={ate!r}: expected one of {sorted(ATE_KINDS)}")
    if fps not in FPS_KINDS:
        raise ValueError(f"fps={fps!r}: expected one of {list(FPS_KINDS)}")
    row = ReportRow(label=label or _auto_label(summary, path), dataset=_dataset(summary, path), summary=path)
    depth = summary["overall"]["depth"].get(protocol)
    if depth is None:
        logger.warning(
            "%s: no depth protocol %r (it has %s); depth columns left empty",
            path,
            protocol,
            sorted(summary["overall"]["depth"]),
        )
    elif depth.get("frames"):
        row.depth_frames = int(depth["frames"])
    if depth is not None and isinstance(depth.get("coverage"), int | float):
        row.depth_coverage = float(depth["coverage"])
        if row.depth_coverage < 1.0:
            logger.warning(
                "%s: the prediction covers %.1f%% of the valid GT pixels; the depth metrics score only those",
                path,
                100 * row.depth_coverage,
            )
    for col in DEPTH_COLUMNS[:-1]:
        row.values[col.key] = None if depth is None else depth[col.key]
    ci = (depth or {}).get("ci95")
    if ci is not None:
        row.interval_frames = None if ci.get("n") is None else int(ci["n"])
        for col in DEPTH_COLUMNS[:-1]:
            entry = ci["metrics"].get(col.key)
            row.intervals[col.key] = None if entry is None else entry["half_width"]
    pose = summary["overall"]["pose"]
    if pose is not None and ATE_KINDS[ate] not in pose:
        raise ValueError(f"{path}: not an evaluation summary: expected 'overall.pose.{ATE_KINDS[ate]}' for --ate {ate}")
    row.values["ate"] = None if pose is None else pose[ATE_KINDS[ate]]
    row.values["rpe_rot_deg"] = None if pose is None else pose["rpe_rot_deg"]
    row.values["rpe_trans"] = None if pose is None else pose["rpe_trans"]
    row.pose_frames = None if pose is None else pose.get("frames")
    length = (summary.get("config") or {}).get("snippet_length")
    row.snippet_length = int(length) if isinstance(length, int) and not isinstance(length, bool) else None
    pose_ci = (pose or {}).get("ci95")
    if pose_ci is not None:
        # one count per kind: a sequence of N poses has N - 1 frame pairs but N - 2 snippets
        samples = pose_ci.get("samples") or {}
        row.pose_interval_n = _sample_count(samples.get("rpe_trans"))
        row.snippet_interval_n = _sample_count(samples.get("snippet_ate"))
        for key, metric in (("ate", ATE_KINDS[ate]), ("rpe_rot_deg", "rpe_rot_deg"), ("rpe_trans", "rpe_trans")):
            entry = pose_ci["metrics"].get(metric)
            row.pose_intervals[key] = None if entry is None else entry["half_width"]
    measured = summary.get("fps") or {}
    kind = fps if fps != "auto" else "with_flow" if "with_flow" in measured else "without_flow"
    row.values["fps"] = measured[kind]["fps"] if kind in measured else None
    if kind in measured:
        row.fps_kind = kind
        row.flow = measured.get("flow") if kind == "with_flow" else None
    row.device = summary.get("device_name") or summary.get("device")
    step = (summary.get("checkpoint") or {}).get("global_step") if isinstance(summary.get("checkpoint"), dict) else None
    row.checkpoint_step = step if isinstance(step, int) and not isinstance(step, bool) else None
    ev = summary.get("evaluated_frames") if isinstance(summary.get("evaluated_frames"), dict) else {}
    row.scored = {
        "frame source": ev.get("source"),
        "data": ev.get("key16") or ev.get("root"),
        "sequences": sorted(summary.get("sequences") or {}),
        "depth frames": row.depth_frames,
        "poses": row.pose_frames,
    }
    depth_failed = summary.get("depth_failed") if isinstance(summary.get("depth_failed"), dict) else {}
    lost = {sid for sid, errors in depth_failed.items() if isinstance(errors, dict) and protocol in errors}
    row.failed = sorted(
        {
            *(summary.get("failed") or {}),
            *(summary.get("pose_failed") or {}),
            *lost,
        }
    )
    row.gt_still = sorted(summary.get("pose_gt_failed") or {})
    if row.failed:
        logger.warning("%s: %d sequence(s) failed and are not in its numbers: %s", path, len(row.failed), row.failed)
    return row


def collect_rows(
    run_dirs: Sequence[str | Path],
    labels: Sequence[str] | None = None,
    protocol: str = "released",
    ate: str = "full",
    fps: str = "auto",
) -> list[ReportRow]:
    """Rows of every summary under `run_dirs`, in the order given (see `summary_row` for the options).

    Args:
        labels: one method name per run dir (for every summary under it), or None for the recorded names.

    Raises:
        FileNotFoundError, ValueError: see `find_summaries`, `load_summary`; a label count that does not match; a
            protocol no summary has.
    """
    if labels and len(labels) != len(run_dirs):
        raise ValueError(f"--label given {len(labels)} times for {len(run_dirs)} run folder(s): give one per folder")
    rows = []
    found = []
    given: dict[Path, int] = {}  # summary (resolved) -> the index of the RUN_DIR that found it first
    for k, run_dir in enumerate(run_dirs):
        for path in find_summaries(run_dir):
            first = given.setdefault(path.resolve(), k)
            if first != k:
                # refused, not deduplicated: each RUN_DIR has its --label, and the two would name one row twice
                raise ValueError(
                    f"{path}: given twice, by {run_dirs[first]} and by {run_dir}; give each evaluation folder once "
                    "(a folder stands for every summary.json below it)"
                )
            found.append((k, path, load_summary(path)))
    held = {p for _, _, summary in found for p in summary["overall"]["depth"]}
    if found and protocol not in held:  # one summary without it is a warning (summary_row); none is a mistake
        raise ValueError(f"--protocol {protocol}: no summary has that depth protocol; they have {sorted(held)}")
    names = _run_labels([(summary, path) for _, path, summary in found]) if not labels else None
    for i, (k, path, summary) in enumerate(found):
        rows.append(summary_row(summary, path, protocol, labels[k] if labels else names[i], ate, fps))
    _unique_labels(rows, explicit=bool(labels))
    return rows


def _run_labels(summaries: list[tuple[dict, Path]]) -> list[str]:
    """The recorded names of the summaries (`_auto_label`), `<mix>/<exp>` for runs whose `<exp>` alone is shared by
    runs of other mixes (runs/a/base and runs/b/base are `a/base` and `b/base`)."""
    short = [_auto_label(summary, path) for summary, path in summaries]
    long = [_auto_label(summary, path, qualified=True) for summary, path in summaries]
    spellings: dict[str, set[str]] = {}
    for s, q in zip(short, long, strict=True):
        spellings.setdefault(s, set()).add(q)
    return [q if len(spellings[s]) > 1 else s for s, q in zip(short, long, strict=True)]


def _unique_labels(rows: list[ReportRow], explicit: bool) -> None:
    """Two runs of one dataset under one recorded name get the training steps of their checkpoints where those
    differ (one last.ckpt evaluated before and after more training), else their folder names (e.g. two random-init
    seeds)."""
    seen: dict[tuple[str, str], list[ReportRow]] = {}
    for r in rows:
        seen.setdefault((r.dataset, r.label), []).append(r)
    for (dataset, label), group in seen.items():
        if len(group) < 2:
            continue
        if explicit:
            raise ValueError(
                f"{len(group)} runs on dataset {dataset!r} are all labelled {label!r}: "
                + ", ".join(str(r.summary) for r in group)
            )
        steps = [r.checkpoint_step for r in group]
        if None not in steps and len(set(steps)) == len(steps):
            for r in group:
                r.label = f"{label} (step {r.checkpoint_step})"
            continue
        logger.warning("%d runs on %s are named %r; telling them apart by folder", len(group), dataset, label)
        for r in group:
            r.label = f"{label} [{r.summary.parent.name}]"


def _rounded(v: float | None, decimals: int) -> float | None:
    return None if v is None or not math.isfinite(v) else round(v, decimals)


def _cell(v: float | None, decimals: int, bold: bool, half_width: float | None = None) -> str:
    if v is None or not math.isfinite(v):
        return "-"
    text = f"{v:.{decimals}f}"
    text = f"**{text}**" if bold else text
    if half_width is not None and math.isfinite(half_width):
        text += f" ± {half_width:.{decimals}f}"
    return text


def _escape(text: str) -> str:
    return text.replace("|", "\\|")


def _table(rows: list[ReportRow], columns: Sequence[Column], ci: bool = True) -> list[str]:
    """Markdown lines: one group of rows per dataset, the best printed value per column and dataset in bold (and
    with `ci`, each value's recorded t-interval half-width after a ±)."""
    lines = [
        "| Dataset | Method | " + " | ".join(c.header for c in columns) + " |",
        "|---|---|" + "---:|" * len(columns),
    ]
    datasets = list(dict.fromkeys(r.dataset for r in rows))
    for dataset in datasets:
        group = [r for r in rows if r.dataset == dataset]
        best = {}
        for c in columns:
            printed = [x for x in (_rounded(r.values.get(c.key), c.decimals) for r in group) if x is not None]
            # ties are judged on the printed digits: what a reader sees equal is bold alike
            if len(printed) >= 2:
                best[c.key] = max(printed) if c.higher_is_better else min(printed)
        for r in group:
            cells = []
            for c in columns:
                v = r.values.get(c.key)
                bold = c.key in best and _rounded(v, c.decimals) == best[c.key]
                cells.append(_cell(v, c.decimals, bold, r.half_width(c.key) if ci else None))
            mark = " †" if r.failed else ""  # numbers over fewer sequences than the others: not comparable as is
            lines.append(f"| {_escape(dataset)} | {_escape(r.label)}{mark} | " + " | ".join(cells) + " |")
    return lines


def _snippet_name(rows: list[ReportRow], posed: set[str]) -> str:
    """ "5-frame snippet" (the runs' snippet length; 5, the published one, when no summary records it), or the
    lengths when the runs differ (their snippet ATEs are then not comparable)."""
    lengths = sorted({r.snippet_length or 5 for r in rows if r.dataset in posed})
    if len(lengths) == 1:
        return f"{lengths[0]}-frame snippet"
    return f"snippet (lengths differ between runs: {', '.join(map(str, lengths))} frames)"


def _scored_differently(rows: list[ReportRow]) -> dict[str, list[str]]:
    """Dataset -> the `ReportRow.scored` entries its runs differ in (datasets whose runs all agree are left out)."""
    out: dict[str, list[str]] = {}
    for dataset in dict.fromkeys(r.dataset for r in rows):
        group = [r.scored for r in rows if r.dataset == dataset]
        differ = [k for k in group[0] if any(g.get(k) != group[0][k] for g in group[1:])]
        if differ:
            out[dataset] = differ
    return out


def markdown_report(rows: list[ReportRow], protocol: str = "released", ate: str = "full", ci: bool = True) -> str:
    """The depth table, the pose table (datasets with poses only) and the notes that say what the numbers are.

    Args:
        ci: print each depth and pose metric's recorded 95% t-interval half-width after it (`mean ± half-width`).
    """
    if not rows:
        raise ValueError("markdown_report: no rows")
    lines = [f"### Depth (protocol `{protocol}`) and FPS", "", *_table(rows, DEPTH_COLUMNS, ci), ""]
    posed = {r.dataset for r in rows if any(r.values.get(c.key) is not None for c in POSE_COLUMNS)}
    if posed:
        ate_name = "Sim(3)-aligned trajectory ATE RMSE" if ate == "full" else f"{_snippet_name(rows, posed)} ATE (mean)"
        lines += [
            f"### Pose ({ate_name}; RPE Sim(3)-aligned, 1-frame pairs, RMSE)",
            "",
            *_table([r for r in rows if r.dataset in posed], POSE_COLUMNS, ci),
            "",
        ]
    lines += ["Lengths in mm (the ground truth's units), rotations in degrees. Best per dataset in bold.", ""]
    if ci and any(v is not None for r in rows for v in r.intervals.values()):
        lines += [
            "Depth ± : half-width of the 95% Student-t interval of the mean over the run's evaluated frames (EndoDAC's"
            " `t.interval`); frames of a video are correlated, so it shows the per-frame spread, not independent"
            " samples' uncertainty.",
            "",
        ]
    if ci and any(v is not None for r in rows for v in r.pose_intervals.values()):
        lines += [
            "Pose ± : half-width of the 95% Student-t interval over the run's snippets (snippet ATE, pooled over"
            " sequences) or 1-frame pairs (RPE: each sequence's RMSE by the delta method, combined with the"
            " frame weights of the printed mean); the whole-trajectory ATE has none (one Sim(3) fit over every"
            " frame).",
            "",
        ]
    for dataset, differ in _scored_differently(rows).items():
        lines += [
            f"Not comparable as is: the {_escape(dataset)} runs scored different frames (they differ in "
            f"{', '.join(differ)}; see the table below); bold marks the best printed value all the same.",
            "",
        ]
    if any(r.failed for r in rows):
        lines += [
            "† some sequences of that run failed (broken raw data, a non-finite camera estimate, or an input crop that"
            " does not fit); its numbers cover the others only.",
            "",
        ]
    if any(r.gt_still for r in rows):
        lines += [
            "(GT camera never moves): that sequence's ground-truth camera centre never moves, so its poses cannot"
            " score any estimate (of any method); its depth is scored. Listed under failed sequences, not daggered.",
            "",
        ]
    lines += [
        "| Dataset | Method | depth frames | depth coverage | poses | failed sequences | FPS measured | device "
        "| summary |",
        "|---|---|---:|---:|---:|---|---|---|---|",
    ]
    for r in rows:
        fps_note = "-" if r.fps_kind is None else f"with flow ({r.flow})" if r.flow else r.fps_kind.replace("_", " ")
        coverage = "-" if r.depth_coverage is None else f"{100 * r.depth_coverage:.1f}%"
        lines.append(
            f"| {_escape(r.dataset)} | {_escape(r.label)} | {r.depth_frames or '-'} | {coverage} | "
            f"{r.pose_frames or '-'} | {_escape(_failed_cell(r)) or '-'} | {fps_note} | {r.device or '-'} | "
            f"{_escape(str(r.summary))} |"
        )
    return "\n".join(lines) + "\n"


def _failed_cell(row: ReportRow) -> str:
    """The notes table's failed sequences: the run's own failures, then those whose GT camera never moves."""
    return ", ".join([*row.failed, *(f"{sid} (GT camera never moves)" for sid in row.gt_still)])


CSV_FIELDS = (
    "dataset",
    "method",
    *(c.csv_name for c in DEPTH_COLUMNS),
    *(c.csv_name for c in POSE_COLUMNS),
    "depth_frames",
    "depth_coverage",
    "pose_frames",
    "failed_sequences",
    "fps_kind",
    "flow",
    "device",
    "summary",
    *(f"{c.csv_name}_ci95" for c in DEPTH_COLUMNS[:-1]),
    "depth_ci95_n",
    *(f"{c.csv_name}_ci95" for c in POSE_COLUMNS),
    "pose_ci95_n",
    "snippet_ci95_n",
    "gt_still_sequences",
)
"""CSV header, in column order (columns added later go last, so the older columns keep their places)."""


def _sample_count(entry: dict | None) -> int | None:
    """The `n` of a pose interval's sample record (`ci95.samples[<metric>]`), or None without one."""
    n = None if entry is None else entry.get("n")
    return None if n is None else int(n)


def csv_report(rows: list[ReportRow]) -> str:
    """CSV text, one line per row; numbers at full precision (repr), missing values empty."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(CSV_FIELDS)
    for r in rows:
        nums = [r.values.get(c.key) for c in (*DEPTH_COLUMNS, *POSE_COLUMNS)]
        halves = [r.intervals.get(c.key) for c in DEPTH_COLUMNS[:-1]]
        pose_halves = [r.pose_intervals.get(c.key) for c in POSE_COLUMNS]
        writer.writerow(
            [
                r.dataset,
                r.label,
                *("" if v is None else repr(float(v)) for v in nums),
                r.depth_frames or "",
                "" if r.depth_coverage is None else repr(r.depth_coverage),
                r.pose_frames or "",
                " ".join(r.failed),
                r.fps_kind or "",
                r.flow or "",
                r.device or "",
                str(r.summary),
                *("" if h is None else repr(float(h)) for h in halves),
                "" if r.interval_frames is None else r.interval_frames,
                *("" if h is None else repr(float(h)) for h in pose_halves),
                "" if r.pose_interval_n is None else r.pose_interval_n,
                "" if r.snippet_interval_n is None else r.snippet_interval_n,
                " ".join(r.gt_still),
            ]
        )
    return buf.getvalue()


PROG = "python -m endo3r.evaluation.report"
"""The command's name in its usage and error lines when run as a module (`endo3r report` passes its own)."""


def _parser(prog: str = PROG) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        description="Paper-style depth / pose / FPS tables from `endo3r.evaluation.evaluate` output folders.",
    )
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="evaluation out= folder(s), searched recursively")
    p.add_argument(
        "--label",
        action="append",
        default=None,
        help="method name of the matching RUN_DIR (give once per RUN_DIR, in order)",
    )
    p.add_argument("--protocol", default="released", help="depth protocol of the depth columns (default: released)")
    p.add_argument(
        "--ate",
        choices=sorted(ATE_KINDS),
        default="full",
        help="full: Sim(3) trajectory ATE RMSE; snippet: 5-frame snippet ATE (default: full)",
    )
    p.add_argument(
        "--fps",
        choices=FPS_KINDS,
        default="auto",
        help="which FPS: auto = the loop as run (with its flow network when it had one)",
    )
    p.add_argument(
        "--no-ci",
        dest="ci",
        action="store_false",
        help="print the depth and pose means alone, without their 95%% t-interval half-widths (the CSV has them)",
    )
    p.add_argument(
        "--out", type=Path, default=None, help="also write the Markdown to this file (its folder must exist)"
    )
    p.add_argument(
        "--csv", type=Path, default=None, help="also write the table as CSV to this file (its folder must exist)"
    )
    return p


def main(argv: list[str] | None = None, prog: str = PROG) -> str:
    """CLI entry; returns the Markdown it printed. `prog` is the command as the user typed it, which its usage and
    error lines name."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    parser = _parser(prog)
    args = parser.parse_args(argv)
    targets = {flag: path for flag, path in (("--out", args.out), ("--csv", args.csv)) if path is not None}
    for flag, path in targets.items():
        _check_target(flag, path)
    if len(targets) == 2 and args.out.resolve() == args.csv.resolve():
        raise ValueError(f"--out and --csv are both {args.out}: the CSV would replace the Markdown; give two files")
    rows = collect_rows(args.run_dirs, args.label, args.protocol, args.ate, args.fps)
    for flag, path in targets.items():
        if any(path.resolve() == r.summary.resolve() for r in rows):
            raise ValueError(f"{flag} {path}: is a summary this report reads; write the table somewhere else")
    text = markdown_report(rows, args.protocol, args.ate, args.ci)
    print(text, end="")
    from endo3r.export.staging import output_error
    from pipeline.store import write_bytes_atomic  # here: the tables alone need none of the engine

    for flag, path in targets.items():
        # through a temporary and a rename: an interrupted run leaves the previous table whole, never half of one
        try:
            write_bytes_atomic(path, (text if flag == "--out" else csv_report(rows)).encode("utf-8"))
        except OSError as err:  # the OS names only the temporary: say which table, where, and what to do
            raise output_error(err, path.parent, f"writing {flag} {path.name}", f"pass another {flag}") from err
        logger.info("wrote %s", path)
    return text


def _check_target(flag: str, path: Path) -> None:
    """ValueError unless `path` can be written as a file: not a folder nor a FIFO, device or socket (the rename that
    writes the table would replace it: `--out /dev/null` would leave a plain file in its place), and in a folder that
    exists (one missing is refused rather than made: a mistyped `--csv /tabels/x.csv` would otherwise leave new
    folders wherever it pointed, the file system's root included)."""
    from endo3r.export.staging import check_file_target, path_kind

    if path.is_dir():
        example = path / ("table.md" if flag == "--out" else "table.csv")
        raise ValueError(f"{flag} {path}: is a folder, expected the name of the file to write (e.g. {example})")
    if not path.parent.is_dir():
        # the nearest path above that is there: when it is a file, "create it first" cannot be done
        above = next(a for a in path.parents if os.path.lexists(a))
        if not above.is_dir():
            raise ValueError(
                f"{flag} {path}: {above} is {path_kind(above)}, expected a folder ({path.parent} holds the table)"
            )
        raise ValueError(f"{flag} {path}: no folder {path.parent} to write it in (does not exist); create it first")
    try:
        check_file_target(path, f"the {'Markdown' if flag == '--out' else 'CSV'} table")
    except ValueError as err:
        raise ValueError(f"{flag} {err}") from None


if __name__ == "__main__":
    from endo3r.cli import run_guarded

    sys.exit(run_guarded(lambda: main(sys.argv[1:]), PROG))  # as `endo3r report` ends
