"""Data-preparation algorithms: rectification, stereo depth, optical flow, video-depth pseudo-labels.

Pure library code with no knowledge of the stage engine; the wrappers in `stages/` call these. Modules are
imported on demand (`from endo3r.backends.optical_flow import make_flow_backend`) so that importing the package
does not pull in torch or transformers.

Learned backends always load real local files (nothing is downloaded); a configured file that is missing raises
`WeightsNotFoundError` at construction time, naming the file and where it comes from.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["WeightsNotFoundError", "backend_params", "require_weights_file"]


class WeightsNotFoundError(FileNotFoundError):
    """A learned backend was configured with a weights file or model directory that does not exist."""


def backend_params(cls: type, kw: dict, what: str):
    """`cls(**kw)` for a backend's params dataclass, with a ValueError naming unknown keys and the valid ones (the
    dataclass's TypeError would reach a user as a traceback).

    Args:
        cls: the params dataclass (e.g. `DISParams`).
        kw: the keyword arguments, e.g. a command line's `flow_params`.
        what: how the caller names them in the message, e.g. "flow_params of the dis backend".
    """
    import dataclasses

    valid = [f.name for f in dataclasses.fields(cls)]
    bad = sorted(set(kw) - set(valid))
    if bad:
        raise ValueError(f"{what}: unknown key(s) {bad}; valid keys: {valid}")
    return cls(**kw)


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
