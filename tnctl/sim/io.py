"""Output files that are never left half-written: write to a temp file beside, then rename."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from tnctl.sim.errors import ConfigError
from tnctl.sim.overrides import ASSETS


def check_writable(path: str | Path, what: str = "output", suffix: str | None = None) -> Path:
    """Fail early (before any work) if `path` cannot be written; creates missing parent folders.

    Args:
        path: the output file.
        what: how it is named in the error (the option, e.g. "--out").
        suffix: the extension the file's format needs (".npz", ".rrd", ...): a name that says
            another format is refused rather than filled with these bytes (a device or pipe, such as
            /dev/null, has no name to check).
    """
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{what} path {str(path)!r} is a directory, expected a file")
    special = path.exists() and not Path(os.path.realpath(path)).is_file()
    if suffix is not None and path.suffix.lower() != suffix and not special:
        raise ConfigError(f"{what} {str(path)!r}: the file is written as {suffix}; name it *{suffix}")
    for parent in path.parents:
        if parent.exists() and not parent.is_dir():
            raise ConfigError(f"{what} path {str(path)!r}: cannot create folder: {str(parent)!r} is a file")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"{what} path {str(path)!r}: cannot create folder: {err.strerror}") from None
    if not os.access(path.parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise ConfigError(f"{what} path {str(path)!r} is not writable")
    target = Path(os.path.realpath(path))
    if target.exists() and not target.is_file():
        return path  # a device or pipe (/dev/null, /dev/stdout): written in place, nothing to check or rename
    try:  # really create a file there: permissions alone do not tell (root, read-only mounts, /proc)
        fd, probe = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".probe", dir=target.parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise ConfigError(f"{what} path {str(path)!r}: cannot create files in {str(target.parent)!r}: {err.strerror}") from None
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
    target = Path(os.path.realpath(path))  # through a symlink: the link stays, its file is replaced
    if target.exists() and not target.is_file():
        try:  # a device or pipe: no rename possible (nor wanted: /dev/null, /dev/stdout)
            yield target
        except OSError as err:
            raise OSError(err.errno, f"cannot write: {err.strerror or err}", str(path)) from None
        return
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp" + target.suffix, dir=target.parent)
    except OSError as err:
        raise OSError(err.errno, f"cannot write: {err.strerror or err}", str(path)) from None
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        default_mode(tmp_path)
        os.replace(tmp_path, target)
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


def read_manifest(
    folder: str | Path, name: str, fmt: str, version: int, what: str, required: tuple[str, ...], n_dof: int | None = None
) -> tuple[Path, dict]:
    """The checked JSON manifest of an output folder (a model's config.json, a dataset's meta.json).

    Args:
        folder: the folder.
        name: the manifest's file name.
        fmt, version: the `format` and `version` it must declare.
        what: how the folder is named in errors ("model", "dataset").
        required: keys it must have.
        n_dof: the degrees of freedom the caller needs (None: any).
    Returns:
        `(manifest path, its contents)`.
    Raises:
        ConfigError: a missing folder or file, invalid JSON, another format or version, a missing key.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"{what} folder {str(folder)!r} " + ("is a file, not a folder" if folder.exists() else "does not exist"))
    path = folder / name
    if not path.is_file():
        raise ConfigError(f"{what} folder {str(folder)!r} has no {name}")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: not valid JSON: {err}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != fmt:
        found = manifest.get("format") if isinstance(manifest, dict) else None
        raise ConfigError(f"{path}: not a tnctl {what} (format {found!r})")
    if manifest.get("version") != version:
        raise ConfigError(f"{path}: {what} format version {manifest.get('version')!r}, this tnctl reads version {version}")
    for key in required:
        if key not in manifest:
            raise ConfigError(f"{path}: missing field {key!r}")
    if n_dof is not None and manifest.get("n_dof") != n_dof:
        raise ConfigError(f"{what} {str(folder)!r} has {manifest.get('n_dof')} DOF, expected {n_dof}")
    return path, manifest


def checked_payload(folder: str | Path, manifest: dict, file_key: str, default: str, hash_key: str, manifest_name: str) -> Path:
    """The data file a manifest describes (`manifest[file_key]`, else `default`), refused unless it is there
    and its sha256 is the manifest's `hash_key`: a changed or truncated file is never loaded."""
    folder = Path(folder)
    path = folder / manifest.get(file_key, default)
    if not path.is_file():
        raise ConfigError(f"folder {str(folder)!r} has no {path.name}")
    if sha256_file(path) != manifest[hash_key]:
        raise ConfigError(f"{path}: sha256 differs from {manifest_name} (the file was tampered with or truncated); refusing to load")
    return path


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@contextlib.contextmanager
def atomic_directory(path: str | Path, marker: str, what: str = "output folder", overwrite: bool = False) -> Iterator[Path]:
    """Yield a fresh temp folder beside `path`; on success it replaces `path`, else it is deleted.

    An existing non-empty `path` is replaced only with `overwrite` and only if it holds `marker`
    (an earlier output of the same kind): a user's unrelated folder is never wiped.
    """
    path = Path(path)
    check_replaceable(path, marker, what, overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        _default_permissions(tmp)
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
            os.replace(path, old / path.name)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except OSError as err:  # name the folder the user asked for, not the temp folder
        raise OSError(err.errno, f"cannot write: {err.strerror or err}", str(path)) from None
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _default_permissions(folder: Path) -> None:
    """mkdtemp makes a private folder: give it (and its files) the permissions a plain mkdir/open would."""
    os.chmod(folder, 0o777 & ~umask())
    for f in folder.iterdir():
        if f.is_file():
            default_mode(f)


def check_replaceable(path: str | Path, marker: str | None, what: str = "output folder", overwrite: bool = False) -> Path:
    """Fail early if `path` cannot become an output folder of the kind identified by `marker`.

    Refused: a file; a non-empty folder without `marker` (never ours to wipe; with `marker` None any
    non-empty folder counts as an earlier output); an earlier output unless `overwrite` (the CLI's
    `--force`), naming the flag and saying so when it is one of the assets shipped with tnctl.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{what} {str(path)!r} exists and is not a folder")
    if path.is_dir() and any(path.iterdir()):
        if marker is not None and not (path / marker).is_file():
            raise ConfigError(f"{what} {str(path)!r} is a non-empty folder without {marker}; refusing to replace it")
        if not overwrite:
            shipped = " (shipped with tnctl: the commands load it by default)" if _inside(path, ASSETS) else ""
            raise ConfigError(f"{what} {str(path)!r}{shipped} already exists; replace it with overwrite=True")
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"{what} {str(path)!r}: cannot create folder: {err.strerror}") from None
    if not os.access(parent, os.W_OK):
        raise ConfigError(f"{what} {str(path)!r}: folder {str(parent)!r} is not writable")
    return path


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
        return True
    except (ValueError, OSError):
        return False
