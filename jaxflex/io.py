"""Atomic file output, bounded file input and a dependency-free progress line (public: ``jaxflex.io``).

Every file jaxflex writes goes to a temporary file in the same folder first and is then
renamed over the target, so an interrupted run never leaves a half-written result.

Every file jaxflex reads (a TOML config or rig, a controller.json, a gains file, a checkpoint) is
read by ``read_bytes`` / ``read_text`` / ``read_json``: a regular file only (a FIFO, a device or a
folder is refused before anything is read, so nothing hangs), at most ``MAX_INPUT_BYTES``, its
path within the file system's name and path lengths; JSON nested at most ``MAX_JSON_DEPTH``
deep and without a duplicate key. Each refusal is a ``ValueError`` naming the file.
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import stat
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


#: The largest input file jaxflex reads [bytes] (a config, a rig, a controller.json, a checkpoint: kB each).
MAX_INPUT_BYTES = 64 * 2**20
#: The deepest nesting a JSON input may have (jaxflex's own files nest 5 deep).
MAX_JSON_DEPTH = 64
_NAME_MAX, _PATH_MAX = 255, 4096  # where the file system does not say (os.pathconf)


def _shown(path: str | os.PathLike, limit: int = 80) -> str:
    text = os.fspath(path)
    text = text if isinstance(text, str) else os.fsdecode(text)
    return text if len(text) <= limit else f"{text[: limit - 20]}...{text[-17:]} ({len(text)} characters)"


def _pathconf(folder: bytes, name: str, fallback: int) -> int:
    try:
        value = os.pathconf(folder, name)
    except (OSError, ValueError, AttributeError):
        return fallback
    return fallback if value is None or value <= 0 else int(value)


def check_path(path: str | os.PathLike, option: str, *, room: int = 0, named: bool = False) -> None:
    """Raise ``ValueError`` naming ``option`` for a path the file system cannot take: empty, a component
    longer than its NAME_MAX (``os.pathconf``, else 255 bytes) or the whole longer than PATH_MAX less
    ``room`` (what an output folder needs for the names written in it). Nothing is created.

    ``named``: ``option`` names the path already (a label such as ``"config FILE"``)."""
    raw = os.fsencode(os.fspath(path))
    what = option if named else f"{option} {_shown(path)}"
    if not raw:
        raise ValueError(f"{option} is empty: give a file or folder name ('.' for the current folder)")
    if b"\0" in raw:
        raise ValueError(f"{option} {_shown(path)!r} holds a NUL character, which no file name may hold")
    probe = b"/" if raw.startswith(b"/") else b"."
    name_max = _pathconf(probe, "PC_NAME_MAX", _NAME_MAX)
    for part in raw.split(b"/"):
        if not part:
            continue
        if len(part) > name_max:
            raise ValueError(
                f"{what}: the name {os.fsdecode(part[:24])!r}... is {len(part)} bytes long, "
                f"more than the {name_max} this file system takes (NAME_MAX): give a shorter name"
            )
        step = os.path.join(probe, part)
        if os.path.isdir(step):  # the limits of the file system the next name lives on
            probe = step
            name_max = _pathconf(probe, "PC_NAME_MAX", name_max)
    path_max = _pathconf(probe, "PC_PATH_MAX", _PATH_MAX) - 1 - room  # (PATH_MAX counts the final NUL)
    if len(raw) > path_max:
        extra = f", less {room} for the files written in it" if room else ""
        raise ValueError(
            f"{what} is {len(raw)} bytes long, more than the {path_max} a path may have here "
            f"(PATH_MAX{extra}): give a shorter path"
        )


def check_output_dir(path: str | os.PathLike, option: str = "--out") -> pathlib.Path:
    """Raise ``ValueError`` naming ``option`` if ``path`` cannot become an output folder.

    Checked before any computation, so that a run does not fail at its first write: the path
    must not be empty, its names and its length must fit the file system (``check_path``, with
    room for the names written in it), it must be a folder or not exist yet, and its nearest
    existing ancestor a writable folder in which a folder can be made (tried with an empty one,
    removed again). Nothing is left behind.
    """
    if os.fspath(path) in ("", b""):
        raise ValueError(f"{option} is empty: give a folder name ('.' for the current folder)")
    check_path(path, option, room=_NAME_MAX + 1)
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


def _file_kind(mode: int) -> str:
    for test, kind in (
        (stat.S_ISDIR, "a folder"),
        (stat.S_ISFIFO, "a FIFO (named pipe)"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return kind
    return "not a regular file"


def read_bytes(path: str | os.PathLike, label: str, *, max_bytes: int = MAX_INPUT_BYTES) -> bytes:
    """The bytes of the regular file ``path``, at most ``max_bytes``; ``ValueError`` naming ``label``
    (e.g. ``"config FILE"``) for a path too long for the file system, a file that cannot be read, a
    FIFO, a device or a folder (refused before it is opened for reading: nothing waits on a pipe or
    reads a device without end) and a file larger than ``max_bytes``."""
    check_path(path, label, named=True)
    too_big = f"{label} is larger than {max_bytes} bytes, more than any jaxflex input file: give the right file"
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            raise ValueError(f"{label} is {_file_kind(st.st_mode)}, not a regular file: give a file")
        if st.st_size > max_bytes:
            raise ValueError(too_big)
        # O_NONBLOCK: should the path have become a FIFO since the stat, the open does not wait for a writer.
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode):
                raise ValueError(f"{label} is {_file_kind(st.st_mode)}, not a regular file: give a file")
            chunks, size = [], 0
            while chunk := os.read(fd, min(2**20, max_bytes + 1 - size)):
                chunks.append(chunk)
                size += len(chunk)
                if size > max_bytes:  # (a file that grows while it is read)
                    raise ValueError(too_big)
        finally:
            os.close(fd)
    except OSError as exc:
        raise ValueError(f"cannot read {label}: {exc.strerror or exc}") from None
    return b"".join(chunks)


def read_text(path: str | os.PathLike, label: str, hint: str = "", *, max_bytes: int = MAX_INPUT_BYTES) -> str:
    """The UTF-8 text of ``path`` (``read_bytes``); ``ValueError`` naming ``label`` (e.g. ``"config FILE"``)
    for a file that cannot be read or is not UTF-8 (with the offending byte, then ``hint``)."""
    data = read_bytes(path, label, max_bytes=max_bytes)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        byte = exc.object[exc.start]
        raise ValueError(f"{label} is not UTF-8 text (byte {byte:#04x} at offset {exc.start}){hint}") from None


class _Duplicated(dict):
    """A JSON object that named a key twice (``duplicate``: the first such key)."""

    duplicate: str = ""


def _object_pairs(pairs: list[tuple[str, Any]]) -> dict:
    obj = dict(pairs)
    if len(obj) == len(pairs):
        return obj
    seen: set[str] = set()
    out = _Duplicated(obj)
    out.duplicate = next(k for k, _ in pairs if k in seen or seen.add(k))
    return out


def parse_json(text: str, label: str, *, max_depth: int = MAX_JSON_DEPTH) -> Any:
    """``json.loads(text)``; ``ValueError`` naming ``label`` for text that is not JSON, nested deeper than
    ``max_depth`` (objects and lists) or with a key named twice in one object (naming it and where)."""
    try:
        data = json.loads(text, object_pairs_hook=_object_pairs)
    except RecursionError:
        raise ValueError(f"{label} is nested deeper than the {max_depth} levels a jaxflex JSON file may have") from None
    except ValueError as exc:  # (json.JSONDecodeError, and an integer of more digits than Python converts)
        raise ValueError(f"{label} is not JSON ({exc})") from None
    stack: list[tuple[Any, str, int]] = [(data, "", 1)]
    while stack:  # (no recursion: depth checked before anyone walks the document)
        node, where, depth = stack.pop()
        if not isinstance(node, (dict, list)):
            continue
        if depth > max_depth:
            raise ValueError(f"{label} is nested deeper than the {max_depth} levels a jaxflex JSON file may have")
        if isinstance(node, _Duplicated):
            raise ValueError(
                f"{label}: key {node.duplicate!r} appears twice in {where or 'the top-level object'} (a JSON object "
                "names each key once; jaxflex does not pick one): remove one"
            )
        items = node.items() if isinstance(node, dict) else enumerate(node)
        for k, v in items:
            stack.append((v, f"{where}[{k}]" if isinstance(node, list) else f"{where}.{k}" if where else k, depth + 1))
    return data


def read_json(path: str | os.PathLike, label: str, hint: str = "", *, max_bytes: int = MAX_INPUT_BYTES) -> Any:
    """The JSON document of ``path``: ``read_text`` then ``parse_json`` (bounded size and depth, no duplicate
    key); every refusal a ``ValueError`` naming ``label`` (e.g. ``"--controller FILE"``)."""
    return parse_json(read_text(path, label, hint, max_bytes=max_bytes), label)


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
