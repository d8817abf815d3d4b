"""`endo3r.reconstruct` keeps its public names after the split into `endo3r.frames`, `endo3r.export.writer` and
`endo3r.options`: user code and the README import them from there, and `python -m endo3r.reconstruct` still runs."""

import subprocess
import sys
from pathlib import Path

import endo3r.export.writer as writer
import endo3r.frames as frames
import endo3r.options as options
import endo3r.reconstruct as reconstruct

REPO = Path(__file__).resolve().parents[1]
HOMES = {
    frames: ["IMAGE_SUFFIXES", "STREAM_PREFIXES", "fit_image", "iter_frames", "source_fps"],
    writer: ["ResultWriter", "save_results"],
    options: ["AMP_DTYPES", "ReconstructorOptions", "build_reconstructor", "load_model", "parse_options"],
    reconstruct: ["FrameResult", "Reconstructor", "ReconstructConfig", "main"],
}


def test_every_public_name_is_the_object_of_its_home_module():
    for home, names in HOMES.items():
        if home is not reconstruct:  # the names it always had live on in their new home (which may add more)
            assert set(names) <= set(home.__all__), home.__name__
        for name in names:
            assert getattr(reconstruct, name) is getattr(home, name), f"endo3r.reconstruct.{name}"
    assert sorted(reconstruct.__all__) == sorted(n for names in HOMES.values() for n in names)


def test_cli_schema_still_extends_the_shared_options():
    assert issubclass(reconstruct.ReconstructConfig, options.ReconstructorOptions)


def test_module_entry_runs_and_names_the_missing_input():
    proc = subprocess.run(
        [sys.executable, "-m", "endo3r.reconstruct", "random_init=true", "model=tiny"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0
    assert "endo3r.reconstruct" in proc.stderr and "input" in proc.stderr, proc.stderr[-2000:]
