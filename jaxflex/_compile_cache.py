"""The ``jaxflex`` commands keep XLA's compiled programs on disk (README, "Speed on the CPU").

Most of a ``jaxflex tune`` run is compilation (the jitted tuner step, the model build, the
summary's simulations): ~5-6 s of its ~16-20 s on the 2-core benchmark machine. JAX can keep
compiled programs in a persistent cache and load them in a later process instead of compiling
again; a second ``jaxflex tune`` of the same job then starts that much sooner, with the same
results to the bit. JAX leaves the cache off by default; the ``jaxflex`` program turns it on for
its commands (not for ``import jaxflex``, and not for ``jaxflex bench``, whose compile times are
part of what it measures):

* ``JAXFLEX_CACHE_DIR`` names the folder (default ``$XDG_CACHE_HOME/jaxflex/xla``, else
  ``~/.cache/jaxflex/xla``); set it to an empty string to keep the cache off;
* a cache folder the user gave JAX (``JAX_COMPILATION_CACHE_DIR`` or ``jax_compilation_cache_dir``)
  is left as it is;
* every program is stored, however fast it compiled (``MIN_COMPILE_S`` = 0): a command's many
  small programs (eager operations, the summaries' and plots' steps) load faster than they
  compile, e.g. ``jaxflex tune`` from the cache 8.6 -> 7.3 s and ``jaxflex simulate`` 7.5 -> 5.2 s
  on the 2-core benchmark machine against a 0.1 s threshold (README, "Compiled programs on disk").

The folder is kept under ``MAX_BYTES`` (``JAXFLEX_CACHE_MAX_MB`` sets another size in MiB): when a
command starts with more in it, the programs used longest ago are deleted until it fits (JAX's own
bound, ``jax_compilation_cache_max_size``, needs the ``filelock`` package, which jaxflex does not
depend on). A program's last use is the later of its file's modification and access times: loading
a program reads its file, which the usual ``relatime`` mount records at least once a day (on a
``noatime`` mount the access time stays put and the order is by writing). A deleted program that
is still in use is compiled once more and written again.

A folder that cannot be created leaves the cache off: it only saves time. Delete the folder to
clear the cache.
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Mapping

ENV = "JAXFLEX_CACHE_DIR"
MIN_COMPILE_S = 0.0
"""Programs compiled faster than this [s] are not written to the cache (0: every program is)."""
MAX_ENV = "JAXFLEX_CACHE_MAX_MB"
MAX_BYTES = 256 * 2**20
"""Default bound on the cache folder [bytes] (a tune job's programs take about 0.6 MB)."""


def default_dir(environ: Mapping[str, str] | None = None) -> pathlib.Path:
    """``$XDG_CACHE_HOME/jaxflex/xla``, or ``~/.cache/jaxflex/xla`` without XDG_CACHE_HOME."""
    environ = os.environ if environ is None else environ
    base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "jaxflex" / "xla"


def cache_dir(environ: Mapping[str, str] | None = None) -> pathlib.Path | None:
    """The folder the ``jaxflex`` commands cache compiled programs in, or None (cache off)."""
    environ = os.environ if environ is None else environ
    if ENV in environ:
        value = environ[ENV].strip()
        return pathlib.Path(value).expanduser() if value else None
    return default_dir(environ)


def enable(environ: Mapping[str, str] | None = None) -> str | None:
    """Turn JAX's persistent compilation cache on for this process (see the module docstring).

    Returns the cache folder in use (JAX's own if the user set one), or None when it stays off.
    """
    import jax

    environ = os.environ if environ is None else environ
    own = environ.get("JAX_COMPILATION_CACHE_DIR") or jax.config.jax_compilation_cache_dir
    if own:
        return str(own)
    folder = cache_dir(environ)
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    if not os.access(folder, os.W_OK):
        return None
    prune(folder, max_bytes(environ))
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    return str(folder)


def max_bytes(environ: Mapping[str, str] | None = None) -> int:
    """The bound on the cache folder [bytes]: ``JAXFLEX_CACHE_MAX_MB`` MiB, else ``MAX_BYTES``."""
    environ = os.environ if environ is None else environ
    value = environ.get(MAX_ENV, "").strip()
    if not value:
        return MAX_BYTES
    try:
        mb = float(value)
    except ValueError:
        mb = -1.0
    if not mb >= 0.0:  # also NaN
        raise ValueError(f"{MAX_ENV} must be a size in MiB >= 0, got {value!r}")
    return int(mb * 2**20)


def prune(folder: pathlib.Path, limit: int) -> list[pathlib.Path]:
    """Delete the files of ``folder`` used longest ago (the later of their modification and access
    times) until the rest take at most ``limit`` bytes; returns the deleted paths. A file another
    process deletes or replaces meanwhile is skipped (a cache only loses a program, which is then
    compiled again)."""
    files = []
    for entry in os.scandir(folder):
        try:
            if entry.is_file(follow_symlinks=False):
                st = entry.stat(follow_symlinks=False)
                files.append((max(st.st_mtime, st.st_atime), entry.name, st.st_size))
        except OSError:
            continue
    total = sum(size for _, _, size in files)
    deleted = []
    for _, name, size in sorted(files):
        if total <= limit:
            break
        path = folder / name
        try:
            path.unlink()
        except OSError:
            continue
        total -= size
        deleted.append(path)
    return deleted
