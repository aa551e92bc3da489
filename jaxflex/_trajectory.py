"""The stored closed-loop response (``Trajectory``) that ``simulate`` returns by default."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """A simulated closed-loop response, stored every ``Store.every`` steps.

    Attributes:
        t: times [s], shape (n_saved,).
        x: plant states [theta (rad), a_i (m), theta' (rad/s), a_i' (m/s)], shape (n_saved, n_states).
        y: plant outputs [L theta (m of tip arc), phi_i(L) a_i (m)], shape (n_saved, n_outputs).
        r: the reference r(t) at the same times [m], shape (n_saved, n_outputs).
        u: commanded voltages [u_m, u_p^1, ...] [V], shape (n_saved, n_inputs).
        u_applied: voltages after the ``u_limit`` saturation [V].
        aux: what the controller exposes per sample (for the SMC controllers the sliding
            surfaces [output unit / s], shape (n_saved, n_channels)).
        r_final: r(inf), the outputs at which the reference comes to rest [m], shape (n_outputs,):
            the target of the slew metrics (``jaxflex.references.final_value``). ``None`` (a
            trajectory built by hand): the reference at the last sample.
    """

    t: jax.Array
    x: jax.Array
    y: jax.Array
    r: jax.Array
    u: jax.Array
    u_applied: jax.Array
    aux: Any
    r_final: Any = None
