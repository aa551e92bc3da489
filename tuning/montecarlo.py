"""Monte Carlo robustness of a gain set, and a memory-bounded robust tuning cost.

The controller (decoupling and gains) is designed on the nominal model; every sample's plant
is built from its own ``LinkParams`` by ``jaxflex.build_model`` inside ``vmap`` (one FEM
eigenproblem per sample) and driven by that controller. Per sample the study reports the
peak commanded voltage per input, the joint settle time, the peak modal tip contribution,
the final error and whether the loop diverged; the summary gives the pass rate against a
``Spec`` and mean / p5 / p50 / p95 / worst of every metric over the samples that did not
diverge.

Two engines integrate the loop, with the same RK4 step as ``jaxflex.simulate``:

* ``"stream"`` (default) keeps only running metrics in the scan carry, so memory does not
  grow with the horizon, and measures every metric at every step (resolution ``dt``). It
  is the engine that supports sensor noise and a disturbance torque (``Uncertainty``),
  which ``jaxflex.simulate`` has no input for. Built on public pieces only
  (``jaxflex.control_law`` and the ``Model``/``Decoupling`` matrices); a test checks it
  against ``jaxflex.simulate`` to round-off.
* ``"simulate"`` calls ``jaxflex.simulate(..., plant=...)`` and the ``jaxflex`` metrics on
  the stored trajectory (resolution ``dt * save_every``, memory ~ horizon).

A sample has diverged when its state or its outputs become non-finite or exceed
``explode_m`` (metres of tip arc or modal tip displacement): from then on its state is
frozen, its metrics are reported as NaN and it counts as a failure, so the statistics of
the others stay finite.

When JAX sees more than one device the sample axis of every batch is split over a
``Mesh`` with ``shard_map``; each sample is computed independently from its own inputs,
so the numbers do not depend on the device count or the batch size.

``robust_evaluate`` / ``robust_cost`` give the tuning cost of ``tuning.cost`` aggregated
over a batch of plants (mean or CVaR_alpha) with bounded memory for reverse mode: the
plants go through ``lax.map`` in chunks, each chunk's closed loop under
``jax.checkpoint``, so the backward pass holds the residuals of one chunk at a time.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Sequence
from typing import IO, Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

import jaxflex as jf

from .cost import RISKS, aggregate_plants, evaluate_plant
from .problem import TuningProblem, default_problem
from .sampling import Samples, Uncertainty

ENGINES = ("stream", "simulate")
STAT_KEYS = ("mean", "p5", "p50", "p95", "worst")
_AXIS = "samples"


@dataclasses.dataclass(frozen=True)
class Spec:
    """What a sample must achieve to pass.

    Attributes:
        u_limit_V: limit of each commanded voltage [V] per input [motor, pzt1, ...]
            (``None``: the problem's limits, by default motor 10 V, PZT 200 V).
        settle_time_s: latest allowed joint settle time [s] (``None``: settled within the
            horizon, i.e. inside 1 % of the slew at the end and from some time on).
        max_modal_tip_m: largest allowed peak modal tip contribution |phi_i(L) a_i| [m],
            every mode (default 5 mm).
    """

    u_limit_V: Sequence[float] | None = None
    settle_time_s: float | None = None
    max_modal_tip_m: float = 5e-3

    def resolved(self, problem: TuningProblem) -> Spec:
        limits = problem.limits if self.u_limit_V is None else self.u_limit_V
        limits = np.broadcast_to(np.asarray(limits, dtype=float), (problem.model.n_inputs,))
        if not np.all(np.isfinite(limits)) or np.any(limits <= 0):
            raise ValueError(f"Spec.u_limit_V must be finite and > 0 per input, got {limits.tolist()}")
        if self.settle_time_s is not None and not (0 < self.settle_time_s <= problem.t_final):
            raise ValueError(
                f"Spec.settle_time_s = {self.settle_time_s!r} must lie in (0, t_final = {problem.t_final:g}] s"
            )
        if not (math.isfinite(self.max_modal_tip_m) and self.max_modal_tip_m > 0):
            raise ValueError(f"Spec.max_modal_tip_m must be finite and > 0, got {self.max_modal_tip_m!r}")
        return dataclasses.replace(self, u_limit_V=tuple(float(v) for v in limits))

    def to_dict(self) -> dict[str, Any]:
        return {
            "u_limit_V": None if self.u_limit_V is None else list(self.u_limit_V),
            "settle_time_s": self.settle_time_s,
            "max_modal_tip_m": self.max_modal_tip_m,
        }


@dataclasses.dataclass
class MonteCarloResult:
    """Outcome of ``monte_carlo``.

    Attributes:
        per_sample: name -> numpy array with the sample axis first: ``peak_voltage_V``
            (n, n_inputs), ``settle_time_s`` (n,; inf: not settled), ``max_modal_tip_m``
            (n, n_modes), ``final_error_m`` (n, n_outputs), ``diverged`` (n,),
            ``diverged_step`` (n,; the RK4 step it diverged at, -1 if not), ``passed`` (n,), ``index`` (n,),
            ``input_gain_error`` (n,; max |C A_p B_p G - I| of the sample's plant, see
            ``input_gain_error``). Metrics of diverged samples are NaN, except
            ``input_gain_error`` (a property of the plant).
        deviation: name -> the sampled deviations (``Samples.deviation``) as numpy arrays.
        summary: pass rate, failure counts, statistics, sensitivities and the settings
            (JSON-ready; ``summary["failures"]["diverged_indices"]`` lists the diverged samples).
        nominal: the metrics of the nominal plant under the same controller.
    """

    per_sample: dict[str, np.ndarray]
    deviation: dict[str, np.ndarray]
    summary: dict[str, Any]
    nominal: dict[str, Any]

    @property
    def pass_rate(self) -> float:
        return float(self.summary["pass_rate"])

    @property
    def diverged_indices(self) -> np.ndarray:
        return self.per_sample["index"][self.per_sample["diverged"]]


# --------------------------------------------------------------------------------------
# One sample


def _controller(ctrl, gains, y_ref, switching, x):
    C, CA, F, G = ctrl
    v, _ = jf.control_law(gains, C @ x - y_ref, CA @ x, switching)
    return F @ x + G @ v


def _plant_inputs(params, tip, torque, *, n_elements, n_modes, cross):
    """Plant matrices, disturbance input and initial state of one sample."""
    plant = jf.build_model(params, n_elements, n_modes, pzt_cross_stiffness=cross)
    n = 1 + n_modes
    # A joint torque tau enters M q'' = ... + e_0 tau, i.e. x' gains [0; M^-1 e_0] tau.
    e0 = jnp.zeros(n, plant.M.dtype).at[0].set(1.0)
    b_dist = jnp.concatenate([jnp.zeros(n, plant.M.dtype), jnp.linalg.solve(plant.M, e0)]) * torque
    # An initial tip deflection in the first mode: phi_1(L) a_1 = tip.
    x0 = jnp.zeros(2 * n, plant.M.dtype).at[1].set(tip / plant.phi_tip[0])
    return plant, b_dist, x0


def _stream(ctrl, gains, y_ref, u_limit, dt, plant, b_dist, x0, noise_std, noise_key, noise_on, cfg):
    """RK4 closed loop with running metrics (no stored trajectory).

    Without saturation the loop is linear up to the switching function, so the plant and
    the linear part of the controller are folded once per sample into
    x' = [A_p + B_p F, B_p G] [x; v] + B_p F n + b_d  (n: the measurement noise of the
    step, b_d: the disturbance): two matrix products per RK4 stage instead of six.
    """
    n_steps, switching, tol, explode, noisy, unroll, saturate = cfg
    C, CA, F, G = ctrl
    A_p, B_p, C_p = plant.A, plant.B, plant.C
    n_out = C.shape[0]
    CC = jnp.concatenate([C, CA])
    key = jax.random.wrap_key_data(noise_key)

    def noise(i):
        if not noisy:
            return jnp.zeros_like(x0)
        return noise_on * noise_std * jax.random.normal(jax.random.fold_in(key, i), x0.shape, x0.dtype)

    def law(ee):
        return jf.control_law(gains, ee[:n_out] - y_ref, ee[n_out:], switching)[0]

    if saturate:

        def stage(x, nz, _):
            u = _controller(ctrl, gains, y_ref, switching, x + nz)
            return A_p @ x + B_p @ jnp.clip(u, -u_limit, u_limit) + b_dist, u

        def prepare(nz):
            return None

    else:
        M = jnp.concatenate([A_p + B_p @ F, B_p @ G], axis=1)
        BF = B_p @ F

        def prepare(nz):
            if not noisy:
                return jnp.zeros(CC.shape[0], x0.dtype), b_dist
            return CC @ nz, BF @ nz + b_dist

        def stage(x, nz, pre):
            cn, w = pre
            v = law(CC @ x + cn)
            return M @ jnp.concatenate([x, v]) + w, v

    def commanded(x, nz, first):
        # The commanded voltage at the step's start (from the first RK4 stage).
        return first if saturate else F @ (x + nz) + G @ first

    def step(carry, i):
        x, y, peak_u, peak_modal, last_out, div_step = carry
        nz = noise(i)
        pre = prepare(nz)
        k1, first = stage(x, nz, pre)
        k2, _ = stage(x + 0.5 * dt * k1, nz, pre)
        k3, _ = stage(x + 0.5 * dt * k2, nz, pre)
        k4, _ = stage(x + dt * k3, nz, pre)
        x_new = x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        u = commanded(x, nz, first)
        peak_u = jnp.maximum(peak_u, jnp.abs(u))
        peak_modal = jnp.maximum(peak_modal, jnp.abs(y[1:]))
        outside = jnp.abs(y[0] - y_ref[0]) > tol * jnp.abs(y_ref[0])
        last_out = jnp.where(outside, i, last_out)
        y_new = C_p @ x_new
        alive = div_step < 0
        bad = ~jnp.all(jnp.isfinite(x_new)) | jnp.any(jnp.abs(y_new) > explode) | ~jnp.all(jnp.isfinite(u))
        div_step = jnp.where(alive & bad, i + 1, div_step)
        keep = alive & ~bad
        x = jnp.where(keep, x_new, x)  # freeze at the last good state
        y = jnp.where(keep, y_new, y)
        return (x, y, peak_u, peak_modal, last_out, div_step), None

    n_in, n_modes = B_p.shape[-1], C_p.shape[0] - 1
    dtype = x0.dtype
    zero = jnp.zeros((), jnp.int32)
    carry0 = (x0, C_p @ x0, jnp.zeros(n_in, dtype), jnp.zeros(n_modes, dtype), zero - 1, zero - 1)
    carry, _ = jax.lax.scan(step, carry0, jnp.arange(n_steps, dtype=jnp.int32), unroll=unroll)
    x_final, y_final, peak_u, peak_modal, last_out, div_step = carry
    u_final = _controller(ctrl, gains, y_ref, switching, x_final + noise(n_steps))
    peak_u = jnp.maximum(peak_u, jnp.abs(u_final))
    peak_modal = jnp.maximum(peak_modal, jnp.abs(y_final[1:]))
    outside = jnp.abs(y_final[0] - y_ref[0]) > tol * jnp.abs(y_ref[0])
    last_out = jnp.where(outside, n_steps, last_out)
    settle = jnp.where(last_out < 0, 0.0, jnp.where(last_out == n_steps, jnp.inf, last_out * dt))
    return peak_u, settle, peak_modal, y_final - y_ref, div_step


def input_gain_error(ctrl, plant: jf.Model) -> jax.Array:
    """max |C A_p B_p G - I|: how far the decoupled channels of ``plant`` are from y'' = v.

    On the nominal plant C A B G = I (each channel a double integrator with unit gain). On
    a sampled plant entry (i, j) is the acceleration of output i per unit command of
    channel j, minus the ideal: 0.1 means a 10 % error in a channel's own gain or a 10 %
    leak into another channel; above 1 a channel's gain can change sign. Dimensionless.
    """
    C, _, _, G = ctrl
    d = C @ plant.A @ plant.B @ G
    return jnp.max(jnp.abs(d - jnp.eye(d.shape[0], dtype=d.dtype)))


def _via_simulate(model, dec, gains, y_ref, u_limit, dt, plant, x0, cfg):
    """The same metrics from ``jaxflex.simulate``'s stored trajectory."""
    n_steps, switching, tol, explode, save_every, dt_s = cfg
    traj = jf.simulate(
        model,
        dec,
        gains,
        y_ref,
        t_final=n_steps * dt_s,
        dt=dt_s,
        switching=switching,
        x0=x0,
        plant=plant,
        u_limit=u_limit,
        save_every=save_every,
    )
    finite = jnp.all(jnp.isfinite(traj.x), axis=-1) & jnp.all(jnp.isfinite(traj.u), axis=-1)
    bad = ~finite | jnp.any(jnp.abs(traj.y) > explode, axis=-1)
    first_bad = jnp.argmax(bad)
    div_step = jnp.where(jnp.any(bad), first_bad * save_every, -1)
    settle = jf.settle_time(traj.t, traj.y[:, 0], y_ref[0], tol)
    return jf.peak_voltage(traj), settle, jf.max_modal_tip(traj), jf.final_error(traj, y_ref), div_step


