"""Atomic file output and a dependency-free progress line (public: ``jaxflex.io``).

Every file jaxflex writes goes to a temporary file in the same folder first and is then
renamed over the target, so an interrupted run never leaves a half-written result.
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from typing import IO, Any


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w") -> Iterator[IO]:
    """Open a temporary file beside ``path``; on success it replaces ``path`` atomically."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        # mkstemp creates the file 0600; the result gets the mode an ordinary open() would give.
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def check_output_dir(path: str | os.PathLike, option: str = "--out") -> pathlib.Path:
    """Raise ``ValueError`` naming ``option`` if ``path`` cannot become an output folder.

    Checked before any computation, so that a run does not fail at its first write: the
    path must be a folder or not exist yet, and its nearest existing ancestor a writable
    folder in which a folder can be made (tried with an empty one, removed again). Nothing is
    left behind.
    """
    path = pathlib.Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{option} {path} exists and is not a folder")
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise ValueError(f"{option} {path}: {probe} is not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ValueError(f"{option} {path}: cannot write to {probe} (permission denied)")
    # Permission bits do not tell everything (a pseudo file system such as /proc or /sys, where even
    # root cannot create a folder): make an empty folder there and remove it again.
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".jaxflex-probe-", dir=probe))
    except OSError as exc:
        raise ValueError(f"{option} {path}: cannot create a folder in {probe} ({exc.strerror})") from None
    return path


def read_text(path: str | os.PathLike, label: str, hint: str = "") -> str:
    """The UTF-8 text of ``path``; ``ValueError`` naming ``label`` (e.g. ``"config FILE"``) for a
    file that cannot be read or is not UTF-8 (with the offending byte, then ``hint``)."""
    try:
        return pathlib.Path(path).read_bytes().decode("utf-8")
    except OSError as exc:
        raise ValueError(f"cannot read {label}: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        byte = exc.object[exc.start]
        raise ValueError(f"{label} is not UTF-8 text (byte {byte:#04x} at offset {exc.start}){hint}") from None


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_open(path, "w") as fh:
        fh.write(text)


def _json_default(obj: Any) -> Any:
    import numpy as np

    if hasattr(obj, "__array__"):
        arr = np.asarray(obj)
        return arr.item() if arr.ndim == 0 else arr.tolist()
    raise TypeError(f"cannot write {type(obj).__name__} as JSON")


def atomic_write_json(path: str | os.PathLike, data: Any) -> None:
    """Write ``data`` as indented JSON (numpy and JAX arrays become lists); inf/nan as null."""
    text = json.dumps(_finite_or_none(data), indent=2, default=_json_default)
    atomic_write_text(path, text + "\n")


def _finite_or_none(obj: Any) -> Any:
    import math

    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_none(v) for v in obj]
    if hasattr(obj, "__array__"):
        import numpy as np

        arr = np.asarray(obj)
        return _finite_or_none(arr.item() if arr.ndim == 0 else arr.tolist())
    return obj


def atomic_savefig(fig: Any, path: str | os.PathLike, **kwargs: Any) -> None:
    """``fig.savefig`` through a temporary file (format taken from the target's suffix)."""
    path = pathlib.Path(path)
    kwargs.setdefault("format", path.suffix.lstrip(".") or "png")
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, **kwargs)


class Progress:
    """A one-line progress bar on stderr: ``label [#####.....] 5/10 12.3s  extra``.

    Redrawn in place on a terminal; on a pipe (CI, logs) it prints at most ~20 lines.
    """

    def __init__(self, total: int, label: str = "", *, stream: IO | None = None, width: int = 24):
        self.total, self.label, self.width = max(int(total), 1), label, width
        self.stream = stream if stream is not None else sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.start = time.perf_counter()
        self.count = 0
        self._last_printed = -1

    def update(self, n: int = 1, info: str | Callable[[], str] = "") -> None:
        self.count = min(self.count + n, self.total)
        step = max(self.total // 20, 1)
        if not self.tty and self.count != self.total and self.count - self._last_printed < step:
            return
        self._last_printed = self.count
        text = info() if callable(info) else info
        filled = int(self.width * self.count / self.total)
        bar = "#" * filled + "." * (self.width - filled)
        elapsed = time.perf_counter() - self.start
        line = f"{self.label} [{bar}] {self.count}/{self.total} {elapsed:6.1f}s {text}".rstrip()
        end = "" if self.tty and self.count < self.total else "\n"
        self.stream.write(("\r" if self.tty else "") + line + end)
        self.stream.flush()

    def close(self) -> None:
        if self.tty and self.count < self.total:
            self.stream.write("\n")
            self.stream.flush()


#: The lock file of an output folder in use (``lock_output_dir``).
LOCK_NAME = ".jaxflex.lock"


@contextlib.contextmanager
def lock_output_dir(path: str | os.PathLike, option: str = "--out") -> Iterator[pathlib.Path]:
    """Hold the output folder ``path`` for one run: a second run into it is refused while this one runs.

    The folder (made if missing) gets a lock file ``.jaxflex.lock`` holding this process's id, locked
    with ``fcntl.flock`` (exclusive, non-blocking). The kernel releases the lock when its process
    ends, however it ends, so the file of a killed run never blocks the next one. On leaving, the
    lock file is removed, and so are the folders made here if the run left them empty.

    Raises:
        ValueError: another process holds the folder (the message names the folder, ``option`` and,
            where the file says, the other process's id).
    """
    path = pathlib.Path(path)
    made = []  # the folders made here, deepest first
    probe = path
    while not probe.exists() and probe.parent != probe:
        made.append(probe)
        probe = probe.parent
    path.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # no flock (Windows): no lock
        fcntl = None
    lock = path / LOCK_NAME
    fd = None
    try:
        while fcntl is not None:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | getattr(os, "O_NOFOLLOW", 0), 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                try:
                    holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
                except OSError:
                    holder = ""
                os.close(fd)
                fd = None  # (the other run's lock file stays)
                who = f" (pid {holder})" if holder.isdigit() else ""
                raise ValueError(
                    f"{option} {path} is in use by another jaxflex run{who}: wait for it to end, or give another "
                    f"{option}"
                ) from None
            except OSError:  # a file system without flock (some network ones): run without the lock
                os.close(fd)
                fd = None
                break
            # A run that ended meanwhile removed the file it had locked: hold the one at the path.
            try:
                here = os.stat(lock, follow_symlinks=False)
                mine = os.fstat(fd)
                if (here.st_dev, here.st_ino) == (mine.st_dev, mine.st_ino):
                    os.ftruncate(fd, 0)
                    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
                    break
            except FileNotFoundError:
                pass
            os.close(fd)
            fd = None
        yield path
    finally:
        if fd is not None:
            with contextlib.suppress(OSError):
                os.unlink(lock)
            os.close(fd)
        for folder in made:  # deepest first; stops at the first that holds anything
            try:
                folder.rmdir()
            except OSError:
                break
