"""Command line: `python -m pipeline prepare|status|gc [key=value ...] [flags]`."""

from __future__ import annotations

import argparse
import errno
import logging
import os
import shlex
import sys
from collections.abc import Mapping
from pathlib import Path

from pipeline import stop
from pipeline.config import PrepareConfig, compose, did_you_mean, select_datasets
from pipeline.history import compose_invocation, history_path, last_invocation, record_invocation, strip_mix
from pipeline.pool import enable_faulthandler
from pipeline.runner import WOULD_RUN, PrepareResult, RunOptions, prepare, summary
from pipeline.status import (
    collect_status,
    damage_notes,
    dataset_notes,
    format_notes,
    format_table,
    mark_recorded,
    reuse_notes,
    started_notes,
)
from pipeline.store import NOT_WRITABLE

log = logging.getLogger(__name__)


def parse_shard(text: str) -> tuple[int, int]:
    """`I/N` -> (I, N), with 0 <= I < N."""
    try:
        i_s, n_s = text.split("/")
        i, n = int(i_s), int(n_s)
    except ValueError:
        raise ValueError(f"--shard {text!r}: expected I/N, e.g. 0/4") from None
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"--shard {text!r}: expected 0 <= I < N")
    return i, n


def shard_from_env(env: Mapping[str, str]) -> tuple[int, int] | None:
    """The shard of a SLURM array task: its position in the array, (ID - MIN) / STEP, of SLURM_ARRAY_TASK_COUNT.

    A stepped array (`--array=1-7:2`) numbers its tasks 1, 3, 5, 7: the step must be divided out, or shards are
    skipped and others run twice. An array whose IDs are not evenly stepped (`--array=0,1,5`) cannot be mapped onto
    I/N and is refused (pass --shard I/N explicitly). None outside an array.

    Raises:
        ValueError: incomplete or inconsistent SLURM variables, naming them.
    """
    if "SLURM_ARRAY_TASK_ID" not in env:
        return None
    names = ("SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_COUNT", "SLURM_ARRAY_TASK_MIN", "SLURM_ARRAY_TASK_MAX")
    seen = {k: env[k] for k in (*names, "SLURM_ARRAY_TASK_STEP") if k in env}
    try:
        tid = int(env["SLURM_ARRAY_TASK_ID"])
        count = int(env["SLURM_ARRAY_TASK_COUNT"])
        first = int(env.get("SLURM_ARRAY_TASK_MIN", "0"))
        step = int(env.get("SLURM_ARRAY_TASK_STEP", "1"))
        last = int(env["SLURM_ARRAY_TASK_MAX"]) if "SLURM_ARRAY_TASK_MAX" in env else first + step * (count - 1)
    except (KeyError, ValueError) as e:
        raise ValueError(f"SLURM array variables are incomplete or not integers ({e!r}; got {seen})") from e
    offset = tid - first
    if step < 1 or count < 1 or offset < 0 or offset % step or last - first != step * (count - 1):
        raise ValueError(
            f"SLURM array variables {seen} do not describe an evenly stepped array (--array=A-B or A-B:S) containing "
            "this task; pass --shard I/N explicitly"
        )
    return offset // step, count


def resume_command(argv: list[str]) -> str:
    """The command that resumes: the original one without --force / --from, which would discard finished units
    (the forced stages' old outputs are already gone, so a plain rerun recomputes them), and without --dry-run,
    which would resume nothing."""
    kept, skip_next = [], False
    for a in argv:
        if skip_next:
            skip_next = False
            continue
        if a in ("--force", "--dry-run") or a.startswith("--from="):
            continue
        if a == "--from":
            skip_next = True
            continue
        kept.append(a)
    return command_line(kept)


def command_line(argv: list[str]) -> str:
    """`python -m pipeline <argv>` as a shell line, with this interpreter (relative when below the cwd)."""
    exe = sys.executable
    try:
        rel = os.path.relpath(exe)
        if not rel.startswith(".."):
            exe = rel
    except ValueError:
        pass
    return shlex.join([exe, "-m", "pipeline", *argv])


