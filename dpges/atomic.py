"""Atomic file writes: every file dpges writes goes through here.

A temp file is created in the destination folder (so ``os.replace`` is an atomic rename on
POSIX), written, flushed and fsynced, then renamed over the destination.  A crash at any
moment leaves either the old complete file or the new complete one, never a torn file; on an
error the temp file is removed.  Files are created with mode 0o666 minus the umask, like a
normal ``open`` (``mkstemp`` would make them owner-only).
"""

from __future__ import annotations

import json
import os
import secrets
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO, Iterator


@contextmanager
def atomic_open(path: str | os.PathLike, *, temp_prefix: str | None = None) -> Iterator[BinaryIO]:
    """``with atomic_open(p) as f: f.write(...)`` — ``p`` appears complete only on success.

    temp_prefix: name prefix of the temp file (default ``.<name>.``), for callers that
    recognise their own leftovers.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    prefix = temp_prefix if temp_prefix is not None else f".{path.name}."
    tmp = path.parent / f"{prefix}{os.getpid()}.{secrets.token_hex(4)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError) and exc.errno is not None and (
                exc.filename is None or str(exc.filename) == str(tmp)):
            # name the file the user asked for, not our temp name
            raise type(exc)(exc.errno, exc.strerror, str(path)) from exc
        raise


#: temp names written by atomic_open (``.<name>.<pid>.<8 hex>.tmp``) and by writers that need the
#: real suffix (``.<stem>.<pid>.tmp.<ext>``, dpges render's GIF/MP4)
_TEMP_RE = None


def remove_stale_temps(folder: str | os.PathLike) -> list[Path]:
    """Delete temp files that interrupted atomic writes left in ``folder`` (those whose writing
    process is gone); returns what was removed.  The destination files are never touched."""
    import re

    global _TEMP_RE
    if _TEMP_RE is None:
        _TEMP_RE = re.compile(r"^\..+\.(\d+)(?:\.[0-9a-f]{8}\.tmp|\.tmp\.[A-Za-z0-9]+)$")
    removed = []
    try:
        entries = list(Path(folder).iterdir())
    except OSError:
        return removed
    for p in entries:
        m = _TEMP_RE.match(p.name)
        if not m or not p.is_file():
            continue
        pid = int(m.group(1))
        if pid != os.getpid() and _alive(pid):
            continue  # another process is writing it right now
        try:
            p.unlink()
            removed.append(p)
        except OSError:
            pass
    return removed


def check_writable(folder: str | os.PathLike) -> None:
    """Raise the OSError a write into ``folder`` would meet (read-only, permissions, a file in
    the way), before any work is done; the folder is created if missing (and its parents)."""
    import tempfile

    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise NotADirectoryError(20, "Not a directory", str(folder))
    folder.mkdir(parents=True, exist_ok=True)
    try:
        with tempfile.TemporaryFile(dir=folder, prefix=".dpges-probe."):
            pass
    except OSError as exc:
        raise type(exc)(exc.errno, exc.strerror, str(folder)) from None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, temp_prefix: str | None = None) -> None:
    with atomic_open(path, temp_prefix=temp_prefix) as f:
        f.write(data)


def atomic_write_json(path: str | os.PathLike, obj: Any, *, sort_keys: bool = True) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=sort_keys) + "\n").encode())


def json_safe(obj):
    """``obj`` with non-finite floats made JSON-valid: NaN -> None, +-inf -> "inf" / "-inf"
    (dicts, lists and tuples walked)."""
    import math

    if isinstance(obj, float) and not math.isfinite(obj):
        return None if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj
