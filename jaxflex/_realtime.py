"""The real-time loop: a sampled controller with a computation delay, sensors and a truth plant
(README, "The real-time loop").

How the controller is implemented is an object handed to ``simulate(..., implementation=...)``:

* ``Continuous()`` (the default, the paper's figures): the law is evaluated at every RK4 stage on the
  exact (or noisy) state.
* ``Sampled(period, delay, sensors)``: the law is evaluated at the sample instants t_k = k T_s
  (T_s a multiple of the step dt) on what the sensors give; its command is held (zero-order hold)
  and applied ``delay`` samples later. Between samples the plant is integrated alone, by RK4 at dt
  (``integrator="rk4"``) or exactly by its matrix exponential (``"exact"``):

      x' = A_p x + B_p clip(h, -u_limit, u_limit) + b_w,   h = c_{k-d} on [t_k, t_k+1)

A sampled controller may carry a state across samples (``Controller.init`` / ``update``): filters,
observers, a rate from differenced angles. Without ``sensors`` it reads the exact state of its own
design model; with them, only ``sensors.measure``'s vector.

**Truth plants.** The plant may have more modes than the controller's design model (whose size is
the reference's number of outputs): the controller reads only its sensors (without sensors, the
first modes' coordinates), so the extra modes never leak into it; they act on the measurements, the
joint and the tip, which is how spillover is measured. The metrics see every mode of the plant (the
extra modes' set-points are 0).

**Stability.** The linearised sampled loop is exactly a discrete-time system: one period of the plant
is x+ = Phi x + Gamma h, with [Phi Gamma] from the matrix exponential of [[A, B], [0, 0]] T_s, the
controller's linearisation (its state and its measurement) and the d held commands of the delay.
``simulate`` refuses a loop whose one-period matrix (``sampled_loop_matrix``) has a spectral radius
>= 1, naming the period and the delay.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
from typing import Any, ClassVar

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

from ._recorders import Store
from ._sensors import Sensors
from ._trajectory import Trajectory
from ._validation import tracing
from .plant import Model
from .references import Reference, Setpoint, final_value

INTEGRATORS = ("rk4", "exact")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Continuous:
    """The controller evaluated at every RK4 stage on the exact state (the default)."""


CONTINUOUS = Continuous()


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Sampled:
    """A real-time target's implementation: sampled every ``period`` [s], the command applied
    ``delay`` samples after its measurement and held (zero-order hold) until the next.

    ``jf.Sampled(period, delay, sensors)``.

    Attributes:
        period: sample period T_s [s], a multiple of ``simulate``'s dt (static).
        delay: computation delay d in samples, 0, 1, 2, ... (static).
        sensors: the ``Sensors`` the controller reads (default None: the exact state of its
            design model, plus ``simulate``'s ``noise`` if given).
        integrator: the plant between samples: ``"rk4"`` at dt (default) or ``"exact"`` (its
            matrix exponential over dt: exact for the linear plant, no step-size limit) (static).

    A stored ``Trajectory``'s ``u`` is the command held over each step (computed ``delay`` samples
    earlier); its ``aux`` is the law's at the latest sample, whose command is applied later. The
    stability check refuses a spectral radius >= 1, so a controller state that nothing drives back (a
    sample counter: an eigenvalue of exactly 1) is refused too.
    """

    INTEGRATORS: ClassVar[tuple[str, ...]] = INTEGRATORS

    period: float = dataclasses.field(default=1e-3, metadata=dict(static=True))
    delay: int = dataclasses.field(default=0, metadata=dict(static=True))
    sensors: Sensors | None = None
    integrator: str = dataclasses.field(default="rk4", metadata=dict(static=True))

    def __post_init__(self) -> None:
        period, delay = self.period, self.delay
        if isinstance(period, (bool, str, bytes)) or not isinstance(period, (int, float, np.floating, np.integer)):
            raise ValueError(f"Sampled.period must be a number of seconds > 0, got {period!r}")
        if not (math.isfinite(float(period)) and 0 < float(period) <= 10.0):
            raise ValueError(f"Sampled.period must lie in (0, 10] s, got {period!r}")
        if isinstance(delay, bool) or not isinstance(delay, (int, np.integer)) or not 0 <= delay <= 1000:
            raise ValueError(f"Sampled.delay must be an integer number of samples from 0 to 1000, got {delay!r}")
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"Sampled.integrator must be one of {INTEGRATORS}, got {self.integrator!r}")
        if self.sensors is not None and not isinstance(self.sensors, Sensors):
            raise ValueError(f"Sampled.sensors must be a jaxflex.Sensors or None, got {type(self.sensors).__name__}")
        object.__setattr__(self, "period", float(period))
        object.__setattr__(self, "delay", int(delay))

    def replace(self, **changes: Any) -> Sampled:
        return dataclasses.replace(self, **changes)

    def substeps(self, dt: float) -> int:
        """Steps of dt per sample (raises unless the period is a multiple of dt)."""
        ratio = self.period / float(dt)
        n = round(ratio)
        if n < 1 or abs(ratio - n) > 1e-6 * max(1.0, ratio):
            raise ValueError(
                f"Sampled.period = {self.period:g} s must be a positive multiple of dt = {float(dt):g} s "
                f"(ratio {ratio:.6g})"
            )
        return n


def check_implementation(implementation: Any) -> None:
    if not isinstance(implementation, (Continuous, Sampled)):
        raise TypeError(
            f"implementation must be jaxflex.Continuous() or jaxflex.Sampled(period, delay, sensors), got "
            f"{type(implementation).__name__}"
        )


# ----------------------------------------------------------------------------------------------
# The controller's side: sizes, the state protocol


def design_outputs(reference: Reference) -> int:
    """The number of outputs the reference (a ``Reference`` or a set-point array; and so the controller's
    design model) has."""
    from .references import as_reference

    r = jax.eval_shape(as_reference(reference), jnp.zeros(()))[0]
    return int(r.shape[-1]) if r.shape else 1


def design_indices(plant_modes: int, design_modes: int) -> np.ndarray:
    """The plant state's entries of a design model with the first ``design_modes`` modes."""
    n_q = 1 + plant_modes
    first = np.arange(1 + design_modes)
    return np.concatenate([first, n_q + first])