# --------------------------------------------------------------------------------------
# Batches, sharded over devices


@functools.lru_cache(maxsize=32)
def _batch_fn(devices: tuple, engine: str, cfg: tuple, n_elements: int, n_modes: int, cross: bool):
    """A jitted function of (replicated, batch) -> per-sample metrics, sharded over ``devices``."""

    def one(rep, item):
        ctrl, model, dec, gains, y_ref, u_limit, dt, noise_std = rep
        params, tip, torque, noise_key, noise_on = item
        plant, b_dist, x0 = _plant_inputs(params, tip, torque, n_elements=n_elements, n_modes=n_modes, cross=cross)
        if engine == "stream":
            out = _stream(ctrl, gains, y_ref, u_limit, dt, plant, b_dist, x0, noise_std, noise_key, noise_on, cfg)
        else:
            out = _via_simulate(model, dec, gains, y_ref, u_limit, dt, plant, x0, cfg)
        return (*out, input_gain_error(ctrl, plant))

    batched = jax.vmap(one, in_axes=(None, 0))
    # shard_map even on one device: every device count then runs the same per-device
    # program, so the numbers agree to the last bit, not just to round-off.
    mesh = Mesh(np.array(devices), (_AXIS,))
    sharded = jax.shard_map(batched, mesh=mesh, in_specs=(P(), P(_AXIS)), out_specs=P(_AXIS), check_vma=False)
    return jax.jit(sharded), mesh