def interrupted_line(argv: list[str], dry_run: bool = False, how: str = "interrupted") -> str:
    """The one line Ctrl-C (or SIGTERM: `how`) prints: what is kept and the command that goes on (`resume_command`
    for a prepare that writes; the same command again for a dry run, status and gc, which have nothing to resume)."""
    if argv[0] == "prepare" and not dry_run:
        # finished units keep their records, unfinished ones stay in .partial folders and raw data made so far
        # (rendered synthetic sequences) is complete under its final names, so a rerun resumes
        return f"{how}: finished units are kept; to resume: {resume_command(argv)}"
    written = "" if argv[0] == "gc" else " (nothing was written)"  # gc --yes may have deleted some folders
    return f"{how}{written}; to run it again: {command_line(argv)}"


def _gc(configs_dir: Path, overrides: list[str], yes: bool) -> int:
    from pipeline.gc import delete, find_garbage

    garbage = find_garbage(configs_dir, overrides)
    n = len(garbage.invocations)
    print(
        f"kept: the keys of every mix in {configs_dir / 'mixes'} and of {n} recorded invocation(s) in {garbage.history}"
    )
    for inv in garbage.invocations:
        print(f"  {inv}")
    for reason in garbage.skipped:
        print(f"kept (keys unknown): {reason}")
    for reason in garbage.unmade:
        # its folders are then judged by the other compositions alone (none reaching the stage: all kept)
        print(f"no key of it reached (raw data not made yet, so no folder holds its fingerprint): {reason}")
    for folder in garbage.reusable:
        print(f"kept (the next prepare reuses its unchanged units; it goes once that key is finished): {folder}")
    if garbage.uncached:
        # keys unknown too, but with nothing cached there is nothing to keep: one line, not one reason per dataset
        names = ", ".join(garbage.uncached)
        print(f"{len(garbage.uncached)} dataset(s) of recorded mixes have no cache folders (nothing to keep): {names}")
    if not yes:
        for folder in garbage.folders:
            print(f"unreachable {folder}")
    size = garbage.bytes() / 1e9
    if yes:
        done = delete(garbage)  # printed after, so a folder left alone (in use) is never announced as deleted
        for folder in done.folders:
            print(f"deleted {folder}")
        for line in done.in_use:
            print(f"kept (in use): {line}")
        if done.in_use:
            print(
                f"deleted {len(done.folders)} of {len(garbage.folders)} folder(s) (found {size:.2f} GB); "
                f"{len(done.in_use)} in use by a running process were kept: rerun gc --yes when it has finished"
            )
        else:
            print(f"deleted {len(done.folders)} folder(s), {size:.2f} GB")
    else:
        print(f"{len(garbage.folders)} folder(s), {size:.2f} GB unreachable; rerun with --yes to delete them")
    return 0


def _record(cfg: PrepareConfig, overrides: list[str]) -> None:
    """Record the prepare in the cache root's history once a dataset has planned, before anything is written, so gc
    keeps even the partial folders of an interrupted run of these overrides (a prepare that plans nothing, such as
    one with a misspelt backend, is not recorded: it wrote nothing to keep). A cache this user cannot write only
    gets a warning here: with everything cached the prepare writes nothing else, and if it has work to do it fails
    on its first write, in one line."""
    try:
        record_invocation(cfg.cache_root, cfg.mix, overrides, env=cfg.env_read, configs_dir=cfg.configs_dir)
    except OSError as e:
        if e.errno not in NOT_WRITABLE:
            raise
        why = "read-only file system at" if e.errno == errno.EROFS else "permission denied on"
        log.warning(
            "warning: this prepare could not be recorded in %s (%s %s), so gc will not know its overrides; going on "
            "(a stage with work to do fails on its first write)",
            history_path(cfg.cache_root), why, e.filename or "a file",
        )  # fmt: skip