def truncate(plant: Model, n_modes: int) -> Model:
    """The plant restricted to its first ``n_modes`` modes (the modal model of the same mesh with fewer
    modes kept: equal to ``build_model(params, n_modes=n_modes)`` of the same elements), without motor
    electrics (``jf.with_motor``): the design model's view of a truth plant."""
    if n_modes == plant.n_modes and int(plant.A.shape[-1]) == 2 * (1 + n_modes):
        return plant
    if not 1 <= n_modes <= plant.n_modes:
        raise ValueError(f"n_modes must lie in [1, {plant.n_modes}] to truncate this plant, got {n_modes}")
    n = 1 + n_modes
    M, K, Kp, H, f = (
        getattr(plant, name)[:n, :n] if name != "f" else plant.f[:n] for name in ("M", "K", "Kp", "H", "f")
    )
    dtype = jnp.result_type(plant.A)
    eye, zero = jnp.eye(n, dtype=dtype), jnp.zeros((n, n), dtype)
    A = jnp.block([[zero, eye], [-jnp.linalg.solve(M, K + Kp), -jnp.linalg.solve(M, H)]])
    B = jnp.concatenate([jnp.zeros_like(f), jnp.linalg.solve(M, f)], axis=0)
    C = plant.C[:n][:, design_indices(plant.n_modes, n_modes)]
    return Model(omega=plant.omega[:n_modes], phi_tip=plant.phi_tip[:n_modes], M=M, K=K, Kp=Kp, H=H, f=f, A=A, B=B,
                 C=C, nodal=plant.nodal[:, :n_modes], length=plant.length)  # fmt: skip


def is_stateful(controller: Any) -> bool:
    return bool(getattr(controller, "stateful", False))


def controller_init(controller: Any, measurement: jax.Array) -> Any:
    return controller.init(measurement) if is_stateful(controller) else ()


