"""First-order sliding mode control law of one or more channels (paper §4; README, Model notes 11).

Per channel, with the tracking error e = y - r(t) against a reference r (output units):

    s = lambda e + e'                       (sliding surface)
    v = -lambda e' - k sigma(s / eps) + r''

sigma is ``sign`` (the paper), ``tanh``, ``sat`` (boundary layer, clip to [-1, 1]) or
``smooth`` (z / (|z| + 1)). On a channel y'' = v this gives s' = -k sigma(s/eps): with ``sign`` the surface is
reached at t = |s(0)| / k, then e decays as exp(-lambda t). The controllers that use this
law (``jaxflex.DecoupledSMC``, ``jaxflex.JointLinearisedSMC``) make their channels y'' = v.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._validation import check_numeric, check_positive, check_shape, is_concrete

SWITCHING = ("sign", "tanh", "sat", "smooth")


def switch(kind: str, z: jax.Array) -> jax.Array:
    """The switching function sigma(z) named by ``kind`` (see ``SWITCHING``)."""
    if kind == "sign":
        return jnp.sign(z)
    if kind == "tanh":
        return jnp.tanh(z)
    if kind == "sat":
        return jnp.clip(z, -1.0, 1.0)
    if kind == "smooth":
        return z / (jnp.abs(z) + 1.0)
    raise ValueError(f"switching must be one of {SWITCHING}, got {kind!r}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SMCGains:
    """Sliding mode gains, one entry per channel [joint, mode 1, mode 2, ...].

    Attributes:
        lam: surface slope lambda_i [1/s] (> 0).
        k: switching gain k_i [output unit / s^2]: m/s^2 of tip arc for the joint,
            m/s^2 of modal tip displacement for the modes (> 0).
        eps: boundary-layer width eps_i [output unit / s] (> 0); unused by ``sign``.
    """

    lam: jax.Array
    k: jax.Array
    eps: jax.Array

    @classmethod
    def paper(cls, n_modes: int = 2, *, rate: float = 1000.0, dtype: Any = None) -> SMCGains:
        """The paper's gains: lambda = 10 everywhere, k = [10, 0.1, 0.01] (§5.1, §5.2).

        The paper uses ``sign`` and gives no eps; for the smooth switchings jaxflex takes
        eps = k / rate, i.e. a boundary layer of time constant 1/rate (1 ms by default).
        Extra modes (n_modes > 2) continue k by a factor 0.1 per mode.
        """
        dtype = dtype or jnp.result_type(float)
        k = np.array([10.0] + [0.1 * 0.1**i for i in range(n_modes)])
        lam = np.full(1 + n_modes, 10.0)
        return cls.create(lam, k, k / rate, dtype=dtype)

    @classmethod
    def create(cls, lam: Any, k: Any, eps: Any, *, dtype: Any = None) -> SMCGains:
        """Gains from array-likes, broadcast to a common shape.

        Scalars broadcast to the length of the others; arrays with leading batch axes,
        e.g. shape (n_sets, n_channels), give a batch of gain sets for ``jax.vmap``.
        """
        dtype = dtype or jnp.result_type(float)
        for name, g in (("lam", lam), ("k", k), ("eps", eps)):
            check_numeric(f"gains.{name}", g)
        shapes = {name: tuple(np.shape(g)) for name, g in (("lam", lam), ("k", k), ("eps", eps))}
        try:
            shape = np.broadcast_shapes(*shapes.values())
        except ValueError:
            listed = ", ".join(f"{name} {s}" for name, s in shapes.items())
            raise ValueError(
                f"SMCGains.create: lam, k and eps must have the same shape, one entry per channel (a scalar is "
                f"used for every channel), got shapes {listed}"
            ) from None
        arrays = [jnp.asarray(g, dtype=dtype) for g in (lam, k, eps)]
        if not shape:
            shape = (1,)
        return cls(*(jnp.broadcast_to(a, shape) for a in arrays))

    def validate(self, n_channels: int | None = None, *, channels: str | None = None) -> None:
        """Raise ``ValueError`` for wrong shapes or non-positive / non-finite gains (``channels``:
        what the ``n_channels`` entries are, said when a shape is wrong)."""
        if n_channels is not None:
            for name in ("lam", "k", "eps"):
                try:
                    check_shape(f"gains.{name}", getattr(self, name), (n_channels,))
                except ValueError as err:
                    if channels is None:
                        raise
                    raise ValueError(f"{err}: {channels}") from None
        if is_concrete(self):
            for name in ("lam", "k", "eps"):
                check_positive(f"gains.{name}", getattr(self, name))


def sliding_surface(gains: SMCGains, e: jax.Array, e_dot: jax.Array) -> jax.Array:
    """s = lambda e + e' per channel."""
    return gains.lam * e + e_dot


def control_law(
    gains: SMCGains, e: jax.Array, e_dot: jax.Array, switching: str = "tanh", y_ref_ddot: jax.Array | float = 0.0
) -> tuple[jax.Array, jax.Array]:
    """Channel command v = -lambda e' - k sigma(s/eps) + y_ref''; returns (v, s).

    ``y_ref_ddot`` is the reference's acceleration r''(t), the feedforward of a moving
    reference (0 for a set-point).
    """
    s = sliding_surface(gains, e, e_dot)
    # s * (1/eps), not s / eps: under vmap XLA may or may not turn a division by a
    # broadcast operand into a product with its reciprocal, depending on the program, so
    # the explicit product keeps every batch layout and device count to the same bits.
    v = -gains.lam * e_dot - gains.k * switch(switching, s * (1.0 / gains.eps)) + y_ref_ddot
    return v, s
