"""The eval's `next:` line names the out= folder it wrote, also for several runs: it suggested `report
outputs/eval/*` whatever out= was, a folder that need not hold this run (or exist). Its commands are safe to paste:
the other runs' folders were a `<other_out>` placeholder, which a shell reads as an input redirection."""

from __future__ import annotations

import shlex
from pathlib import Path

from endo3r.cli import next_command
from endo3r.data.layouts import write_layout
from endo3r.data.synthetic import SyntheticConfig, generate
from endo3r.evaluation import evaluate
from endo3r.evaluation.evaluate import _with_runs_beside


def _commands(hint: str) -> list[str]:
    """The commands of a hint, each checked to hold no shell redirection, pipe or separator once pasted."""
    commands = hint.split("`")[1::2]
    for command in commands:
        # unquoted, `<`, `>`, `|`, `;` and `&` come out as words of their own; quoted they stay inside a word
        words = shlex.shlex(command, posix=True, punctuation_chars=True)
        assert not any(set(w) <= set("<>|;&") for w in words), command
    return commands


def test_the_runs_beside_are_out_s_parent_only_inside_the_eval_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert _commands(_with_runs_beside(Path("outputs/eval/hamlyn_w"))) == [next_command("report", "outputs/eval")]
    inside = tmp_path / "outputs" / "eval" / "abl" / "0"
    assert _commands(_with_runs_beside(inside)) == [next_command("report", str(inside.parent))]
    # report would search all of the parent (a data disk: out=/data/ev_scared suggested `report /data`; the working
    # folder's caches and runs) for summaries: out, and the other runs' folders asked for in words
    outs = (Path("ev"), Path("../ev"), tmp_path.parent / "ev", tmp_path / "abl" / "0", Path("/data/ev_scared"))
    for out in (*outs, Path("outputs/ev")):  # outputs/ev: beside the eval folder, not in it
        hint = _with_runs_beside(out)
        assert _commands(hint) == [next_command("report", str(out))], hint
        assert hint.endswith(f"with your other runs' out= folders added after {out}"), hint


def test_the_next_line_names_the_out_folder_and_a_hamlyn_run_has_no_pose_table(tmp_path, capsys):
    clip = generate(SyntheticConfig(num_frames=3, width=64, height=48, rig="rectified", texture_face_px=32, seed=6))
    write_layout(clip, "hamlyn", tmp_path / "raw", index=1)
    out = tmp_path / "evals" / "ev"
    evaluate.main(
        ["dataset=hamlyn", f"root={tmp_path / 'raw'}", "random_init=true", "model=tiny", "flow=null", f"out={out}"]
    )
    printed = capsys.readouterr().out
    nxt = next(line for line in printed.splitlines() if line.startswith("next:"))
    # the command's form (make / endo3r / python -m) is next_command's; the folders it ends with are this run's
    one, several = nxt.split("`")[1::2]
    ends = (f" {out}", f"={out}")  # `python -m ... report <out>` or `make report ARGS=<out>` (a clone's own .venv)
    assert one.endswith(ends) and "report" in several and "outputs/eval" not in nxt
    assert several == one and "other runs' out= folders" in nxt, nxt  # not all of tmp_path/evals
    _commands(nxt)
    assert "### Pose" not in printed and "Pose: not scored, no sequence has ground-truth poses" in printed
