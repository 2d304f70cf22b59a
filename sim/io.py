"""Output files that are never left half-written: write to a temp file beside, then rename."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from sim.errors import ConfigError


def check_writable(path: str | Path, what: str = "output", suffix: str | None = None) -> Path:
    """Fail early (before any work) if `path` cannot be written; creates missing parent folders.

    Args:
        path: the output file.
        what: how it is named in the error (the option, e.g. "--out").
        suffix: the extension the file's format needs (".npz", ".rrd", ...): a name that says
            another format is refused rather than filled with these bytes.
    """
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{what} path {str(path)!r} is a directory, expected a file")
    if suffix is not None and path.suffix.lower() != suffix:
        raise ConfigError(f"{what} {str(path)!r}: the file is written as {suffix}; name it *{suffix}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"{what} path {str(path)!r}: cannot create folder: {err.strerror}") from None
    if not os.access(path.parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise ConfigError(f"{what} path {str(path)!r} is not writable")
    return path


def umask() -> int:
    """The process's file-creation mask (reading it means setting it; it is set straight back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def default_mode(path: str | Path) -> None:
    """Give a file made by `tempfile` (mode 0600) the mode a plain `open()` would have: 0666 minus the umask."""
    os.chmod(path, 0o666 & ~umask())


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temp path in the target's folder; on success rename it onto `path`, else delete it.

    The file ends with the mode a plain `open()` gives under the user's umask, not tempfile's 0600.
    """
    path = check_writable(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        default_mode(tmp_path)
        os.replace(tmp_path, path)
    except OSError as err:  # name the file the user asked for, not the temp file (or none: a failed write on an open file)
        raise OSError(err.errno, f"cannot write: {err.strerror or err}", str(path)) from None
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def atomic_write_text(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def atomic_write_json(path: str | Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(to_jsonable(obj), indent=2) + "\n")


def atomic_save_npz(path: str | Path, **arrays: np.ndarray) -> None:
    # Any for the call: mypy would match `**arrays` against savez's `allow_pickle: bool` as well.
    named: dict[str, Any] = arrays
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **named)


def to_jsonable(obj: Any) -> Any:
    """numpy scalars/arrays, tuples and paths into plain JSON types; non-finite floats into None."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        val = float(obj)
        return val if np.isfinite(val) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj
