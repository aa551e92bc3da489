"""What the integrator keeps of a run: the stored trajectory, or running metrics.

A recorder is a static (hashable) setting of ``jaxflex.simulate``. Inside the scan it sees,
at every RK4 step i, the state at the step's start, the state after it and the command of
the step's first stage (the controller at t_i on the measured state). Two are built in:

* ``Store(every)`` keeps every ``every``-th state and returns a ``Trajectory`` (memory
  ~ horizon / every); the commands and ``aux`` at the stored samples are recomputed after
  the loop from the stored states.
* ``RunningMetrics(tol, explode_m, tip_tol_m)`` keeps only the running measures of ``Metrics`` in the
  scan carry (memory independent of the horizon, resolution dt) and returns ``Metrics``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._metrics import Metrics
from ._trajectory import Trajectory
from ._validation import check_numeric, check_range, fmt, is_concrete
from .references import final_value


class Recorder:
    """Base class of recorders (frozen dataclasses: they are static arguments of the jitted loop).

    ``every``: steps between emissions (``None``: the recorder emits nothing and keeps
    its results in the carry). ``loop`` below is the integrator's view of the run: its
    fields ``plant_C``, ``reference``, ``dt``, ``n_steps``, ``x0``, ``u_limit`` and
    ``command(i, x) -> (u, aux)`` (the controller at t_i on the measured state of step i).
    """

    every: int | None = None

    def init(self, loop: Any) -> Any:
        return ()

    def update(self, loop: Any, carry: Any, i: jax.Array, x: jax.Array, x_new: jax.Array, u: jax.Array) -> Any:
        return carry

    def emit(self, loop: Any, carry: Any, x: jax.Array) -> Any:
        return x

    def finish(self, loop: Any, carry: Any, x_final: jax.Array, emitted: Any) -> Any:
        # The protocol's one required method: what the run returns.
        raise NotImplementedError(f"{type(self).__name__} must implement finish(loop, carry, x_final, emitted)")

    def check(self, n_steps: int) -> None:
        """Raise ``ValueError`` if the recorder cannot record ``n_steps`` steps."""


@dataclasses.dataclass(frozen=True)
class Store(Recorder):
    """Store every ``every``-th state (and t = 0): ``simulate`` returns a ``Trajectory``.

    ``every`` must divide the number of steps; ``Store(n_steps)`` keeps the initial and
    the final state only.
    """

    every: int = 1

    def check(self, n_steps: int) -> None:
        if not isinstance(self.every, int) or self.every < 1 or n_steps % self.every:
            raise ValueError(f"save_every must be a positive integer dividing the {n_steps} steps, got {self.every!r}")

    def finish(self, loop: Any, carry: Any, x_final: jax.Array, emitted: Any) -> Trajectory:
        xs = jnp.concatenate([loop.x0[None, :], emitted], axis=0)
        n = xs.shape[0]
        idx = jnp.arange(n, dtype=jnp.int32) * self.every
        t = jnp.arange(n, dtype=xs.dtype) * (loop.dt * self.every)
        u, aux = jax.vmap(loop.command)(idx, xs)
        r = jax.vmap(lambda ti: loop.reference(ti)[0])(t)
        y = xs @ loop.plant_C.T
        u_applied = jnp.clip(u, -loop.u_limit[None, :], loop.u_limit[None, :])
        r_final = final_value(loop.reference, loop.n_steps * loop.dt)
        return Trajectory(t=t, x=xs, y=y, r=r, u=u, u_applied=u_applied, aux=aux, r_final=r_final)


@dataclasses.dataclass(frozen=True)
class RunningMetrics(Recorder):
    """Measure ``Metrics`` at every step in the scan carry: ``simulate`` returns ``Metrics``.

    Attributes:
        tol: the settling band, a fraction of the slew |r_1(inf) - y_1(0)| (0.01).
        explode_m: |output| [m] beyond which the run counts as diverged (default: only a
            non-finite state, output or command counts).
        tip_tol_m: the tip band of the slew time [m] (1e-4: 0.1 mm).
    """

    tol: float = 0.01
    explode_m: float = math.inf
    every: None = None
    tip_tol_m: float = 1e-4

    def __post_init__(self) -> None:
        # Concrete values only: a traced band is the caller's (a recorder is static in simulate).
        for name in ("tol", "explode_m", "tip_tol_m"):
            check_numeric(f"RunningMetrics.{name}", getattr(self, name))
        if self.every is not None:
            raise ValueError(f"RunningMetrics.every must be None (it emits nothing), got {self.every!r}")
        if not is_concrete(self.tol, self.explode_m, self.tip_tol_m):
            return
        check_range("RunningMetrics.tol (a fraction of the slew)", self.tol, 0.0, 0.5, lo_open=True)
        explode = np.asarray(self.explode_m, dtype=float)
        if np.any(np.isnan(explode) | (explode <= 0)):
            raise ValueError(f"RunningMetrics.explode_m must be > 0 [m] (inf: no bound), got {fmt(explode)}")
        tip = np.asarray(self.tip_tol_m, dtype=float)
        if not np.all(np.isfinite(tip) & (tip > 0)):
            raise ValueError(f"RunningMetrics.tip_tol_m must be finite and > 0 [m], got {fmt(tip)}")

    def _band(self, loop: Any) -> tuple[jax.Array, jax.Array]:
        """(band, r_1(inf)): the joint's settling band [m] and its final target [m]."""
        r_final = final_value(loop.reference, loop.n_steps * loop.dt)[0]  # r_1(inf): where the slew goes
        return self.tol * jnp.abs(r_final - loop.plant_C[0] @ loop.x0), r_final

    def init(self, loop: Any) -> Any:
        dtype = loop.x0.dtype
        n_in, n_modes = loop.u_limit.shape[0], loop.plant_C.shape[0] - 1
        zero = jnp.zeros((), jnp.int32)
        y0 = loop.plant_C @ loop.x0
        peaks = (jnp.zeros(n_in, dtype), jnp.zeros(n_modes, dtype), jnp.zeros((), dtype))
        return (y0, peaks, (zero - 1, zero - 1), zero - 1, self._band(loop))

    def _measure(self, loop, carry, i, y, u):
        _, (peak_u, peak_modal, peak_tip), (last_out, last_slew), _, (band, r_final) = carry
        tip = jnp.sum(y[1:])
        peaks = (
            jnp.maximum(peak_u, jnp.abs(u)),
            jnp.maximum(peak_modal, jnp.abs(y[1:])),
            jnp.maximum(peak_tip, jnp.abs(tip)),
        )
        r = loop.reference(i * loop.dt)[0]
        # ~(inside) rather than (outside): a NaN sample counts as outside, never as settled.
        last_out = jnp.where(~(jnp.abs(y[0] - r[0]) <= band), i, last_out)  # tracking: against r_1(t)
        not_there = ~(jnp.abs(y[0] - r_final) <= band)  # the slew: against its final target r_1(inf)
        last_slew = jnp.where(not_there | ~(jnp.abs(tip) <= self.tip_tol_m), i, last_slew)
        return peaks, (last_out, last_slew)

    def update(self, loop: Any, carry: Any, i: jax.Array, x: jax.Array, x_new: jax.Array, u: jax.Array) -> Any:
        y, _, _, div_step, band = carry
        peaks, lasts = self._measure(loop, carry, i, y, u)
        y_new = loop.plant_C @ x_new
        bad = ~jnp.all(jnp.isfinite(x_new)) | jnp.any(jnp.abs(y_new) > self.explode_m) | ~jnp.all(jnp.isfinite(u))
        div_step = jnp.where((div_step < 0) & bad, i + 1, div_step)
        return (y_new, peaks, lasts, div_step, band)

    def finish(self, loop: Any, carry: Any, x_final: jax.Array, emitted: Any) -> Metrics:
        n = loop.n_steps
        y, _, _, div_step, _ = carry
        u, _ = loop.command(jnp.asarray(n, jnp.int32), x_final)
        (peak_u, peak_modal, peak_tip), lasts = self._measure(loop, carry, n, y, u)
        dt = loop.dt
        settle, slew = (
            jnp.where(last < 0, 0.0, jnp.where(last == n, jnp.inf, last * dt)).astype(y.dtype) for last in lasts
        )
        r_final = loop.reference(n * dt)[0]
        return Metrics(
            peak_voltage_V=peak_u,
            settle_time_s=settle,
            max_modal_tip_m=peak_modal,
            slew_time_s=slew,
            max_tip_m=peak_tip,
            final_error_m=y - r_final,
            diverged_step=div_step,
        )