def permission_line(err: OSError) -> str:
    """One line for a folder this user may not write (or a read-only filesystem): which file, and what to do."""
    where = err.filename or "a file"
    if err.errno == errno.EROFS:
        return (
            f"read-only file system at {where}: mount it writable, or pass cache_root=<a folder you can write> "
            "(status only reads)"
        )
    return (
        f"permission denied on {where}: that folder is not writable by this user; run as a user who can write it, "
        "or pass cache_root=<a folder you can write> (status only reads)"
    )


def _status(cfg: PrepareConfig, args: argparse.Namespace) -> int:
    """Print the status table of `cfg`, or with --last of the mix's last recorded prepare, with footnotes for
    stages cached under a recorded invocation's overrides."""
    overrides = list(args.overrides)  # what composed the rows: the prepare of a damage note needs the same
    if args.last:
        # The recorded overrides define the keys; anything else given here would silently describe another state.
        extra = [o for o in strip_mix(args.overrides) if not o.startswith("cache_root=")]
        if extra:
            raise ValueError(
                f"status --last shows the recorded prepare's own overrides, so it takes only mix= and cache_root=; "
                f"got {extra} (drop them, or run status without --last)"
            )
        inv = last_invocation(cfg.cache_root, cfg.mix)
        cfg, moved = compose_invocation(inv, cfg.configs_dir, cfg.cache_root)
        overrides = [f"mix={inv.mix}", *inv.overrides, *([f"cache_root={cfg.cache_root}"] if moved else [])]
        if args.datasets:
            cfg = select_datasets(cfg, [d.strip() for d in args.datasets.split(",") if d.strip()])
        shown = shlex.join(inv.overrides) if inv.overrides else "none"
        when = inv.time or "no time"
        print(f"under the overrides of the last recorded prepare of mix {inv.mix} ({when}, history line {inv.line}):")
        print(f"  {shown}")
    rows = collect_status(cfg, verify=args.verify)
    problems = mark_recorded(cfg, rows, verify=args.verify)
    print(format_table(rows))
    configs = ["--configs-dir", args.configs_dir] if args.configs_dir != "configs" else []
    # a damage only a rehash found (status --verify) is only redone by a prepare that rehashes too, and a footnote's
    # state checked with a rehash is only seen again by a status that rehashes
    verify = ["--verify"] if args.verify else []
    cmd = ["status", *configs, *(["--datasets", args.datasets] if args.datasets else []), *verify]
    for line in format_notes(rows, shlex.split(resume_command(cmd)), strict_code=cfg.strict_code):
        print(line)
    for line in damage_notes(rows, shlex.split(command_line(["prepare", *configs, *overrides, *verify]))):
        print(f"note: {line}")
    for line in started_notes(rows):
        print(f"note: {line}")
    for p in problems:
        print(f"note: {p}")
    for line in dataset_notes(rows):
        print(f"note: {line}")
    for line in reuse_notes(rows):
        print(f"note: {line}")
    print(f"cache: {cfg.cache_root}")
    return 0


def dry_run_reasons(cfg: PrepareConfig, result: PrepareResult, forced: bool = False) -> list[str]:
    """Why each stage a dry run would run would run: the cell `status` shows for it (`stale (scale: 1 -> 2)`,
    `partial 2/4`, `missing`), from the same functions, so both always say the same. Reads only.

    Args:
        cfg: the composition the dry run planned.
        result: its outcomes.
        forced: it was given --force or --from (a stage cached at its key runs because it was selected then).

    Returns:
        One line per (dataset, stage) the dry run would run, e.g. `count[alpha]: stale (scale: 1 -> 2)`.
    """
    todo = [o for o in result.outcomes if o.state == WOULD_RUN]
    if not todo:
        return []
    rows = collect_status(cfg)
    # as status does: a stale row's reason then names what differs from the recorded prepare it is cached under
    # (where that prepare keys code as this one does, `StageStatus.reason_recorded`)
    mark_recorded(cfg, rows)
    by_cell = {(r.dataset, r.stage): r for r in rows}
    out = []
    for o in todo:
        row = by_cell.get((o.dataset, o.stage))
        if row is None:
            why = "not in the status table"
        elif row.state == "cached" and forced:
            why = "cached; recomputed because --force / --from selects it"
        elif row.state == "cached":  # the runner runs a stage after inputs that are not finished yet
            why = "cached; would run after its inputs, which are not finished"
        else:
            why = row.cell
            if row.cached_under is not None and row.reason_recorded:
                inv = row.cached_under.invocation
                # status's footnote: the key of that recorded prepare is cached, and the reason compares with it
                why += f" (compared with the cached output of the prepare recorded at history line {inv.line})"
        out.append(f"{o.stage}[{o.dataset}]: {why}")
    return out