def controller_update(controller: Any, state: Any, t: jax.Array, measurement: jax.Array, reference: Any):
    """(state, u, aux) of one sample: ``controller.update`` or a stateless law's call."""
    if is_stateful(controller):
        return controller.update(state, t, measurement, reference)
    u, aux = controller(t, measurement, reference)
    return state, u, aux


# ----------------------------------------------------------------------------------------------
# Exact discretisation and the sampled loop's matrix


def discretise(A: jax.Array, B: jax.Array, period: Any) -> tuple[jax.Array, jax.Array]:
    """(Phi, Gamma) of x' = A x + B u with u held over ``period``: the matrix exponential of
    [[A, B], [0, 0]] period (exact for the zero-order hold)."""
    n, m = A.shape[-1], B.shape[-1]
    top = jnp.concatenate([A, B], axis=1)
    aug = jnp.concatenate([top, jnp.zeros((m, n + m), A.dtype)], axis=0) * period
    E = jax.scipy.linalg.expm(aug, max_squarings=64)  # (16 squarings: NaN past a norm of ~1e5, a fast truth mode)
    return E[:n, :n], E[:n, n:]


def _zero_setpoint(n_out: int, dtype: Any) -> Setpoint:
    return Setpoint(jnp.zeros(n_out, dtype))


def _default_design_modes(plant: Model, controller: Any, reference: Any) -> int:
    """The controller's design modes: the reference's outputs less one, else what an output-feedback
    controller's estimator says, else the plant's."""
    if reference is not None:
        return design_outputs(reference) - 1
    own = controller.design_modes() if hasattr(controller, "design_modes") else None
    return plant.n_modes if own is None else own


def _measurement_matrix(plant: Model, sensors: Sensors | None, design_modes: int) -> jax.Array:
    if sensors is not None:
        return sensors.matrix(plant)
    dtype = jnp.result_type(plant.A)
    idx = design_indices(plant.n_modes, design_modes)
    return jnp.eye(plant.n_states, dtype=dtype)[idx]


def controller_linearisation(controller: Any, n_y: int, n_out: int, dtype: Any) -> tuple:
    """(A_c, B_c, C_c, D_c): the controller's sample-to-sample map linearised at rest (zero state
    increment, zero measurement, zero reference), z+ = A_c z + B_c y, c = C_c z + D_c y."""
    ref = _zero_setpoint(n_out, dtype)
    y0 = jnp.zeros(n_y, dtype)
    state0 = controller_init(controller, y0)
    flat0, unravel = jax.flatten_util.ravel_pytree(state0)
    flat0 = jnp.asarray(flat0, dtype)

    def step(z, y):
        state, u, _ = controller_update(controller, unravel(z), jnp.zeros((), dtype), y, ref)
        return jax.flatten_util.ravel_pytree(state)[0].astype(dtype), u

    (Az, Ay), (Cz, Cy) = jax.jacfwd(step, argnums=(0, 1))(flat0, y0)
    return Az, Ay, Cz, Cy