def _resolve_devices(devices: int | Sequence[Any] | None) -> tuple:
    available = jax.devices()
    if devices is None:
        return tuple(available)
    if isinstance(devices, (int, np.integer)):
        if not 1 <= devices <= len(available):
            raise ValueError(f"devices must lie in [1, {len(available)}] (the devices JAX sees), got {devices}")
        return tuple(available[:devices])
    return tuple(devices)


@dataclasses.dataclass(frozen=True)
class _Setup:
    rep: tuple
    engine: str
    cfg: tuple
    n_elements: int
    n_modes: int
    cross: bool
    noisy: bool


def _setup(
    gains, problem, *, engine, save_every, explode_m, noise_std, pzt_cross_stiffness, unroll, tol=0.01
) -> _Setup:
    model, dec = problem.model, problem.decoupling
    n_x, n_in = model.n_states, model.n_inputs
    dtype = jnp.result_type(model.A)
    gains = jax.tree_util.tree_map(lambda g: jnp.asarray(g, dtype=dtype), gains)
    gains.validate(model.n_outputs)
    n_steps = problem.n_steps
    limit = jf.max_stable_dt(model, dec, gains, problem.switching)
    if problem.dt > limit * (1 + 1e-12):
        raise ValueError(
            f"dt = {problem.dt:g} s exceeds RK4's stability limit {limit:.4g} s for these gains on the nominal "
            "model (jaxflex.max_stable_dt): use a smaller problem.dt or a larger gains.eps"
        )
    if not (isinstance(explode_m, (int, float)) and math.isfinite(explode_m) and explode_m > 0):
        raise ValueError(f"explode_m must be a finite number > 0 [m], got {explode_m!r}")
    u_limit = jnp.asarray(problem.limits if problem.saturate else np.full(n_in, np.inf), dtype=dtype)
    y_ref = jnp.asarray(problem.y_ref, dtype=dtype)
    ctrl = (model.C, model.C @ model.A, dec.F, dec.G)
    noisy = noise_std is not None
    std = jnp.asarray(np.zeros(n_x) if noise_std is None else noise_std, dtype=dtype)
    if engine == "stream":
        cfg = (n_steps, problem.switching, tol, float(explode_m), noisy, int(unroll), bool(problem.saturate))
    elif engine == "simulate":
        if noisy:
            raise ValueError('engine="simulate" has no sensor-noise input: use engine="stream"')
        if not isinstance(save_every, (int, np.integer)) or save_every < 1 or n_steps % save_every:
            raise ValueError(f"save_every must be a positive integer dividing the {n_steps} steps, got {save_every!r}")
        cfg = (n_steps, problem.switching, tol, float(explode_m), int(save_every), float(problem.dt))
    else:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    rep = (ctrl, model, dec, gains, y_ref, u_limit, jnp.asarray(problem.dt, dtype=dtype), std)
    n_elements = int(model.nodal.shape[0]) // 2 - 1
    return _Setup(rep, engine, cfg, n_elements, model.n_modes, bool(pzt_cross_stiffness), noisy)