def _parser(command: str, prog: str | None = None) -> argparse.ArgumentParser:
    # no abbreviations (`--onl`): the resume line rewrites `--only` / `--from` by their full names
    prog = prog or f"python -m pipeline {command}"
    p = argparse.ArgumentParser(prog=prog, description=COMMANDS[command], allow_abbrev=False)
    p.add_argument("overrides", nargs="*", help="config overrides key=value, e.g. mix=synthetic workers=2")
    p.add_argument("--configs-dir", default="configs", help="folder holding prepare.yaml (default: configs)")
    p.add_argument(
        "--strict-code",
        action="store_true",
        help="shorthand for strict_code=true: keys also hold the sha256 of each stage's code modules",
    )
    if command in ("prepare", "status"):
        p.add_argument("--datasets", help="comma-separated datasets of the mix to work on (default: all of them)")
    if command == "status":
        p.add_argument(
            "--verify",
            action="store_true",
            help="rehash every finished output (sha256, as prepare --verify) instead of checking sizes only; reads all",
        )
        p.add_argument(
            "--last",
            action="store_true",
            help="show the state under the overrides of the mix's last recorded prepare (<cache_root>/"
            ".prepare_history.jsonl), printing them; takes no other overrides than mix= and cache_root=",
        )
    if command == "gc":
        p.add_argument("--yes", action="store_true", help="delete what was found (without it: only list)")
    if command == "prepare":
        p.add_argument("--only", help="comma-separated stages to run (others are only read)")
        p.add_argument("--from", dest="from_", help="run this stage and everything downstream of it, recomputing them")
        p.add_argument("--force", action="store_true", help="recompute the selected stages even if cached")
        p.add_argument("--dry-run", action="store_true", help="print what would run; write nothing")
        p.add_argument("--verify", action="store_true", help="rehash recorded files instead of checking sizes only")
        p.add_argument(
            "--no-reuse",
            action="store_true",
            help="run every unit of a stage whose key changed, instead of hard-linking the units whose own inputs "
            "are unchanged from an older key's folder",
        )
        p.add_argument("--workers", type=int, help="processes per stage (overrides workers=)")
        p.add_argument("--shard", help="I/N: run units whose index %% N == I (default: SLURM array variables)")
        p.add_argument(
            "--wait-shards",
            type=float,
            default=0.0,
            metavar="SECONDS",
            help="sharded: at each stage, wait up to this long for the other shards, then go on to the next stage "
            "(default 0: stop; rerun to advance)",
        )
    return p


