"""The closed loop as a numba RK4 loop: the compiled-loop limit of the benchmarks.

The kernel is what a performance-minded user writes for a loop of this size: the source of one
RK4 trajectory is generated for the loop's sizes (n_x states, n_u inputs, n_y outputs), every
matrix entry, gain and state is a local scalar, and the loop body is straight-line code. There
is no array in the time loop (nothing allocated, nothing stored and reloaded), no ``fastmath``
(strict IEEE: no reassociation, no FMA contraction) and the arithmetic is ``jaxflex.simulate``'s:
the controller at each of the four RK4 stages,

    z = [C; CA; F] x,  v = -lam e' - k tanh((lam e + e') / eps),  e = z_C - y_ref,  e' = z_CA,
    u = clip(z_F + G v, -u_limit, u_limit),  x' = A x + B u,
    x <- x + dt/6 (k1 + 2 k2 + 2 k3 + k4),

every sum a left-to-right dot product. Why this and not loops over arrays: with the sizes only
known at run time (``A.shape[0]``), LLVM can neither unroll the 3- and 6-long loops nor keep the
operands in registers, and since numba's array arguments may alias, every stage buffer (k1..k4,
u, v) is stored and reloaded; on a 2-core Xeon that kernel took ~0.9-1.4 us per step, the same
loops with compile-time sizes ~0.4 us and the scalar kernel ~0.25 us (of which ~0.1 us are the
12 ``tanh`` calls of libm). ``math.tanh`` and ``np.tanh`` are the same libm call.

``rk4_blocks`` is the one trajectory loop: ``n_blocks`` blocks of ``every`` steps, the state
written to ``out[b]`` after each block (``out[0]`` = x0). ``rk4_final``, ``rk4_store`` and the
``prange`` batch ``rk4_batch`` are built on it. numba is imported (and the kernels compiled)
only when ``kernels`` is first called.
"""

from __future__ import annotations

import dataclasses
import functools
import linecache
import math
from collections.abc import Callable

import numpy as np

ARGUMENTS = ("W", "G", "A", "B", "lam", "k", "eps", "y_ref", "u_limit", "x0")
"""The kernels' array arguments, in order: W = [C; CA; F] (2 n_y + n_u, n_x), G (n_u, n_y),
A (n_x, n_x), B (n_x, n_u), the gains lam, k, eps (n_y,), y_ref (n_y,), u_limit (n_u,), x0 (n_x,)."""


@dataclasses.dataclass(frozen=True)
class Kernels:
    """The compiled kernels of one loop size.

    ``rk4_final(*arrays, dt, n_steps)`` -> final state (n_x,);
    ``rk4_store(*arrays, dt, n_steps, every)`` -> states at steps 0, every, 2 every, ... (n_steps // every + 1, n_x);
    ``rk4_batch(*arrays, dt, n_steps)`` with lam, k, eps of shape (n, n_y) -> final states (n, n_x), ``prange``
    over the trajectories; ``rk4_blocks`` the trajectory loop they share. ``source``: the generated code.
    """

    rk4_blocks: Callable
    rk4_final: Callable
    rk4_store: Callable
    rk4_batch: Callable
    source: str


def _dot(terms: list[str]) -> str:
    """A left-to-right sum, as a dot-product loop computes it."""
    return " + ".join(terms)