def run_batch(setup: _Setup, items: tuple, devices: tuple) -> tuple[jax.Array, ...]:
    """Metrics of one batch; with several devices the outputs are sharded over them.

    ``items`` is (params, tip_deflection, disturbance_torque, noise_key, noise_on), each with
    the sample axis first; its length must be a multiple of ``len(devices)``.
    Returns (peak_voltage, settle_time, max_modal_tip, final_error, diverged_step,
    input_gain_error).
    """
    fn, mesh = _batch_fn(devices, setup.engine, setup.cfg, setup.n_elements, setup.n_modes, setup.cross)
    n = jax.tree_util.tree_leaves(items)[0].shape[0]
    if n % len(devices):
        raise ValueError(f"a batch of {n} samples cannot be split evenly over {len(devices)} devices")
    items = jax.device_put(items, NamedSharding(mesh, P(_AXIS)))
    rep = jax.device_put(setup.rep, NamedSharding(mesh, P()))
    return fn(rep, items)


def _items(samples: Samples, nominal: jf.LinkParams, *, with_nominal: bool = True):
    """Batch inputs of the samples (and the nominal plant last, noiseless, undisturbed)."""
    n = len(samples)
    items = (
        samples.params,
        samples.tip_deflection,
        samples.disturbance_torque,
        samples.noise_key,
        jnp.ones(n, samples.tip_deflection.dtype),
    )
    if not with_nominal:
        return items
    nom = (
        jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], nominal),
        jnp.zeros(1, items[1].dtype),
        jnp.zeros(1, items[2].dtype),
        jnp.zeros((1, *items[3].shape[1:]), items[3].dtype),
        jnp.zeros(1, items[4].dtype),
    )
    return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), items, nom)


def _check_nominal(problem: TuningProblem, nominal: jf.LinkParams, n_elements: int, cross: bool) -> None:
    model = jf.build_model(nominal, n_elements, problem.model.n_modes, pzt_cross_stiffness=cross)
    a, b = np.asarray(model.A, float), np.asarray(problem.model.A, float)
    if a.shape != b.shape or not np.allclose(a, b, rtol=1e-9, atol=0):
        raise ValueError(
            "problem.model is not build_model(nominal_params): the samples would be drawn around a different "
            "plant than the controller's; pass the parameters the problem was built from"
        )


# --------------------------------------------------------------------------------------
# The study