COMMANDS = {
    "prepare": "Run every data-preparation stage the mix needs (cached, resumable).",
    "status": "Dataset x stage table: cached / partial k/n / stale / missing; a footnote names the recorded prepare "
    "invocation (<cache_root>/.prepare_history.jsonl) under whose overrides a stage that is not cached here is.",
    "gc": "List (and with --yes delete) cache folders of old keys that no mix in configs/mixes and no recorded "
    "prepare invocation (<cache_root>/.prepare_history.jsonl; delete lines to forget them) reaches.",
}
USAGE = "usage: python -m pipeline {prepare,status,gc} [key=value ...] [flags]   (-h after a command for its flags)"


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Entry point; returns the exit status (0 ok, 1 something failed, 2 bad config or arguments, 130 / 143
    interrupted by Ctrl-C / SIGTERM). `prog` is the command as its usage and error lines name it (a front end's
    `endo3r prepare`); None: `python -m pipeline <command>`."""
    argv = list(sys.argv[1:] if argv is None else argv)
    # a prepare's units may import pycolmap (Endomapper's COLMAP models, rectify's undistortion), whose import would
    # replace this handler: it is imported first there; status and gc never import it
    with stop.sigterm_as_ctrl_c(import_pycolmap=argv[:1] == ["prepare"]):
        return _main(argv, prog)


def _main(argv: list[str] | None, prog: str | None = None) -> int:
    enable_faulthandler()  # a unit segfaulting in this process (workers: 1) then at least shows where it was
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        hint = did_you_mean(argv[0], COMMANDS) if argv else ""
        if hint:
            print(f"unknown command {argv[0]!r}{hint}", file=sys.stderr)
        print(USAGE, file=sys.stderr)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    prog = prog or f"python -m pipeline {argv[0]}"  # one name for the usage and the error lines
    args = _parser(argv[0], prog).parse_intermixed_args(argv[1:])
    args.command = argv[0]
    if args.strict_code:  # last, so the flag wins over a strict_code=false given beside it
        args.overrides = [*args.overrides, "strict_code=true"]
    root = logging.getLogger()
    if not root.handlers:  # leave handlers a host (pytest, a notebook) installed alone
        logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)
    elif root.level > logging.INFO or root.level == logging.NOTSET:
        root.setLevel(logging.INFO)
    try:
        cfg = compose(Path(args.configs_dir), args.overrides)
        if getattr(args, "datasets", None):
            cfg = select_datasets(cfg, [d.strip() for d in args.datasets.split(",") if d.strip()])
        if args.command == "gc":
            return _gc(Path(args.configs_dir), args.overrides, args.yes)
        if args.command == "status":
            return _status(cfg, args)
        if args.workers is not None and args.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {args.workers}")
        if not args.wait_shards >= 0:  # also NaN, which no deadline compares with
            raise ValueError(f"--wait-shards must be a number of seconds >= 0 (0: do not wait), got {args.wait_shards}")
        shard = parse_shard(args.shard) if args.shard else shard_from_env(os.environ)
        opts = RunOptions(
            only=args.only.split(",") if args.only else None,
            from_=args.from_,
            force=args.force,
            dry_run=args.dry_run,
            verify=args.verify,
            shard=shard,
            workers=args.workers,
            wait_shards=args.wait_shards,
            resume_cmd=resume_command(argv),
            reuse=not args.no_reuse,
            on_planned=None if args.dry_run else lambda: _record(cfg, args.overrides),
        )
        if shard is not None:
            log.info("shard %d/%d", *shard)
        result = prepare(cfg, opts)
        reasons = dry_run_reasons(cfg, result, forced=args.force or bool(args.from_)) if args.dry_run else []
    except ValueError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a cache (or configs) folder of another user or read-only: one line, as `endo3r`
        if e.errno not in NOT_WRITABLE:
            raise
        print(f"{prog}: error: {permission_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:  # Ctrl-C is how a user stops a command, not a bug: one line, no traceback
        how = "terminated (SIGTERM)" if isinstance(e, stop.Terminated) else "interrupted"
        print(interrupted_line(argv, getattr(args, "dry_run", False), how), file=sys.stderr)
        return 143 if isinstance(e, stop.Terminated) else 130
    for line in summary(result, opts.resume_cmd):
        print(line)
    if args.dry_run:
        if reasons:
            print("would run, and why (as status says it):")
            for line in reasons:
                print(f"  {line}")
        print("dry run: nothing was written")
    return 0 if result.ok else 1
