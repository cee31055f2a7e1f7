"""One-line messages for the errors a user can meet, and the signals that stop a command.

``dpges.cli.main`` turns every exception into one line on stderr (``--debug`` or
``DPGES_DEBUG=1`` shows the traceback instead):

* our own error classes (DatasetError, SceneError, TrainingError, ... — ValueError /
  RuntimeError / OSError subclasses) carry messages written for the user: printed as they are;
* file-system errors (permissions, read-only file system, disk full, a path that is a file or
  a folder) name the file and what to do (:func:`describe_os_error`);
* anything else is a bug: one line that says so and how to get the traceback.

Signals: SIGTERM (what ``timeout``, schedulers and containers send) is treated like Ctrl-C.
Long commands that can save their state (``dpges train``) catch the first one, checkpoint
and exit; everything else stops at once.  Exit codes follow the shell convention 128 + signal
(130 for SIGINT, 143 for SIGTERM).
"""

from __future__ import annotations

import errno
import os
import signal

#: errno -> (what happened, what to do)
_OS_ADVICE = {
    errno.ENOSPC: ("no space left on the device", "free some space or choose an output folder on another disk"),
    errno.EDQUOT: ("disk quota exceeded", "free some space or choose an output folder on another disk"),
    errno.EROFS: ("the file system is read-only", "choose an output folder on a writable disk"),
    errno.EACCES: ("permission denied", "make it writable (or readable) for you, or choose another path"),
    errno.EPERM: ("operation not permitted", "check the file's permissions, or choose another path"),
    errno.ENOENT: ("no such file or folder", "check the path"),
    errno.EEXIST: ("it already exists", "remove it or choose another path"),
    errno.ENOTDIR: ("a part of the path is a file, not a folder", "choose a folder path"),
    errno.EISDIR: ("it is a folder, not a file", "give a file path"),
    errno.ENAMETOOLONG: ("the file name is too long", "choose a shorter path"),
    errno.EMFILE: ("too many open files", "raise the limit (ulimit -n)"),
}


class Terminated(KeyboardInterrupt):
    """Raised in the main thread when SIGTERM arrives (a KeyboardInterrupt, so every
    ``finally`` and every atomic write's clean-up runs as for Ctrl-C)."""


def describe_os_error(exc: OSError) -> str:
    """``"cannot write /x/y: the file system is read-only; choose ..."``-style text."""
    path = exc.filename
    what, advice = _OS_ADVICE.get(exc.errno, (exc.strerror or str(exc), ""))
    # a subclass with its own message (e.g. ImageReadError, PortInUseError) knows better
    if exc.errno is None or (exc.errno not in _OS_ADVICE and type(exc).__module__.startswith("dpges")):
        return str(exc)
    target = f" {path}" if path else ""
    if getattr(exc, "filename2", None):
        target += f" -> {exc.filename2}"
    text = f"{what}:{target}" if target else what
    return f"{text}; {advice}" if advice else text


def describe(exc: BaseException) -> str:
    """The one line printed for ``exc``."""
    if isinstance(exc, OSError) and not type(exc).__module__.startswith("dpges") and exc.errno is not None:
        return describe_os_error(exc)
    if isinstance(exc, MemoryError):
        return "out of memory; use a smaller --budget, --downscale or fewer views"
    text = str(exc).strip() or type(exc).__name__
    return " ".join(text.split()) if "\n" in text and len(text) < 400 else text.splitlines()[0]


def is_expected(exc: BaseException) -> bool:
    """Whether ``exc``'s message is written for the user (anything else is reported as a bug)."""
    return isinstance(exc, (ValueError, OSError, RuntimeError, MemoryError, EOFError))


def install_sigterm() -> None:
    """Make SIGTERM raise :class:`Terminated` in the main thread (like Ctrl-C's KeyboardInterrupt)."""

    def handler(signum, frame):
        raise Terminated()

    try:
        signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread (embedded use)
        pass


def exit_code(exc: KeyboardInterrupt) -> int:
    return 128 + (signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT)


def debug_enabled() -> bool:
    return os.environ.get("DPGES_DEBUG", "") not in ("", "0")