def monte_carlo(
    gains: jf.SMCGains,
    samples: Samples,
    problem: TuningProblem | None = None,
    *,
    nominal_params: jf.LinkParams | None = None,
    uncertainty: Uncertainty | None = None,
    spec: Spec | None = None,
    batch_size: int = 1024,
    engine: str = "stream",
    save_every: int = 1,
    explode_m: float = 10.0,
    devices: int | Sequence[Any] | None = None,
    progress: bool | IO = True,
    pzt_cross_stiffness: bool = True,
    unroll: int = 1,
) -> MonteCarloResult:
    """Run ``gains`` (designed on the nominal model) on every sampled plant.

    Args:
        gains: the ``jf.SMCGains`` under test.
        samples: ``tuning.sample(key, n, uncertainty)``.
        problem: scenario, horizon, dt, switching and limits (default
            ``tuning.default_problem()``: 45° slew, 40 s, dt = 1 ms, tanh, 10 V / 200 V,
            commanded voltages applied unsaturated as in the tuner).
        nominal_params: the parameters the samples were drawn around and ``problem.model``
            was built from (default ``jf.LinkParams.paper()``; checked).
        uncertainty: the ``Uncertainty`` the samples came from: supplies the sensor noise
            (``noise_std``) and is recorded in the summary.
        spec: the pass criteria (default ``Spec()``).
        batch_size: samples per device per compiled batch (the last batches are evened
            out); memory ~ batch_size for ``"stream"``, ~ batch_size * horizon otherwise.
        engine: ``"stream"`` or ``"simulate"`` (see the module docstring).
        save_every: storage thinning of the ``"simulate"`` engine (sets its resolution).
        explode_m: |output| [m] beyond which a sample counts as diverged (10 m: the link is
            1.1 m long).
        devices: devices to shard the samples over: ``None`` (all JAX sees), a count, or a
            list of devices.
        progress: draw a progress bar on stderr (or on the given stream).
        pzt_cross_stiffness: passed to ``build_model`` for the sampled plants.
        unroll: ``lax.scan`` unroll of the ``"stream"`` engine (a performance knob).

    Returns:
        ``MonteCarloResult``.

    Example:
        >>> samples = tuning.sample(jax.random.key(0), 4096)
        >>> res = tuning.monte_carlo(gains, samples)
        >>> res.pass_rate, res.summary["stats"]["peak_voltage_pzt1_V"]["p95"]
    """
    t0 = time.perf_counter()
    problem = default_problem() if problem is None else problem
    problem.validate()
    nominal_params = jf.LinkParams.paper(problem.model.n_modes) if nominal_params is None else nominal_params
    spec = (Spec() if spec is None else spec).resolved(problem)
    if not isinstance(samples, Samples):
        raise TypeError(f"samples must be tuning.Samples (from tuning.sample), got {type(samples).__name__}")
    if not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
    noise_std = None
    if uncertainty is not None:
        uncertainty.validate(problem.model.n_states)
        noise_std = uncertainty.noise_vector(problem.model.n_states)
    if engine == "simulate" and np.any(np.asarray(samples.disturbance_torque) != 0):
        raise ValueError('engine="simulate" has no disturbance input: use engine="stream"')
    setup = _setup(
        gains,
        problem,
        engine=engine,
        save_every=save_every,
        explode_m=explode_m,
        noise_std=noise_std,
        pzt_cross_stiffness=pzt_cross_stiffness,
        unroll=unroll,
    )
    _check_nominal(problem, nominal_params, setup.n_elements, setup.cross)
    devs = _resolve_devices(devices)
    n = len(samples)
    items = _items(samples, nominal_params)
    total = n + 1  # the nominal plant rides along as the last item
    # Every device gets the same per-device shape whatever the device count, so each
    # sample runs through the same compiled kernel and the numbers do not change with it.
    per_device = min(int(batch_size), total)
    n_batches = -(-n // (per_device * len(devs)))
    per_device = -(-total // (n_batches * len(devs))) if n_batches > 1 else per_device
    batch = per_device * len(devs)
    bar = None
    if progress:
        bar = jf.io.Progress(n, "montecarlo", stream=None if progress is True else progress)
    chunks, n_pass, n_div = [], 0, 0
    limits = np.asarray(spec.u_limit_V)
    for start in range(0, total, batch):
        stop = min(start + batch, total)
        idx = np.arange(start, start + batch)
        idx = np.minimum(idx, stop - 1)  # pad the last batch by repeating its last item
        out = run_batch(setup, jax.tree_util.tree_map(lambda a, i=idx: a[i], items), devs)
        out = [np.asarray(a)[: stop - start] for a in out]
        chunks.append(out)
        m = min(stop, n) - start
        if bar is not None and m > 0:
            part = _metrics_dict(out)
            passed = _passed(part, spec, problem, limits)[:m]
            n_pass += int(passed.sum())
            n_div += int(part["diverged"][:m].sum())
            done = start + m
            bar.update(m, info=f"pass {n_pass / max(done, 1):.1%} diverged {n_div}")
    if bar is not None:
        bar.close()
    metrics = _metrics_dict([np.concatenate(parts) for parts in zip(*chunks)])
    metrics["passed"] = _passed(metrics, spec, problem, limits)
    nominal = {k: v[-1] for k, v in metrics.items()}
    per_sample = {k: v[:n] for k, v in metrics.items()}
    per_sample["index"] = np.asarray(samples.index)
    deviation = {k: np.asarray(v) for k, v in samples.deviation.items()}
    summary = summarize(per_sample, deviation, spec, problem)
    summary.update(
        gains={name: np.asarray(getattr(gains, name), float).tolist() for name in ("lam", "k", "eps")},
        nominal=_nominal_report(nominal),
        engine=engine,
        resolution_s=problem.dt * (save_every if engine == "simulate" else 1),
        n_devices=len(devs),
        batch_size=batch,
        uncertainty=None if uncertainty is None else uncertainty.to_dict(),
        wall_time_s=time.perf_counter() - t0,
    )
    return MonteCarloResult(per_sample=per_sample, deviation=deviation, summary=summary, nominal=nominal)


def screen_sources(uncertainty: Uncertainty, what: str = "screen") -> list[tuple[str, float]]:
    """The sources ``screen`` varies one at a time: (field, spread), then ("patch_shift_m", m)."""
    sources = [(name, float(v)) for name, v in uncertainty.relative.items() if v > 0]
    if uncertainty.patch_shift_m > 0:
        sources.append(("patch_shift_m", float(uncertainty.patch_shift_m)))
    if not sources:
        raise ValueError(f"{what}: the uncertainty varies no parameter (every spread is 0)")
    return sources


def screen(
    gains: jf.SMCGains,
    key: jax.Array,
    n: int = 256,
    problem: TuningProblem | None = None,
    uncertainty: Uncertainty | None = None,
    *,
    progress: bool | IO = True,
    **kwargs: Any,
) -> dict[str, Any]:
    """One-at-a-time screening: which uncertain parameter breaks the controller?

    Runs ``monte_carlo`` once per source of uncertainty of ``uncertainty`` (each field of
    ``relative`` alone at its spread, then the patch shift alone), each on ``n`` samples
    drawn with ``key``, and once with all of them together.

    Args:
        gains, problem: as for ``monte_carlo``.
        key: PRNG key of every row (the rows differ only in what is varied).
        n: samples per row.
        uncertainty: the full distribution (default ``Uncertainty()``); its noise,
            disturbance and initial deflection are kept in every row.
        progress: one progress bar over the rows (on stderr or the given stream).
        **kwargs: passed to ``monte_carlo`` (spec, batch_size, devices, ...).

    Returns:
        ``{"rows": [...], "all": {...}, "n": n}``; each row holds ``source``, ``spread``,
        ``pass_rate``, ``diverged``, ``over_voltage`` (samples over any limit, not
        diverged), ``not_settled`` and the p50 / worst ``input_gain_error``.
    """
    from .sampling import sample

    uncertainty = Uncertainty() if uncertainty is None else uncertainty
    uncertainty.validate()
    sources = screen_sources(uncertainty)
    bar = None
    if progress:
        bar = jf.io.Progress(len(sources) + 1, "screen", stream=None if progress is True else progress)

    def row(source: str, spread: float | None, unc: Uncertainty) -> dict[str, Any]:
        res = monte_carlo(gains, sample(key, n, unc), problem, uncertainty=unc, progress=False, **kwargs)
        f = res.summary["failures"]
        gain = res.summary["stats"]["input_gain_error"]
        out = {
            "source": source,
            "spread": spread,
            "pass_rate": res.pass_rate,
            "diverged": f["diverged"],
            "over_voltage": f["any_voltage"],
            "not_settled": f["not_settled"],
            "input_gain_error_p50": gain["p50"],
            "input_gain_error_worst": gain["worst"],
        }
        if bar is not None:
            bar.update(1, info=f"{source}: pass {res.pass_rate:.0%}")
        return out

    rows = []
    for name, spread in sources:
        if name == "patch_shift_m":
            unc = dataclasses.replace(uncertainty, relative={}, patch_shift_m=spread)
        else:
            unc = dataclasses.replace(uncertainty, relative={name: spread}, patch_shift_m=0.0)
        rows.append(row(name, spread, unc))
    everything = row("all", None, uncertainty)
    if bar is not None:
        bar.close()
    return {"rows": rows, "all": everything, "n": int(n)}


def _metrics_dict(out: Sequence[np.ndarray]) -> dict[str, np.ndarray]:
    peak, settle, modal, final, div_step, gain_err = (np.asarray(a) for a in out)
    diverged = div_step >= 0
    nan_rows = diverged[:, None]
    return {
        "peak_voltage_V": np.where(nan_rows, np.nan, peak),
        "settle_time_s": np.where(diverged, np.nan, settle),
        "max_modal_tip_m": np.where(nan_rows, np.nan, modal),
        "final_error_m": np.where(nan_rows, np.nan, final),
        "diverged": diverged,
        "diverged_step": div_step,
        "input_gain_error": gain_err,  # a property of the plant: defined for diverged samples too
    }


def _passed(m: dict[str, np.ndarray], spec: Spec, problem: TuningProblem, limits: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        ok = ~m["diverged"]
        ok &= np.all(m["peak_voltage_V"] <= limits[None, :], axis=1)
        settle_max = problem.t_final if spec.settle_time_s is None else spec.settle_time_s
        ok &= np.isfinite(m["settle_time_s"]) & (m["settle_time_s"] <= settle_max)
        ok &= np.all(m["max_modal_tip_m"] <= spec.max_modal_tip_m, axis=1)
    return ok


def _columns(per_sample: dict[str, np.ndarray], n_modes: int) -> dict[str, np.ndarray]:
    """Scalar metric columns (one value per sample) with readable names."""
    inputs = ["motor"] + [f"pzt{i + 1}" for i in range(per_sample["peak_voltage_V"].shape[1] - 1)]
    outputs = ["joint"] + [f"mode{i + 1}" for i in range(n_modes)]
    cols = {f"peak_voltage_{name}_V": per_sample["peak_voltage_V"][:, j] for j, name in enumerate(inputs)}
    cols["settle_time_s"] = per_sample["settle_time_s"]
    cols.update({f"max_modal_tip_mode{i + 1}_m": per_sample["max_modal_tip_m"][:, i] for i in range(n_modes)})
    cols.update(
        {f"abs_final_error_{name}_m": np.abs(per_sample["final_error_m"][:, j]) for j, name in enumerate(outputs)}
    )
    cols["input_gain_error"] = per_sample["input_gain_error"]
    return cols


#: Columns that describe the plant, not the run: their statistics include diverged samples.
_PLANT_COLUMNS = ("input_gain_error",)


def deviation_columns(deviation: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Sampled deviations as scalar columns (``xi[0]``, ``patch_shift[1]``, ...)."""
    out = {}
    for name, value in deviation.items():
        value = np.asarray(value)
        if value.ndim == 1:
            out[name] = value
        else:
            for j in range(value.shape[1]):
                out[f"{name}[{j}]"] = value[:, j]
    return out


def _stats(x: np.ndarray) -> dict[str, float | int]:
    if x.size == 0:
        return {"n": 0, **{k: None for k in STAT_KEYS}}
    p5, p50, p95 = np.percentile(x, [5, 50, 95])
    return {"n": int(x.size), "mean": float(np.mean(x)), "p5": p5, "p50": p50, "p95": p95, "worst": float(np.max(x))}


def _rank(x: np.ndarray) -> np.ndarray:
    order = np.argsort(x, kind="stable")
    r = np.empty(x.size)
    r[order] = np.arange(x.size)
    return r


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation of two samples (0 when either is constant)."""
    if x.size < 3:
        return 0.0
    rx, ry = _rank(x), _rank(y)
    sx, sy = rx.std(), ry.std()
    if sx == 0 or sy == 0:
        return 0.0
    return float(np.mean((rx - rx.mean()) * (ry - ry.mean())) / (sx * sy))


def summarize(
    per_sample: dict[str, np.ndarray], deviation: dict[str, np.ndarray], spec: Spec, problem: TuningProblem
) -> dict[str, Any]:
    """Pass rate, failure counts, statistics and rank sensitivities of per-sample results.

    Statistics are over the samples that did not diverge; the settle time's are over those
    that also settled (``n_not_settled`` counts the others). ``worst`` is the largest value.
    ``sensitivity[metric][deviation]`` is the Spearman rank correlation between them.
    """
    n = per_sample["diverged"].shape[0]
    ok = ~per_sample["diverged"]
    limits = np.asarray(spec.u_limit_V)
    with np.errstate(invalid="ignore"):
        over = per_sample["peak_voltage_V"] > limits[None, :]
        settled = np.isfinite(per_sample["settle_time_s"])
        modal_bad = np.any(per_sample["max_modal_tip_m"] > spec.max_modal_tip_m, axis=1)
    settle_max = problem.t_final if spec.settle_time_s is None else spec.settle_time_s
    cols = _columns(per_sample, problem.model.n_modes)
    stats = {}
    for name, col in cols.items():
        x = col if name in _PLANT_COLUMNS else col[ok]
        if name == "settle_time_s":
            x = x[np.isfinite(x)]
        stats[name] = _stats(x)
    devs = deviation_columns(deviation)
    sensitivity = {}
    for name, col in cols.items():
        mask = (True if name in _PLANT_COLUMNS else ok) & np.isfinite(col)
        sensitivity[name] = {d: spearman(v[mask], col[mask]) for d, v in devs.items()}
    diverged_idx = per_sample["index"][per_sample["diverged"]]
    return {
        "n_samples": int(n),
        "n_pass": int(per_sample["passed"].sum()),
        "pass_rate": float(per_sample["passed"].mean()) if n else 0.0,
        "spec": spec.to_dict(),
        "failures": {
            "diverged": int((~ok).sum()),
            "diverged_indices": diverged_idx.tolist(),
            "voltage": {f"input{j}": int((ok & over[:, j]).sum()) for j in range(limits.size)},
            "any_voltage": int((ok & np.any(over, axis=1)).sum()),
            "not_settled": int((ok & ~settled).sum()),
            "settle_time": int((ok & settled & (per_sample["settle_time_s"] > settle_max)).sum()),
            "modal_tip": int((ok & modal_bad).sum()),
        },
        "n_not_settled": int((ok & ~settled).sum()),
        "stats": stats,
        "sensitivity": sensitivity,
        "t_final": problem.t_final,
        "dt": problem.dt,
        "switching": problem.switching,
        "u_limit_V": limits.tolist(),
        "saturate": bool(problem.saturate),
        "y_ref": np.asarray(problem.y_ref, float).tolist(),
    }


def _nominal_report(nominal: dict[str, Any]) -> dict[str, Any]:
    return {
        "peak_voltage_V": np.asarray(nominal["peak_voltage_V"], float).tolist(),
        "settle_time_s": float(nominal["settle_time_s"]),
        "max_modal_tip_m": np.asarray(nominal["max_modal_tip_m"], float).tolist(),
        "final_error_m": np.asarray(nominal["final_error_m"], float).tolist(),
        "diverged": bool(nominal["diverged"]),
        "passed": bool(nominal["passed"]),
        "input_gain_error": float(nominal["input_gain_error"]),
    }


# --------------------------------------------------------------------------------------
# Robust tuning cost with bounded memory


def robust_evaluate(
    problem: TuningProblem,
    gains: jf.SMCGains,
    plants: jf.Model,
    risk: str = "mean",
    cvar_alpha: float = 0.9,
    *,
    chunk_size: int = 8,
    checkpoint: bool = True,
) -> dict[str, Any]:
    """``tuning.cost.evaluate`` over a batch of plants, aggregated, with bounded memory.

    Same keys and values as ``tuning.cost.evaluate_batch_plants`` (``cost`` is the mean or
    CVaR_alpha of ``plant_costs``, or for ``risk="pass"`` the soft failure rate;
    ``peak_voltage_V``, ``settle_time_s``, ... are worst cases; ``feasible`` means every
    plant), but the plants go through
    ``lax.map`` in chunks of ``chunk_size`` (vmapped inside a chunk) and each chunk's
    closed loop is wrapped in ``jax.checkpoint``. Reverse mode then keeps only the chunk
    inputs during the forward pass and recomputes one chunk at a time in the backward pass:
    peak memory ~ chunk_size * horizon instead of n_plants * horizon, for about one extra
    forward pass of compute. Forward mode (``jax.jacfwd``) works on it too.
    """
    if risk not in RISKS:
        raise ValueError(f"risk must be one of {RISKS}, got {risk!r}")
    if not 0.0 <= cvar_alpha < 1.0:
        raise ValueError(f"cvar_alpha must lie in [0, 1), got {cvar_alpha!r}")
    if not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    n = int(plants.A.shape[0])
    chunk = min(int(chunk_size), n)
    n_chunks = -(-n // chunk)
    pad = n_chunks * chunk - n
    padded = jax.tree_util.tree_map(
        lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]) if pad else a, plants
    )
    grouped = jax.tree_util.tree_map(lambda a: a.reshape(n_chunks, chunk, *a.shape[1:]), padded)

    def run_chunk(g, plants_c):
        one = evaluate_plant(problem, risk)
        return jax.vmap(lambda p: one(g, p))(plants_c)

    if checkpoint:
        run_chunk = jax.checkpoint(run_chunk)
    per = jax.lax.map(lambda pc: run_chunk(gains, pc), grouped)
    per = jax.tree_util.tree_map(lambda a: a.reshape(n_chunks * chunk, *a.shape[2:])[:n], per)
    return aggregate_plants(per, risk, cvar_alpha)


def robust_cost(
    gains: jf.SMCGains,
    nominal: TuningProblem,
    plants: jf.Model,
    *,
    risk: str = "mean",
    cvar_alpha: float = 0.9,
    chunk_size: int = 8,
    checkpoint: bool = True,
) -> jax.Array:
    """Mean or CVaR_alpha over ``plants`` of the tuning cost of ``gains``, or their soft
    failure rate for ``risk="pass"`` (a scalar, [-]).

    ``nominal`` is the tuning problem: the controller is designed on ``nominal.model`` and
    judged by ``nominal.weights``; ``plants`` is a ``jf.Model`` with a leading batch axis
    (``build_plants``). Differentiate with ``jax.grad`` (memory ~ ``chunk_size`` plants'
    trajectories, see ``robust_evaluate``) or ``jax.jacfwd`` (memory independent of the
    horizon, one forward pass per gain).

    Example:
        >>> plants = build_plants(sample(jax.random.key(1), 256).params)
        >>> jax.grad(robust_cost)(gains, default_problem(), plants, risk="cvar")
    """
    return robust_evaluate(nominal, gains, plants, risk, cvar_alpha, chunk_size=chunk_size, checkpoint=checkpoint)[
        "cost"
    ]


def build_plants(
    params: jf.LinkParams, n_elements: int = 40, n_modes: int = 2, *, pzt_cross_stiffness: bool = True
) -> jf.Model:
    """``jaxflex.build_model`` over a batch of parameters (``vmap``, one eigenproblem each)."""
    params.validate()
    return _plant_builder(int(n_elements), int(n_modes), bool(pzt_cross_stiffness))(params)


@functools.lru_cache(maxsize=16)
def _plant_builder(n_elements: int, n_modes: int, cross: bool):
    """One jitted batch builder per discretisation (compiled once per batch shape)."""
    return jax.jit(jax.vmap(lambda p: jf.build_model(p, n_elements, n_modes, pzt_cross_stiffness=cross)))
