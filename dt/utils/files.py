"""Atomic file writes: a file a user relies on is either the old one or the complete new one.

Every writer goes through a temporary file in the target's directory (same file system, so
the final ``os.replace`` is atomic) that is renamed into place only once fully written. And
the reading side of a (JSON config, safetensors weights) pair whose config holds the
weights' digest (:func:`read_config_and_tensors`): a learned proxy's or surrogate's files.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def write_atomic(path: str | os.PathLike, write: Callable[[str], object]) -> None:
    """Call ``write(tmp_path)`` to produce the file, then rename it onto ``path``.

    Parent directories are created. The result gets the usual permissions (0666 less the
    umask; ``mkstemp`` alone would leave 0600). If ``write`` raises, ``path`` is untouched
    and the temporary file is removed.
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", dir=p.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, p)
    except OSError as err:
        if err.errno is not None and err.filename in (tmp, None):  # the user's file, not ours
            raise OSError(err.errno, err.strerror, str(p)) from err
        raise
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def read_json(path: str | os.PathLike, error: Callable[[str], Exception] = ValueError,
              what: str | None = None) -> dict:
    """The JSON object in ``path``; ``error`` (one line: "cannot read PATH: why", or "PATH is
    not a JSON object") raised for a file that is missing, unreadable, not JSON or not an
    object. ``what`` names the file in the message (default: its path)."""
    name = what or str(path)
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise error(f"cannot read {name}: {str(err).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise error(f"{name} is not a JSON object")
    return data


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically (see :func:`write_atomic`)."""
    write_atomic(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


def _parent_problem(p: Path, parent: Path) -> str | None:
    """Why nothing can be created under ``parent`` (or its nearest existing ancestor)."""
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        return f"{parent} (a parent of {p}) is not a directory"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"{parent} is not writable"
    return None


def unwritable_dir_reason(path: str | os.PathLike) -> str | None:
    """Why directory ``path`` could not be created or written into, checked before any work,
    or None: it exists and is not a directory, a parent is a file, or it is read-only."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        return f"{p} exists and is not a directory"
    return _parent_problem(p, p)


def unwritable_reason(path: str | os.PathLike) -> str | None:
    """Why ``path`` could not be written as a file, checked before any work is done, or None:
    it is a directory, a parent is a file, or the nearest existing parent is read-only."""
    p = Path(path)
    if p.is_dir():
        return f"{p} is a directory"
    problem = _parent_problem(p, p.parent)
    if problem:
        return problem
    if p.exists() and not os.access(p, os.W_OK) and not os.access(p.parent, os.W_OK):
        return f"{p} is not writable"
    return None


def write_dir_atomic(path: str | os.PathLike, fill: Callable[[Path], object]) -> None:
    """Call ``fill(tmp_dir)`` to write a directory, then put it in place of ``path`` as a
    whole: a temporary sibling renamed onto it, the old one (if any) moved aside first and
    removed after. If ``fill`` raises, ``path`` is untouched and the temporary is removed."""
    import shutil

    dst = Path(path)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dst.name}.tmp-", dir=dst.parent))
    try:
        fill(tmp)
        os.chmod(tmp, 0o777 & ~_umask())
        old = dst.with_name(f".{dst.name}.old-{os.getpid()}")
        if dst.exists():
            dst.rename(old)
        tmp.rename(dst)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask


def file_digest(path: str | os.PathLike) -> str:
    """The blake2b-128 hex digest of a file's bytes (a weights file's, recorded in its JSON)."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_config_and_tensors(directory: str | os.PathLike, config_name: str, weights_name: str,
                            error: type[Exception], what: str) -> tuple[dict, dict]:
    """(JSON config, numpy tensors) of ``directory/config_name`` and
    ``directory/weights_name``: JSON and safetensors only, nothing unpickled. Raises ``error``
    (one line) when a file is missing or unreadable, the config is no JSON object, or the
    weights' digest differs from the ``weights_blake2b`` the config records (if any)."""
    from safetensors.numpy import load_file

    d = Path(directory)
    cfg_path, weights = d / config_name, d / weights_name
    for p in (cfg_path, weights):
        if not p.is_file():
            raise error(f"{what} {d} lacks {p.name}")
    config = read_json(cfg_path, error)
    digest = config.get("weights_blake2b")
    if digest is not None and digest != file_digest(weights):
        raise error(f"{weights} is corrupted: its digest differs from the one {config_name} "
                    "recorded")
    try:
        tensors = load_file(str(weights))  # a header and raw arrays, never a pickle
    except Exception as err:  # SafetensorError, OSError: a truncated or foreign file
        raise error(f"{weights} is not a readable safetensors file "
                    f"({type(err).__name__}: {str(err).splitlines()[0][:120]})") from None
    return config, tensors
