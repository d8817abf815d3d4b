"""Data-preparation algorithms: rectification, stereo depth, optical flow, video-depth pseudo-labels.

Pure library code with no knowledge of the stage engine; the wrappers in `stages/` call these. Modules are
imported on demand (`from endo3r.backends.optical_flow import make_flow_backend`) so that importing the package
does not pull in torch or transformers.

Learned backends always load real local files (nothing is downloaded); a configured file that is missing raises
`WeightsNotFoundError` at construction time, naming the file and where it comes from.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["WeightsNotFoundError", "require_weights_file"]


class WeightsNotFoundError(FileNotFoundError):
    """A learned backend was configured with a weights file or model directory that does not exist."""


def require_weights_file(path: str | Path, what: str, source: str, *, directory: bool = False) -> Path:
    """Return `path` as a Path, or raise `WeightsNotFoundError` if it is missing.

    Args:
        path: configured location of the weights file (or model directory when `directory`).
        what: what the file is, e.g. "RAFT state_dict (.pth)".
        source: where a user obtains it, e.g. a download URL or the export command.
        directory: expect a directory instead of a regular file.

    Returns:
        The resolved path.
    """
    p = Path(path).expanduser()
    ok = p.is_dir() if directory else p.is_file()
    if not ok:
        kind = "directory" if directory else "file"
        raise WeightsNotFoundError(f"{what}: {kind} '{p}' does not exist. It comes from: {source}")
    return p