def trajectory_source(n_x: int, n_u: int, n_y: int) -> str:
    """The Python source of ``rk4_blocks`` for the given sizes (straight-line RK4 stages)."""
    n_z = 2 * n_y + n_u
    lines = [
        "def rk4_blocks(W, G, A, B, lam, k, eps, y_ref, u_limit, x0, dt, n_blocks, every, out):",
        "    # every matrix entry, gain and state as a local scalar",
    ]
    lines += [f"    W{i}_{j} = W[{i}, {j}]" for i in range(n_z) for j in range(n_x)]
    lines += [f"    G{i}_{j} = G[{i}, {j}]" for i in range(n_u) for j in range(n_y)]
    lines += [f"    A{i}_{j} = A[{i}, {j}]" for i in range(n_x) for j in range(n_x)]
    lines += [f"    B{i}_{j} = B[{i}, {j}]" for i in range(n_x) for j in range(n_u)]
    for i in range(n_y):
        lines.append(f"    lam{i} = lam[{i}]; k{i} = k[{i}]; eps{i} = eps[{i}]; r{i} = y_ref[{i}]")
    lines += [f"    ul{i} = u_limit[{i}]" for i in range(n_u)]
    lines += [f"    q{i} = x0[{i}]" for i in range(n_x)]  # the state
    lines += [f"    out[0, {i}] = q{i}" for i in range(n_x)]
    lines += [
        "    half = 0.5 * dt",
        "    sixth = dt / 6.0",
        "    for b in range(n_blocks):",
        "        for _ in range(every):",
    ]
    pad = " " * 12

    def stage(src: str, dst: str) -> list[str]:
        body = [f"{pad}z{i} = {_dot([f'W{i}_{j} * {src}{j}' for j in range(n_x)])}" for i in range(n_z)]
        body += [
            f"{pad}v{i} = -lam{i} * z{n_y + i} - k{i} * math.tanh((lam{i} * (z{i} - r{i}) + z{n_y + i}) / eps{i})"
            for i in range(n_y)
        ]
        body += [
            f"{pad}u{i} = min(max(z{2 * n_y + i} + ({_dot([f'G{i}_{j} * v{j}' for j in range(n_y)])}), -ul{i}), ul{i})"
            for i in range(n_u)
        ]
        body += [
            f"{pad}{dst}{i} = ({_dot([f'A{i}_{j} * {src}{j}' for j in range(n_x)])}) + "
            f"({_dot([f'B{i}_{j} * u{j}' for j in range(n_u)])})"
            for i in range(n_x)
        ]
        return body

    lines += stage("q", "ka")
    lines += [f"{pad}s{i} = q{i} + half * ka{i}" for i in range(n_x)]
    lines += stage("s", "kb")
    lines += [f"{pad}s{i} = q{i} + half * kb{i}" for i in range(n_x)]
    lines += stage("s", "kc")
    lines += [f"{pad}s{i} = q{i} + dt * kc{i}" for i in range(n_x)]
    lines += stage("s", "kd")
    lines += [f"{pad}q{i} = q{i} + sixth * (ka{i} + 2.0 * kb{i} + 2.0 * kc{i} + kd{i})" for i in range(n_x)]
    lines += [f"        out[b + 1, {i}] = q{i}" for i in range(n_x)]
    return "\n".join(lines) + "\n"


@functools.cache
def kernels(n_x: int, n_u: int, n_y: int) -> Kernels:
    """The kernels for a loop of n_x states, n_u inputs and n_y outputs (compiled lazily by numba)."""
    import numba

    source = trajectory_source(n_x, n_u, n_y)
    filename = f"<benchmarks.numba_rk4 rk4_blocks nx={n_x} nu={n_u} ny={n_y}>"
    linecache.cache[filename] = (len(source), None, source.splitlines(True), filename)  # for numba's messages
    namespace = {"math": math}
    exec(compile(source, filename, "exec"), namespace)
    rk4_blocks = numba.njit(cache=False, fastmath=False)(namespace["rk4_blocks"])

    # Plain Python around the compiled loop: one allocation and one call (microseconds) per run,
    # and the big loop is compiled once (an njit caller would compile it again into itself).
    def rk4_final(W, G, A, B, lam, k, eps, y_ref, u_limit, x0, dt, n_steps):
        out = np.empty((2, x0.shape[0]))
        rk4_blocks(W, G, A, B, lam, k, eps, y_ref, u_limit, x0, float(dt), 1, int(n_steps), out)
        return out[1]

    def rk4_store(W, G, A, B, lam, k, eps, y_ref, u_limit, x0, dt, n_steps, every):
        check_store_steps(n_steps, every)
        out = np.empty((n_steps // every + 1, x0.shape[0]))
        rk4_blocks(W, G, A, B, lam, k, eps, y_ref, u_limit, x0, float(dt), n_steps // every, int(every), out)
        return out

    @numba.njit(cache=False, fastmath=False, parallel=True)
    def rk4_batch(W, G, A, B, lam, k, eps, y_ref, u_limit, x0, dt, n_steps):
        n = lam.shape[0]
        out = np.empty((n, 2, x0.shape[0]))
        for b in numba.prange(n):
            rk4_blocks(W, G, A, B, lam[b], k[b], eps[b], y_ref, u_limit, x0, dt, 1, n_steps, out[b])
        return out[:, 1, :]

    return Kernels(rk4_blocks, rk4_final, rk4_store, rk4_batch, source)


def arrays(A, B, C, CA, F, G, lam, k, eps, y_ref, u_limit, x0) -> tuple[np.ndarray, ...]:
    """The kernels' array arguments (``ARGUMENTS``) as C-contiguous float64 arrays."""

    def a(v):
        return np.ascontiguousarray(np.asarray(v, dtype=np.float64))

    W = np.vstack([a(C), a(CA), a(F)])
    return tuple(a(v) for v in (W, G, A, B, lam, k, eps, y_ref, u_limit, x0))


def check_store_steps(n_steps: int, every: int) -> None:
    if every < 1 or n_steps % every:
        raise ValueError(f"every = {every} must divide the {n_steps} steps")
