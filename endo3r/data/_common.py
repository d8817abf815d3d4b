"""Helpers shared by the raw-dataset adapters: typed options, file checks, image reading, rigid-pose maths.

Everything that touches raw files raises `DataError` naming the file (and frame) and what was expected;
configuration mistakes (unknown option keys, wrong option types) raise `ValueError`.
"""

from __future__ import annotations

import dataclasses
import io
import logging
import re
import shutil
import tarfile
import tempfile
import types
import typing
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path, PurePosixPath
from typing import Any, TypeVar

import cv2
import numpy as np
import tifffile

from endo3r.data.schema import DataError

log = logging.getLogger(__name__)

OptionsT = TypeVar("OptionsT")

_ID_UNSAFE = re.compile(r"[^A-Za-z0-9_-]+")


def parse_options(cls: type[OptionsT], options: Mapping[str, Any] | OptionsT | None, adapter: str) -> OptionsT:
    """Build an adapter's Options dataclass from a plain mapping, checking keys and value types.

    Args:
        cls: the adapter's Options dataclass.
        options: a mapping of field name -> value (e.g. `source.options` of a dataset yaml), an
            instance of `cls`, or None for the defaults.
        adapter: adapter name, used in error messages.

    Returns:
        An instance of `cls`.

    Raises:
        ValueError: on an unknown key (the message lists the valid ones) or a value of the wrong type.
    """
    if options is None:
        return cls()
    if isinstance(options, cls):
        return options
    if not isinstance(options, Mapping):
        raise ValueError(f"{adapter}: options must be a mapping, got {type(options).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(options) - set(fields))
    if unknown:
        raise ValueError(f"{adapter}: unknown option(s) {unknown}; valid options are {sorted(fields)}")
    hints = typing.get_type_hints(cls)
    values = {}
    for key, value in options.items():
        values[key] = _coerce(value, hints[key], f"{adapter}.options.{key}")
    return cls(**values)


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """Check `value` against a simple type hint (str/int/float/bool, list/tuple of those, `X | None`)."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except ValueError as err:
                errors.append(str(err))
        raise ValueError(errors[0] if errors else f"{where}: unexpected value {value!r}")
    if origin in (list, tuple):
        if not isinstance(value, list | tuple):
            raise ValueError(f"{where}: expected a list, got {value!r}")
        args = [a for a in typing.get_args(hint) if a is not Ellipsis]
        item = args[0] if args else Any
        items = [_coerce(v, item, where) for v in value]
        return origin(items)
    if hint is Any:
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true/false, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ValueError(f"{where}: expected a string, got {value!r}")
        return value
    return value


BASELINE_RANGE_MM: tuple[float, float] = (1.0, 30.0)
"""Plausible stereo baselines (mm) of surgical stereo endoscopes, the default of every real-data stereo adapter's
`baseline_range_mm` option. Rigs that fit a trocar have baselines of a few mm (da Vinci ~4-5.5 mm, Hamlyn's
rectified pairs ~5.3 mm; no such rig is wider than its ~10-15 mm shaft), so a wide margin either side still tells
a calibration in millimetres from one in metres (0.004) or centimetres (0.4), which would make every stereo depth
1000x or 10x too small."""


@dataclasses.dataclass
class StereoBaselineOptions:
    """The option every real-data stereo adapter's `Options` shares (subclass it): the plausible baseline range."""

    baseline_range_mm: list[float] = dataclasses.field(default_factory=lambda: list(BASELINE_RANGE_MM))
    """(min, max) stereo baseline (mm) accepted from a sequence's calibration (the file or option the adapter's
    docstring names); outside it the value is taken to be in other units (metres, cm) and rejected. Widen it only for
    a rig that really has such a baseline."""


def baseline_option_key(adapter: str) -> str:
    """How messages name adapter `adapter`'s `baseline_range_mm` option, where a user widens it."""
    return f"source.options.baseline_range_mm (adapter {adapter})"


def check_baseline_mm(
    value: float, file: Path | str, option_key: str, valid_range: tuple[float, float] = BASELINE_RANGE_MM
) -> float:
    """Check a stereo baseline read from a calibration file against a plausible range for surgical endoscopes.

    Args:
        value: the baseline (|T| of the left -> right translation) as read, taken to be millimetres.
        file: the calibration file it came from (named in the error).
        option_key: the adapter option that widens the range, as the message names it (`baseline_option_key`).
        valid_range: (min, max) accepted baseline in mm, as `check_baseline_range` returns it (an adapter checks
            its option once, when it is built, and passes the result to every sequence's check).

    Returns:
        `value`, unchanged.

    Raises:
        DataError: the baseline is not finite or lies outside `valid_range`.
    """
    lo, hi = valid_range
    if not np.isfinite(value) or not lo <= value <= hi:
        raise DataError(
            f"{file}: stereo baseline {value!r} is outside {lo:g} .. {hi:g} mm, the plausible range for surgical "
            "stereo endoscopes; the calibration's translation T must be in mm (a value in metres or centimetres "
            f"gives depth 1000x or 10x too small). For a rig that really is outside it, set {option_key} to "
            "[min_mm, max_mm] in the dataset's yaml (or datasets.<id>.source.options.baseline_range_mm=[..] on the "
            "command line)"
        )
    return value


def check_baseline_range(valid_range: Any, option_key: str) -> tuple[float, float]:
    """(min, max) of a `baseline_range_mm` option, checked: two numbers with 0 <= min <= max; ValueError otherwise."""
    try:
        lo, hi = (float(v) for v in valid_range)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{option_key}: expected [min_mm, max_mm], got {valid_range!r}") from err
    if not (0.0 <= lo <= hi):
        raise ValueError(f"{option_key}: expected 0 <= min_mm <= max_mm, got {valid_range!r}")
    return lo, hi


def safe_id(*parts: str) -> str:
    """Join name parts into a sequence id usable as a file name (letters, digits, '_' and '-' only)."""
    joined = "_".join(p for p in parts if p)
    out = _ID_UNSAFE.sub("_", joined).strip("_")
    if not out:
        raise ValueError(f"cannot build a sequence id from {parts!r}")
    return out


def require_file(path: Path, what: str) -> Path:
    """Return `path` if it is a file, else raise DataError saying what was expected there."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: missing {what}")
    return path


def require_dir(path: Path, what: str) -> Path:
    """Return `path` if it is a directory, else raise DataError saying what was expected there."""
    path = Path(path)
    if not path.is_dir():
        raise DataError(f"{path}: missing {what} (expected a folder)")
    return path


# The last chunk of a PNG and the end-of-image marker of a JPEG. A file cut short (a copy or download interrupted)
# lacks them; other formats are not checked (their decoder fails on a short file, at its frame).
_SIGNATURES = {".png": b"\x89PNG\r\n\x1a\n", ".jpg": b"\xff\xd8", ".jpeg": b"\xff\xd8"}
_END_MARKERS = {".png": b"IEND", ".jpg": b"\xff\xd9", ".jpeg": b"\xff\xd9"}
_TAIL_BYTES = 4096  # writers may append a few bytes after the marker (a JPEG's trailer, PNG padding)


def decode_image(data: bytes, flags: int) -> np.ndarray | None:
    """`cv2.imdecode` of a file's bytes with `flags` (as `cv2.imread` takes them, EXIF orientation included); None
    where OpenCV cannot decode them, an empty file included (imdecode asserts on an empty buffer)."""
    if not data:
        return None
    return cv2.imdecode(np.frombuffer(data, np.uint8), flags)


def truncation(path: Path, data: bytes | None = None) -> str | None:
    """Why the PNG or JPEG `path` is truncated, or None (complete, another format, or not starting as its suffix's
    format: for the decoder to refuse). Reads the file's signature and its last 4 KiB (or looks at `data`, the
    file's bytes, where the caller has read them to decode them: the file is then not opened); only a file whose end
    marker is not there is decoded, to tell a cut-short file from one carrying more data after its image (a JPEG's
    appended video, say). Matters most for JPEG: OpenCV decodes a truncated one without an error, its missing rows
    grey, so a frame would silently feed the model half an image."""
    suffix = path.suffix.lower()
    if suffix not in _END_MARKERS:
        return None
    signature = _SIGNATURES[suffix]
    if data is not None:
        if data[: len(signature)] != signature:
            return None
        tail = data[-_TAIL_BYTES:]
    else:
        with open(path, "rb") as f:
            if f.read(len(signature)) != signature:
                return None
            size = f.seek(0, 2)
            f.seek(max(0, size - _TAIL_BYTES))
            tail = f.read()
    if _END_MARKERS[suffix] in tail:
        return None
    if data is None:  # rare (no end marker in the tail): the whole file, for the decoder
        data = path.read_bytes()
    if suffix == ".png":
        complete = decode_image(data, cv2.IMREAD_UNCHANGED) is not None  # libpng fails a short stream
    else:
        from PIL import Image  # Pillow, unlike OpenCV's libjpeg build, raises on a short JPEG

        try:
            with Image.open(io.BytesIO(data)) as image:
                image.load()
            complete = True
        except OSError:
            complete = False
    if complete:
        return None
    kind = "PNG" if suffix == ".png" else "JPEG"
    return f"truncated (the {kind} ends before its end-of-image marker: a copy or download cut short?)"


def read_image_rgb(path: Path, frame: int | None = None) -> np.ndarray:
    """Read a colour image file as RGB uint8 (H, W, 3); DataError if missing or undecodable."""
    where = f"{path}" if frame is None else f"{path} (frame {frame})"
    if not Path(path).is_file():
        raise DataError(f"{where}: missing image file")
    try:
        data = Path(path).read_bytes()  # once: the truncation check and the decoder both look at these bytes
    except OSError as err:
        raise DataError(f"{where}: cannot read image file ({err})") from err
    if (why := truncation(Path(path), data)) is not None:
        raise DataError(f"{where}: {why}")
    # The sensor's raster as stored: a dataset's calibration (K, stereo extrinsics) refers to it, so an EXIF
    # orientation tag (which OpenCV's decoder applies by default) must not rotate the pixels under it.
    bgr = decode_image(data, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if bgr is None:
        raise DataError(f"{where}: cannot decode image (expected a PNG/JPEG colour image)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def write_image_rgb(path: Path, image: np.ndarray, jpeg_quality: int = 95) -> None:
    """Write an RGB uint8 (H, W, 3) image; the format follows the suffix (.png lossless, .jpg lossy)."""
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if Path(path).suffix.lower() in (".jpg", ".jpeg") else []
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR), params):
        raise OSError(f"{path}: cv2.imwrite failed")


def read_tiff(data: bytes | Path, where: str) -> np.ndarray:
    """Decode a TIFF from a path or from bytes (an archive member); DataError naming `where` on failure."""
    try:
        if isinstance(data, bytes | bytearray):
            arr = tifffile.imread(io.BytesIO(data))
        else:
            arr = tifffile.imread(str(data))
    except FileNotFoundError as err:
        raise DataError(f"{where}: missing TIFF file") from err
    except Exception as err:  # tifffile raises many types for corrupt files
        raise DataError(f"{where}: cannot decode TIFF ({err})") from err
    if arr.size == 0:  # tifffile returns an empty array for a header without pages
        raise DataError(f"{where}: cannot decode TIFF (no image data)")
    return arr


def as_matrix(value: Any, shape: tuple[int, ...], where: str) -> np.ndarray:
    """Convert nested lists / arrays to float64 of `shape` (reshaping a flat list); DataError otherwise."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise DataError(f"{where}: expected numbers of shape {shape}, got {value!r}") from err
    if arr.size != int(np.prod(shape)):
        raise DataError(f"{where}: expected {int(np.prod(shape))} numbers (shape {shape}), got shape {arr.shape}")
    arr = arr.reshape(shape)
    if not np.all(np.isfinite(arr)):
        raise DataError(f"{where}: non-finite values in {arr.tolist()}")
    return arr


def check_K(K: Any, source: str, error: type[Exception] = ValueError, values: Any = None) -> np.ndarray:
    """`K` as a (3, 3) float64 pinhole intrinsics matrix: finite, with positive focal lengths and a last row
    [0, 0, 1] (no skew check: no caller reads K[0, 1]).

    Args:
        K: the matrix (nested lists or an array).
        source: where it came from (a file, an option key), named in the error.
        error: what to raise: ValueError for a configuration option or an output folder, `DataError` for a raw
            calibration file.
        values: the [fx, fy, cx, cy] that `K` was built from (`pinhole_K`): a message then shows those, as the
            user wrote them, rather than entries of a matrix they never wrote.

    Raises:
        `error`: not a 3x3 matrix of numbers, a non-finite entry, a focal length that is not positive (a zero focal
            would divide every unprojection by zero; a negative one mirrors the image) or another last row (a
            scaled homogeneous K: fx, fy, cx, cy read from it would be another camera).
    """
    try:
        M = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise error(f"{source}: expected a 3x3 matrix of numbers, got {K!r}") from err
    if M.shape != (3, 3):
        raise error(f"{source}: expected a 3x3 matrix, got shape {M.shape}")
    fx, fy = M[0, 0], M[1, 1]
    nonfinite = np.argwhere(~np.isfinite(M))
    if values is not None and (len(nonfinite) or not (fx > 0 and fy > 0)):
        shown = ", ".join(f"{float(v):g}" for v in values)
        raise error(
            f"{source}: expected [fx, fy, cx, cy] of finite numbers with positive focal lengths fx, fy, got [{shown}]"
        )
    if len(nonfinite):
        i, j = nonfinite[0]
        raise error(f"{source}: expected finite intrinsics, got K[{i}, {j}] = {M[i, j]}")
    if not (fx > 0 and fy > 0):
        raise error(f"{source}: expected positive focal lengths, got fx = K[0, 0] = {fx}, fy = K[1, 1] = {fy}")
    if not np.allclose(M[2], [0.0, 0.0, 1.0]):
        raise error(f"{source}: expected a last row [0, 0, 1], got {M[2].tolist()}")
    return M


def pinhole_K(values: Any, source: str, error: type[Exception] = ValueError) -> np.ndarray:
    """(3, 3) float64 pinhole intrinsics from [fx, fy, cx, cy] (pixels, no skew), checked by `check_K`.

    Args:
        values: the four numbers, as an option or a calibration file gives them.
        source: where they came from (an option key such as `hamlyn.options.K`, or a file), named in the error.
        error: what to raise: ValueError for a configuration option, `DataError` for a raw calibration file.

    Raises:
        `error`: not four numbers, a non-finite value, or a focal length that is not positive.
    """
    try:
        fx, fy, cx, cy = (float(v) for v in values)
    except (TypeError, ValueError) as err:
        raise error(f"{source}: expected [fx, fy, cx, cy], got {values!r}") from err
    return check_K([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], source, error, values=[fx, fy, cx, cy])


def check_rigid(T: np.ndarray, where: str, tol: float = 1e-4) -> np.ndarray:
    """Check a 4x4 rigid transform (orthonormal rotation, det +1, last row 0 0 0 1); DataError otherwise."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise DataError(f"{where}: expected a 4x4 rigid transform, got shape {T.shape}")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=tol):
        raise DataError(f"{where}: last row of the 4x4 transform is {T[3].tolist()}, expected [0, 0, 0, 1]")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=tol) or np.linalg.det(R) < 0:
        raise DataError(f"{where}: rotation part is not a proper rotation matrix: {R.tolist()}")
    return T


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform, exact for orthonormal rotations (no general matrix inverse)."""
    R = T[:3, :3]
    out = np.eye(4, dtype=np.float64)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def quat_to_rotation(q_xyzw: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> (3, 3) rotation matrix; the quaternion is normalised first."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"quaternion {q.tolist()} has zero or non-finite norm")
    x, y, z, w = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_quat(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix -> unit quaternion (x, y, z, w) with w >= 0 (Shepperd's branch choice)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    # Pick the largest of (w, x, y, z) to divide by, so the result stays accurate near 180 degrees.
    diag = np.array([tr, R[0, 0], R[1, 1], R[2, 2]])
    k = int(np.argmax(diag))
    if k == 0:
        s = np.sqrt(1.0 + tr) * 2
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4]
    elif k == 1:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif k == 2:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4, (R[1, 0] - R[0, 1]) / s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def frame_number(name: str | Path) -> int | None:
    """The frame number in a file name: the last digit run of its stem (`seq/frame_000123.png` -> 123), or None.

    Only the file's own stem counts, so digits in a folder part of the name (`run2/frame_7.png`) are ignored.
    """
    found = re.findall(r"\d+", PurePosixPath(str(name).replace("\\", "/")).stem)
    return int(found[-1]) if found else None


def sorted_by_number(paths: list[Path]) -> list[Path]:
    """Sort files by the last integer in their stem (`frame12.png` before `frame100.png`); others last by name."""

    def key(p: Path) -> tuple[int, int, str]:
        n = frame_number(p.name)
        return (0, n, p.name) if n is not None else (1, 0, p.name)

    return sorted(paths, key=key)


def natural_key(name: str) -> tuple:
    """Sort key comparing digit runs as numbers (`seq1/frame_2.png` before `seq1/frame_10.png`)."""
    return tuple((0, int(part), "") if part.isdigit() else (1, 0, part) for part in re.split(r"(\d+)", name) if part)


def is_hidden(path: Path) -> bool:
    """True for dot files such as `.DS_Store` and macOS `._name` resource forks, which copies of a dataset made on
    macOS or exFAT drives carry beside every real file."""
    return Path(path).name.startswith(".")


def glob_visible(folder: Path, pattern: str, kind: str = "any") -> list[Path]:
    """`folder.glob(pattern)` without hidden entries (pathlib's glob, unlike the shell's, matches dot files).

    Args:
        folder: where to look.
        pattern: a pathlib glob pattern, relative to `folder`.
        kind: "file", "dir" or "any": which entries to keep.

    Returns:
        Matching paths, unsorted; an entry is dropped when any component below `folder` is hidden.
    """
    if kind not in ("file", "dir", "any"):
        raise ValueError(f"kind must be 'file', 'dir' or 'any', got {kind!r}")
    folder = Path(folder)
    out = []
    for p in folder.glob(pattern):
        if any(part.startswith(".") for part in p.relative_to(folder).parts):
            continue
        if (kind == "file" and not p.is_file()) or (kind == "dir" and not p.is_dir()):
            continue
        out.append(p)
    return out


def split_folders(
    root: Path,
    pattern: str,
    has: Callable[[Path], bool],
    selected: Callable[[Path], bool] | None = None,
) -> tuple[list[Path], list[Path]]:
    """The folders an adapter reads as sequences and those it leaves out, from one test both lists come from.

    An adapter's `sequences()` reads the first list and its `skipped_folders()` reports the second (a sequence folder
    that lost its identifying file, e.g. a pose file or a model folder, drops out of the listing without an error;
    `check-data` reports it instead), so the two cannot disagree about what a sequence folder is.

    Args:
        root: where to look; a missing root gives ([], []) (listing it is `sequences()`'s error to raise).
        pattern: pathlib glob of candidate folders, relative to `root`. Hidden entries (`.cache`, `.DS_Store`) never
            match: they are neither a sequence nor reported as skipped.
        has: True for a folder that has what a sequence needs.
        selected: True for a folder the adapter's `sequences` option selects; None = every folder is selected.
            An unselected folder is in neither list: it is not read either way.

    Returns:
        (selected folders with it, selected folders lacking it), each sorted by path.
    """
    root = Path(root)
    if not root.is_dir():
        return [], []
    kept: list[Path] = []
    lacking: list[Path] = []
    for p in sorted(glob_visible(root, pattern, kind="dir")):
        if selected is None or selected(p):
            (kept if has(p) else lacking).append(p)
    return kept, lacking


class MemberStore:
    """Per-frame files that live either in a folder or in a `.tar.gz` archive of that folder (SCARED ships both).

    Members are matched by base name, so archives with or without a leading folder both work.
    """

    def __init__(self, folder: Path, what: str) -> None:
        """Args: folder: the untarred folder; `<folder>.tar.gz` is used when the folder does not exist.
        what: what the files are, for error messages."""
        self.folder = Path(folder)
        self.archive = self.folder.with_name(self.folder.name + ".tar.gz")
        self.what = what

    @property
    def exists(self) -> bool:
        return self.folder.is_dir() or self.archive.is_file()

    @property
    def path(self) -> Path:
        """The folder when present, else the archive."""
        return self.folder if self.folder.is_dir() else self.archive

    def read_all(self, names: list[str]) -> dict[str, bytes]:
        """Read every named member (small files only, e.g. JSON); DataError naming the first missing one."""
        if self.folder.is_dir():
            out = {}
            for name in names:
                p = self.folder / name
                if not p.is_file():
                    raise DataError(f"{p}: missing {self.what}")
                out[name] = p.read_bytes()
            return out
        wanted = set(names)
        out = {}
        try:
            with tarfile.open(self.archive, "r:gz") as tar:
                for member in tar:
                    base = Path(member.name).name
                    if member.isfile() and base in wanted:
                        out[base] = tar.extractfile(member).read()
        except (tarfile.TarError, OSError, EOFError) as err:
            raise DataError(f"{self.archive}: cannot read archive of {self.what} ({err})") from err
        for name in names:
            if name not in out:
                raise DataError(f"{self.archive}: member {name} ({self.what}) missing from the archive")
        return out

    def list_names(self, pattern: re.Pattern[str]) -> list[str]:
        """Base names matching `pattern` (full match), unsorted; scans the archive once when there is no folder."""
        if self.folder.is_dir():
            return [p.name for p in self.folder.iterdir() if p.is_file() and pattern.fullmatch(p.name)]
        try:
            with tarfile.open(self.archive, "r:gz") as tar:
                return [Path(m.name).name for m in tar if m.isfile() and pattern.fullmatch(Path(m.name).name)]
        except (tarfile.TarError, OSError, EOFError) as err:
            raise DataError(f"{self.archive}: cannot read archive of {self.what} ({err})") from err

    def iter_ordered(self, names: list[str]) -> Iterator[tuple[str, bytes]]:
        """Yield (name, bytes) for `names` in order, streaming the archive (large members: point maps).

        A streamed `.tar.gz` cannot seek back, and `tar czf` stores a folder in the file system's directory order,
        which is not sorted on most file systems. A member that arrives before its turn is therefore spilled to a
        temporary folder (the system's, `TMPDIR`) and handed out when its turn comes, so any member order works;
        an archive in frame order spills nothing. The spill holds at most the members that arrived early (all of
        them, for an archive in reverse order), and is deleted when the iteration ends or is abandoned.
        """
        if self.folder.is_dir():
            for name in names:
                p = self.folder / name
                if not p.is_file():
                    raise DataError(f"{p}: missing {self.what}")
                yield name, p.read_bytes()
            return
        order = {name: i for i, name in enumerate(names)}
        nxt = 0
        spill: Path | None = None
        early: dict[int, Path] = {}
        try:
            with tarfile.open(self.archive, "r|gz") as tar:
                for member in tar:
                    base = Path(member.name).name
                    if not member.isfile() or base not in order or order[base] < nxt or order[base] in early:
                        continue
                    data = tar.extractfile(member).read()
                    pos = order[base]
                    if pos > nxt:
                        try:
                            if spill is None:
                                spill = Path(tempfile.mkdtemp(prefix="endo3r-spill-"))
                                log.warning(
                                    "%s: members are not in frame order (%s before %s); spilling early ones to %s "
                                    "(untar the archive next to it to avoid this)",
                                    self.archive,
                                    base,
                                    names[nxt],
                                    spill,
                                )
                            path = spill / f"{pos:08d}"
                            path.write_bytes(data)
                        except OSError as err:  # not the archive's fault: say so, and where
                            raise DataError(
                                f"{self.archive}: cannot spill out-of-order member {base} under "
                                f"{spill or tempfile.gettempdir()} ({err}); free space under TMPDIR or untar it"
                            ) from err
                        early[pos] = path
                        continue
                    yield base, data
                    nxt += 1
                    while nxt in early:
                        path = early.pop(nxt)
                        data = path.read_bytes()
                        path.unlink()
                        yield names[nxt], data
                        nxt += 1
                    if nxt == len(names):
                        return
        except (tarfile.TarError, OSError, EOFError) as err:
            raise DataError(f"{self.archive}: archive of {self.what} is truncated or corrupt ({err})") from err
        finally:
            if spill is not None:
                shutil.rmtree(spill, ignore_errors=True)
        if nxt < len(names):
            raise DataError(f"{self.archive}: member {names[nxt]} ({self.what}) missing from the archive")
