"""The synthetic dataset before its raw root is rendered: `prepare --dry-run` and `status` say it will be rendered
(and write nothing), and Ctrl-C during the rendering is one line with the resume command, after which a rerun
renders only the missing sequences."""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
from _prepare_overrides import synthetic_overrides

REPO = Path(__file__).resolve().parents[2]
FRAMES, W, H = 3, 80, 64


def overrides(raw: Path, cache: Path) -> list[str]:
    """The real configs with a tiny generated dataset (2 sequences of 3 frames at 80x64)."""
    return synthetic_overrides(raw, cache, FRAMES, W, H, "progress=false")


def pipeline_cli(*argv: str, code: str = "") -> subprocess.CompletedProcess:
    """`python -m pipeline ARGV` in a fresh process (what `make prepare-data` runs), after running `code`."""
    script = f"import sys\n{code}\nfrom pipeline.cli import main\nsys.exit(main(sys.argv[1:]))\n"
    return subprocess.run(
        [sys.executable, "-c", script, *argv], cwd=REPO, capture_output=True, text=True, timeout=120, check=False
    )


STAGES = ("rectify", "stereo_depth", "optical_flow", "video_depth", "pack")


def test_dry_run_of_an_unrendered_root_says_it_will_be_rendered_and_writes_nothing(tmp_path):
    raw, cache = tmp_path / "raw" / "synthetic", tmp_path / "cache"
    res = pipeline_cli("prepare", *overrides(raw, cache), "--dry-run")
    assert res.returncode == 0, res.stdout + res.stderr
    out = res.stdout
    will = f"dataset synthetic: the raw data will be rendered first: 2 sequences x {FRAMES} frames ({W}x{H}) into {raw}"
    assert will in out.splitlines()
    for stage in STAGES:  # unit count from the generate config: 2 seeds, nothing else in the root
        assert f"{stage}[synthetic] would run 2 unit(s) once the raw data is rendered (key known then)" in out
    assert "FAILED" not in out + res.stderr and "Traceback" not in res.stderr
    assert not raw.exists() and not cache.exists() and list(tmp_path.iterdir()) == []


def test_status_of_an_unrendered_root_says_not_rendered_yet(tmp_path):
    raw, cache = tmp_path / "raw" / "synthetic", tmp_path / "cache"
    res = pipeline_cli("status", *overrides(raw, cache))
    assert res.returncode == 0, res.stdout + res.stderr
    lines = res.stdout.splitlines()
    row = next(line for line in lines if line.startswith("synthetic "))
    assert row.split()[1:] == ["missing", "(not", "rendered", "yet)"] * len(STAGES)
    expected = f"note: dataset synthetic: not rendered yet; prepare does that first: 2 sequences x {FRAMES} frames"
    assert any(line.startswith(expected) and line.endswith(f"into {raw}") for line in lines), lines
    assert "error" not in res.stdout + res.stderr and not raw.exists() and not cache.exists()


# Renders seed 0 for real; seed 1 is rendered, saved whole to REFERENCE (what an uninterrupted render writes), then
# interrupted inside its npz write with part of the archive on disk.
INTERRUPT_SECOND = textwrap.dedent(
    """
    import numpy as np
    import stages
    from endo3r.data import synthetic

    real_render, real_savez = stages.render_sequence, np.savez_compressed

    def half_written(file, **arrays):
        real_savez(REFERENCE, **arrays)
        real_savez(file, **dict(list(arrays.items())[:2]))
        raise KeyboardInterrupt

    def render(root, seed, gen, progress=True):
        if seed >= 1:
            synthetic.np.savez_compressed = half_written
        return real_render(root, seed, gen, progress=progress)

    stages.render_sequence = render
    """
)