def sampled_loop_matrix(plant: Model, controller: Any, implementation: Sampled, design_modes: int | None = None,
                        reference: Any = None) -> jax.Array:  # fmt: skip
    """The linearised sampled loop over one period, x_cl+ = M x_cl with x_cl = [plant state,
    controller state, the d held commands of the delay] (plant exactly discretised at the period;
    sensor noise and quantisation left out). The loop is stable when max |eig(M)| < 1.

    ``design_modes``: the controller's modes (default: ``reference``'s outputs less one, or the
    plant's)."""
    if design_modes is None:
        design_modes = _default_design_modes(plant, controller, reference)
    dtype = jnp.result_type(plant.A)
    C_y = _measurement_matrix(plant, implementation.sensors, design_modes)
    n_y, n_x, n_u = C_y.shape[0], plant.n_states, plant.n_inputs
    Az, Ay, Cz, Cy = controller_linearisation(controller, n_y, 1 + design_modes, dtype)
    n_z, d = Az.shape[0], implementation.delay
    Phi, Gamma = discretise(plant.A, plant.B, jnp.asarray(implementation.period, dtype))
    # the command c = Cz z + Cy C_y x; held: c itself (d = 0) or the oldest buffered command
    c_x, c_z = Cy @ C_y, Cz
    size = n_x + n_z + d * n_u
    M = jnp.zeros((size, size), dtype)
    M = M.at[n_x : n_x + n_z, :n_x].set(Ay @ C_y).at[n_x : n_x + n_z, n_x : n_x + n_z].set(Az)
    if d == 0:
        M = M.at[:n_x, :n_x].set(Phi + Gamma @ c_x).at[:n_x, n_x : n_x + n_z].set(Gamma @ c_z)
    else:
        b0 = n_x + n_z
        M = M.at[:n_x, :n_x].set(Phi).at[:n_x, b0 : b0 + n_u].set(Gamma)
        for j in range(d - 1):  # the buffer shifts by one sample
            M = M.at[b0 + j * n_u : b0 + (j + 1) * n_u, b0 + (j + 1) * n_u : b0 + (j + 2) * n_u].set(
                jnp.eye(n_u, dtype=dtype)
            )
        last = b0 + (d - 1) * n_u
        M = M.at[last : last + n_u, :n_x].set(c_x).at[last : last + n_u, n_x : n_x + n_z].set(c_z)
    return M