def test_ctrl_c_while_rendering_is_one_line_and_a_rerun_renders_only_what_is_missing(tmp_path):
    raw, cache = tmp_path / "raw" / "synthetic", tmp_path / "cache"
    args = overrides(raw, cache)
    reference = tmp_path / "reference_0001.npz"
    res = pipeline_cli("prepare", *args, code=f"REFERENCE = {str(reference)!r}\n{INTERRUPT_SECOND}")
    assert res.returncode == 130, res.stdout + res.stderr
    assert "Traceback" not in res.stderr
    # progress=false reaches the renderer: stderr holds the one line and no frame bar
    (line,) = [x for x in res.stderr.replace("\r", "\n").splitlines() if x.strip()]
    assert line.startswith("interrupted: finished units are kept; to resume: ")
    resume = shlex.split(line.split("to resume: ", 1)[1])
    assert resume[1:] == ["-m", "pipeline", "prepare", *args]
    # nothing half-written under a final name: the first sequence whole, no trace of the second
    assert sorted(p.name for p in raw.iterdir()) == [".render.lock", "generate.json", "sequence_0000.npz"]
    first = raw / "sequence_0000.npz"
    before = (first.stat().st_ino, first.stat().st_mtime_ns)

    # what is left to do is told as such, without rendering
    res = pipeline_cli("prepare", *args, "--dry-run")
    assert res.returncode == 0 and "FAILED" not in res.stdout, res.stdout + res.stderr
    assert f"the raw data will be rendered first: 1 of 2 sequences x {FRAMES} frames ({W}x{H}) into {raw}" in res.stdout
    assert "rectify[synthetic] would run 2 unit(s)" in res.stdout
    assert sorted(p.name for p in raw.iterdir()) == [".render.lock", "generate.json", "sequence_0000.npz"]

    res = pipeline_cli("prepare", *args, "--only", "rectify")
    assert res.returncode == 0, res.stdout + res.stderr
    assert "(seed 0)" not in res.stdout and "rendering synthetic sequence 1 of 1 (seed 1)" in res.stdout
    assert (first.stat().st_ino, first.stat().st_mtime_ns) == before  # not rewritten
    assert sorted(p.name for p in raw.iterdir()) == [
        ".render.lock",
        "generate.json",
        "sequence_0000.npz",
        "sequence_0001.npz",
    ]
    assert "rectify[synthetic] done: 2 units" in res.stdout

    # the sequence rendered by the rerun is the one the interrupted render would have written
    with np.load(raw / "sequence_0001.npz") as got, np.load(reference) as want:
        assert sorted(got.files) == sorted(want.files) and got["left"].shape == (FRAMES, H, W, 3)
        for name in want.files:
            np.testing.assert_array_equal(got[name], want[name], err_msg=name)


def test_a_rendered_root_of_other_settings_is_one_error_note_not_cached(tmp_path, capsys):
    from pipeline.cli import main

    raw, cache = tmp_path / "raw" / "synthetic", tmp_path / "cache"
    raw.mkdir(parents=True)
    (raw / "generate.json").write_text(json.dumps({"frames": FRAMES + 1, "width": W, "height": H, "realism": {}}))
    for seed in (0, 1):  # every seed present: only the settings record differs
        (raw / f"sequence_{seed:04d}.npz").write_bytes(b"")
    assert main(["status", *overrides(raw, cache)]) == 0
    out = capsys.readouterr().out.splitlines()
    row = next(line for line in out if line.startswith("synthetic "))
    assert row.split()[1:] == ["error", "(see", "note)"] * len(STAGES)
    (note,) = [line for line in out if line.startswith("note: dataset synthetic: cannot be planned: ValueError: ")]
    assert f"rendered with {{'frames': {FRAMES + 1}" in note and "(changed: ['frames'])" in note
    # what `prepare` would refuse, a dry run does not call cached
    assert main(["prepare", *overrides(raw, cache), "--dry-run"]) == 1
    assert "FAILED rectify[synthetic]" in capsys.readouterr().out and not cache.exists()


def test_a_raw_root_below_a_file_is_named_not_promised_a_render(tmp_path, capsys):
    from pipeline.cli import main

    afile = tmp_path / "afile"
    afile.write_text("not a folder\n")
    raw = afile / "synthetic"  # what ENDO3R_RAW=<a file> gives
    assert main(["status", *overrides(raw, tmp_path / "cache")]) == 0
    out = capsys.readouterr().out
    assert f"source.root {raw}: {afile} is a file, expected a folder (check ENDO3R_RAW" in out
    assert "will be rendered" not in out and "prepare does that first" not in out
    assert main(["prepare", *overrides(raw, tmp_path / "cache"), "--dry-run"]) == 1