def loop_at_input(plant: Model, controller: Any, implementation: Sampled, design_modes: int | None = None,
                  input: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """(A, B, C) of the linearised sampled loop broken at plant input ``input`` (0: the motor), one
    sample period per step: w_k is that input's applied voltage over [t_k, t_k+1), y_k the command the
    loop would apply there. Closing w = y gives ``sampled_loop_matrix``; the loop gain (negative
    feedback) is L(z) = -C (z I - A)^-1 B."""
    design_modes = _default_design_modes(plant, controller, None) if design_modes is None else design_modes
    M = np.asarray(sampled_loop_matrix(plant, controller, implementation, design_modes), dtype=float)
    n_x, n_u, d = plant.n_states, plant.n_inputs, implementation.delay
    dtype = jnp.result_type(plant.A)
    _, Gamma = discretise(plant.A, plant.B, jnp.asarray(implementation.period, dtype))
    B = np.zeros((M.shape[0], 1))
    B[:n_x, 0] = np.asarray(Gamma, float)[:, input]
    C = np.zeros((1, M.shape[0]))
    if d == 0:  # the applied command is the one computed now, from the plant's and the controller's state
        C_y = np.asarray(_measurement_matrix(plant, implementation.sensors, design_modes), float)
        lin = controller_linearisation(controller, C_y.shape[0], 1 + design_modes, dtype)
        Az, _, Cz, Cy = (np.asarray(a, float) for a in lin)
        n_z = Az.shape[0]
        C[0, :n_x] = (Cy @ C_y)[input]
        C[0, n_x : n_x + n_z] = Cz[input]
    else:  # the oldest command of the delay's buffer
        C[0, M.shape[0] - d * n_u + input] = 1.0
    return M - B @ C, B, C


def loop_margins(plant: Model, controller: Any, implementation: Sampled, design_modes: int | None = None,
                 input: int = 0, n_points: int = 4000) -> dict[str, float]:  # fmt: skip
    """Classical margins of the sampled loop broken at plant input ``input`` (``loop_at_input``), from its
    frequency response on z = exp(j w T_s), w up to the Nyquist rate pi / T_s: the gain margin [-] and its
    frequency, the phase margin [deg] and its crossover, and the delay margin [s] (the smallest extra delay
    that brings a crossover's phase to -180 deg: its phase margin, taken in [0, 360) deg, over its
    frequency). The smallest of each over all crossovers; inf where none."""
    A, B, C = loop_at_input(plant, controller, implementation, design_modes, input)
    T = implementation.period
    w = np.geomspace(1e-2, np.pi / T, n_points)
    # lightly damped modes make narrow peaks: a fine grid around each pole's frequency as well
    poles = np.abs(np.angle(np.linalg.eigvals(A))) / T
    local = [p * (1.0 + np.linspace(-0.05, 0.05, 401)) for p in poles if 1e-2 < p < np.pi / T]
    w = np.unique(np.clip(np.concatenate([w, *local]), 1e-2, np.pi / T))
    z = np.exp(1j * w * T)
    eye = np.eye(A.shape[0])
    L = np.array([-(C @ np.linalg.solve(zk * eye - A, B))[0, 0] for zk in z])
    mag, phase = np.abs(L), np.unwrap(np.angle(L))
    out = {"gain_margin": math.inf, "phase_crossover_rad_s": math.nan, "phase_margin_deg": math.inf,
           "gain_crossover_rad_s": math.nan, "delay_margin_s": math.inf}  # fmt: skip
    for i in np.nonzero(np.diff(np.sign(mag - 1.0)))[0]:  # |L| = 1
        f = (1.0 - mag[i]) / (mag[i + 1] - mag[i])
        wc = w[i] + f * (w[i + 1] - w[i])
        ph = phase[i] + f * (phase[i + 1] - phase[i])
        pm = math.degrees((ph + math.pi) % (2 * math.pi))
        pm = pm - 360.0 if pm > 180.0 else pm
        if pm < out["phase_margin_deg"]:
            out.update(phase_margin_deg=pm, gain_crossover_rad_s=float(wc))
        # the extra delay that turns this crossover's phase to -180 deg: its margin taken in [0, 360)
        dm = math.radians(pm % 360.0) / wc
        out["delay_margin_s"] = min(out["delay_margin_s"], dm)
    wrapped = (phase + math.pi) % (2 * math.pi) - math.pi  # angle in (-pi, pi]: a phase of -180 deg is +-pi
    for i in np.nonzero(np.abs(np.diff(np.sign(np.sin(wrapped)))) > 0)[0]:
        if np.cos(wrapped[i]) > 0:  # crossing 0 deg, not 180
            continue
        f = abs(np.sin(wrapped[i])) / (abs(np.sin(wrapped[i])) + abs(np.sin(wrapped[i + 1])))
        m = mag[i] + f * (mag[i + 1] - mag[i])
        gm = 1.0 / m
        if gm < out["gain_margin"]:
            out.update(gain_margin=float(gm), phase_crossover_rad_s=float(w[i] + f * (w[i + 1] - w[i])))
    return out


@functools.partial(jax.jit, static_argnames=("design_modes",))
def _radius(plant, controller, implementation, design_modes):
    M = sampled_loop_matrix(plant, controller, implementation, design_modes)
    return jnp.max(jnp.abs(jnp.linalg.eigvals(M)))


def sampled_spectral_radius(plant: Model, controller: Any, implementation: Sampled, reference: Any = None,
                            design_modes: int | None = None) -> float:  # fmt: skip
    """max |eig| of ``sampled_loop_matrix``: the linearised sampled loop is stable when it is < 1."""
    if design_modes is None:
        design_modes = _default_design_modes(plant, controller, reference)
    with jax.ensure_compile_time_eval() if tracing() else contextlib.nullcontext():
        return float(np.asarray(_radius(plant, controller, implementation, int(design_modes))))


def check_sampled_stability(plant: Model, controller: Any, implementation: Sampled, design_modes: int) -> None:
    """Raise ``ValueError`` naming the period and the delay when the linearised sampled loop is unstable."""
    radius = sampled_spectral_radius(plant, controller, implementation, design_modes=design_modes)
    if not radius < 1.0:
        extra = ""
        if plant.n_modes > design_modes:
            extra = f" on this {plant.n_modes}-mode plant (the controller's design model has {design_modes})"
        raise ValueError(
            f"the sampled loop is unstable{extra}: at period T_s = {implementation.period * 1e3:g} ms with a delay of "
            f"{implementation.delay} sample(s) its one-period closed-loop matrix (exact discretisation) has spectral "
            f"radius {radius:.6g} >= 1. Use a shorter period or delay, slower gains, or a filtered rate "
            '(jaxflex validate prints the largest period and delay that pass; README, "The real-time loop")'
        )


def check_rk4_between_samples(plant: Model, dt: float) -> None:
    """RK4 at dt must be stable on the open-loop plant, which it integrates alone between samples."""
    fastest = float(np.max(np.abs(np.linalg.eigvals(np.asarray(plant.A, dtype=float)))))
    from ._integrate import RK4_STABILITY_LIMIT, advised_dt

    if dt * fastest > RK4_STABILITY_LIMIT * (1 + 1e-12):
        raise ValueError(
            f"dt = {dt:g} s is beyond RK4's stability limit on the plant between samples: its fastest mode is "
            f"{fastest:.4g} rad/s, and dt times that must stay below {RK4_STABILITY_LIMIT}. Use dt <= "
            f"{advised_dt(RK4_STABILITY_LIMIT / fastest):g} s, or Sampled(..., integrator='exact') (a config's "
            "[realtime] integrator = 'exact')"
        )


def check_sampled_loop(plant: Model, controller: Any, implementation: Sampled, dt: float,
                       design_modes: int | None = None) -> None:  # fmt: skip
    """``simulate``'s checks of a sampled loop before it runs (concrete values): the period a multiple
    of dt, RK4 stable on the plant between samples (``integrator="rk4"``), and the linearised sampled
    loop stable (``sampled_spectral_radius`` < 1). ``design_modes``: the controller's (default: the
    plant's)."""
    implementation.substeps(dt)
    if implementation.integrator == "rk4":
        check_rk4_between_samples(plant, float(dt))
    check_sampled_stability(plant, controller, implementation, plant.n_modes if design_modes is None else design_modes)


# ----------------------------------------------------------------------------------------------
# The loop


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _Padded(Reference):
    """The reference with zero set-points for the plant's modes beyond the design model's (metrics)."""

    base: Any
    n_extra: int = dataclasses.field(metadata=dict(static=True))

    @property
    def end_time(self) -> Any:
        return self.base.end_time

    def __call__(self, t):
        r = self.base(t)
        if self.n_extra == 0:
            return r
        return tuple(jnp.concatenate([v, jnp.zeros(self.n_extra, v.dtype)]) for v in r)


@dataclasses.dataclass(frozen=True)
class _Loop:
    plant_C: Any
    reference: Any
    dt: Any
    n_steps: int
    x0: Any
    u_limit: Any
    command: Any


def run_sampled(plant, controller, reference, x0, u_limit, dt, b_w, noise, implementation, *, n_steps, n_sub,
                record, design_modes, unroll=1):  # fmt: skip
    """The sampled loop (see the module docstring); ``n_sub`` steps of dt per sample, ``record`` as
    ``simulate``'s."""
    dtype = x0.dtype
    period = jnp.asarray(implementation.period, dtype)
    d, sensors = implementation.delay, implementation.sensors
    n_u = plant.n_inputs
    idx = design_indices(plant.n_modes, design_modes)
    C_y = None if sensors is None else sensors.matrix(plant)

    def measure(x, k):
        if sensors is not None:
            return sensors.measure(plant, x, k, C_y)
        z = x[idx]
        return z if noise is None else z + noise.at(k, z.shape, dtype)

    A, B = plant.A, plant.B
    w = jnp.zeros(plant.n_states, dtype) if b_w is None else b_w
    if implementation.integrator == "exact":
        aug_B = jnp.concatenate([B, w[:, None]], axis=1)
        Phi, Gamma = discretise(A, aug_B, dt)

        def integrate(x, u):
            return Phi @ x + Gamma @ jnp.concatenate([u, jnp.ones((1,), dtype)])
    else:
        AB = jnp.concatenate([A, B], axis=1)

        def integrate(x, u):
            def f(z):
                return AB @ jnp.concatenate([z, u]) + w

            k1 = f(x)
            k2 = f(x + 0.5 * dt * k1)
            k3 = f(x + 0.5 * dt * k2)
            k4 = f(x + dt * k3)
            return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    m0 = measure(x0, jnp.zeros((), jnp.int32))
    cs0 = controller_init(controller, m0)
    _, _, aux_shape = jax.eval_shape(lambda: controller_update(controller, cs0, jnp.zeros((), dtype), m0, reference))
    aux0 = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), aux_shape)
    held0 = jnp.zeros(n_u, dtype)
    buf0 = jnp.zeros((d, n_u), dtype)

    def sample(x, i, cs, buf, held, aux):
        def now(args):
            cs, buf, _, aux = args
            k = i // n_sub
            t = k.astype(dtype) * period
            cs, c, aux = controller_update(controller, cs, t, measure(x, k), reference)
            c = jnp.asarray(c, dtype)
            if d == 0:
                return cs, buf, c, aux
            return cs, jnp.concatenate([buf[1:], c[None]], axis=0), buf[0], aux

        return jax.lax.cond(i % n_sub == 0, now, lambda a: a, (cs, buf, held, aux))

    lim = u_limit

    def advance(x, held):
        return integrate(x, jnp.clip(held, -lim, lim))

    advance_ckpt = jax.checkpoint(advance, policy=jax.checkpoint_policies.dots_saveable, prevent_cse=False)
    n_extra = plant.n_modes - design_modes
    padded = _Padded(reference, n_extra)
    steps = jnp.arange(n_steps, dtype=jnp.int32)
    carry0 = (x0, cs0, buf0, held0, aux0)

    def final_command(carry):
        x, cs, buf, held, aux = carry
        _, _, held, aux = sample(x, jnp.asarray(n_steps, jnp.int32), cs, buf, held, aux)
        return held, aux

    if isinstance(record, Store):
        every = record.every

        def one(carry, i):
            x, cs, buf, held, aux = carry
            cs, buf, held, aux = sample(x, i, cs, buf, held, aux)
            return (advance_ckpt(x, held), cs, buf, held, aux), (x, held, aux)

        def block(carry, ids):
            carry, out = one(carry, ids[0])
            if every > 1:
                carry, _ = jax.lax.scan(one, carry, ids[1:], unroll=unroll)
            return carry, out

        carry, (xs, us, auxs) = jax.lax.scan(block, carry0, steps.reshape(n_steps // every, every))
        u_end, aux_end = final_command(carry)
        xs = jnp.concatenate([xs, carry[0][None]], axis=0)
        us = jnp.concatenate([us, u_end[None]], axis=0)
        auxs = jax.tree_util.tree_map(lambda a, e: jnp.concatenate([a, e[None]], axis=0), auxs, aux_end)
        n = xs.shape[0]
        t = jnp.arange(n, dtype=dtype) * (dt * every)
        r = jax.vmap(lambda ti: padded(ti)[0])(t)
        applied = jnp.clip(us, -lim[None, :], lim[None, :])
        r_final = final_value(padded, n_steps * dt)
        return Trajectory(t=t, x=xs, y=xs @ plant.C.T, r=r, u=us, u_applied=applied, aux=auxs, r_final=r_final)

    # Any other recorder: its update at every step with the held command, finish with the last one.
    loop = _Loop(plant.C, padded, dt, n_steps, x0, u_limit, None)
    if record.every is not None:
        raise ValueError(f"a sampled loop records with Store or a recorder that emits nothing, got {record!r}")

    def step(carry, i):
        (x, cs, buf, held, aux), rc = carry
        cs, buf, held, aux = sample(x, i, cs, buf, held, aux)
        x_new = advance_ckpt(x, held)
        rc = record.update(loop, rc, i, x, x_new, held)
        return ((x_new, cs, buf, held, aux), rc), None

    (carry, rc), _ = jax.lax.scan(step, (carry0, record.init(loop)), steps, unroll=unroll)
    u_end, aux_end = final_command(carry)
    end = dataclasses.replace(loop, command=lambda i, x: (u_end, aux_end))
    return record.finish(end, rc, carry[0], None)


_run_sampled_jit = jax.jit(run_sampled, static_argnames=("n_steps", "n_sub", "record", "design_modes", "unroll"))
