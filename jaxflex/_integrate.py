"""The closed loop: one fixed-step RK4 integrator in ``lax.scan`` for every controller
(paper §5; README, Model notes 12).

The controller is continuous-time and is evaluated at every RK4 stage, at that stage's
time, on the measured state (the plant's state plus the step's sensor noise). It was
built on the nominal model; the state evolves with the plant's matrices, which may
differ (Monte Carlo):

    u = controller(t, x + n, reference),   x' = A_p x + B_p clip(u, -u_limit, u_limit) + b_w

with b_w = [0; M_p^-1 w] for a generalised disturbance force w on q = [theta, a].

Explicit RK4 is stable while dt * |mu| stays below about 2.78 for every eigenvalue mu of
the linearised closed loop. The linearisation is ``jax.jacfwd`` of the closed-loop
right-hand side at rest with zero tracking error (where a smoothed switch has its
steepest slope), so one check serves every controller: outside of tracing, ``simulate``
refuses a step size beyond that limit and says which one to use.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._realtime import (
    CONTINUOUS,
    Continuous,
    Sampled,
    _run_sampled_jit,
    check_implementation,
    check_rk4_between_samples,
    check_sampled_stability,
    design_outputs,
    is_stateful,
    truncate,
)
from ._recorders import Recorder, Store
from ._trajectory import Trajectory
from ._validation import (
    check_model_finite,
    check_numeric,
    check_positive,
    check_shape,
    fmt,
    is_concrete,
    tracing,
)
from .plant import Model
from .references import Reference, Setpoint, as_reference

RK4_STABILITY_LIMIT = 2.78
"""Largest dt * |mu| jaxflex accepts (RK4's real-axis stability boundary is 2.785)."""
MAX_STEPS = 2**31 - 1
"""Most RK4 steps of one run (t_final / dt): the step index is an int32."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SensorNoise:
    """White measurement noise on the state the controller sees, held over each RK4 step.

    Step i's noise is ``std * normal(fold_in(key, i))``, so it depends on the key and the
    step alone (not on the batch or the device count).

    Attributes:
        key_data: ``jax.random.key_data`` of the noise's PRNG key (uint32).
        std: standard deviation per state [theta (rad), a_i (m), theta' (rad/s), a_i' (m/s)],
            shape (n_states,).
    """

    key_data: jax.Array
    std: jax.Array

    @classmethod
    def create(cls, key: jax.Array, std: Any) -> SensorNoise:
        """The noise of PRNG ``key`` (a typed key or its uint32 key data) with standard deviations
        ``std`` (finite and >= 0 per state; checked when concrete)."""
        check_numeric("noise.std", std)
        _check_std(std)
        data = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
        return cls(key_data=jnp.asarray(data), std=jnp.asarray(std))

    def at(self, i: jax.Array, shape: tuple[int, ...], dtype: Any) -> jax.Array:
        key = jax.random.wrap_key_data(self.key_data)
        return self.std * jax.random.normal(jax.random.fold_in(key, i), shape, dtype)


def _check_std(std: Any) -> None:
    """A noise's standard deviations: finite and >= 0 (concrete values only)."""
    if is_concrete(std):
        arr = np.asarray(std, dtype=float)
        if not np.all(np.isfinite(arr) & (arr >= 0)):
            raise ValueError(f"noise.std must be finite and >= 0 per state [rad, m, rad/s, m/s], got {fmt(std)}")


@dataclasses.dataclass(frozen=True)
class _Loop:
    """The integrator's view of a run, handed to the recorder."""

    plant_C: jax.Array
    reference: Reference
    dt: jax.Array
    n_steps: int
    x0: jax.Array
    u_limit: jax.Array
    command: Any


def _narrow_matmul(M: jax.Array, X: jax.Array) -> jax.Array:
    """M @ X for a narrow X (a state's few tangents) as a sum of outer products.

    XLA fuses it into one loop; its dot of a 6 x 6 by 6 x 5 matrix on the CPU is a library
    call that costs ~6x more inside the scan (a mat-vec is not: it stays a plain dot).
    """
    out = M[:, :1] * X[:1, :]
    for k in range(1, M.shape[1]):
        out = out + M[:, k : k + 1] * X[k : k + 1, :]
    return out


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _Tabulated(Reference):
    """A reference's (r, r', r'') at one RK4 stage, evaluated ahead of the loop."""

    values: tuple

    def __call__(self, t: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        return self.values


def _stage_times(n_steps: int, dt: jax.Array, dtype: Any) -> jax.Array:
    """(n_steps, 3): each step's t, t + dt/2 and t + dt, computed as the loop computes them."""
    t = jnp.arange(n_steps, dtype=jnp.int32).astype(dtype) * dt
    return jnp.stack([t, t + 0.5 * dt, t + dt], axis=1)


def _reference_table(reference, d_reference, n_steps, dt, dtype):
    """The reference at every stage time, shape (n_steps, 3 stage times, 3 (r, r', r''), n_out),
    and its tangents, shape (n_tangents, n_steps, 3, 3, n_out) (the loop slices both at its step:
    moving the tangent axis behind the steps would cost more than the evaluation)."""
    times = _stage_times(n_steps, dt, dtype)

    def at_stages(ref):
        return jnp.stack(jax.vmap(jax.vmap(ref))(times), axis=2)

    return at_stages(reference), jax.vmap(lambda d: jax.jvp(at_stages, (reference,), (d,))[1])(d_reference)


def n_tangents(tangents: Any) -> int:
    """The number of tangent directions of ``(d_controller, d_reference)`` (their leading axis)."""
    leaves = jax.tree_util.tree_leaves(tangents)
    return int(leaves[0].shape[0]) if leaves else 0


def _command(controller, reference, dt, noise, dtype):
    """(step index i, state x) -> the controller's (u, aux) at t = i dt on the measured state: what a
    stored sample records (the recorders and ``trajectory_from_states``)."""

    def command(i, x):
        measured = x if noise is None else x + noise.at(i, x.shape, dtype)
        return controller(i.astype(dtype) * dt, measured, reference)

    return command


def _run(plant, controller, reference, x0, u_limit, dt, b_w, noise, tangents, *, n_steps, record, unroll, batch=None):
    """The RK4 loop. With ``tangents`` = (d_controller, d_reference) (leading axis p) the state is
    X = [x | dx_1 .. dx_p], shape (n_x, 1 + p): the forward sensitivities ride along in the same
    stages, the controller differentiated by ``jax.jvp`` at each stage (``simulate_jvp``).
    With ``batch`` (a ``_Batch``: which leaves carry a leading batch axis) the state is
    state-major, shape (n_x, B), and the recorder runs vmapped per trajectory
    (``simulate_batch``)."""
    A_p, B_p = plant.A, plant.B
    dtype = x0.dtype

    if batch is None:
        law = lambda t, x: controller(t, x, reference)[0]  # noqa: E731
        lim, w = u_limit, b_w
    else:  # state-major: x is (n_x, B), the controller vmapped over the batch's last axis
        controller, reference = batch.batch_last(controller, reference)
        c_axes, r_axes = batch.axes(controller, reference)
        law = lambda t, x: jax.vmap(  # noqa: E731
            lambda c, r, z: c(t, z, r)[0], in_axes=(c_axes, r_axes, 1), out_axes=1
        )(controller, reference, x)
        lim, w = u_limit[:, None], None if b_w is None else b_w[:, None]

    # [A B] [x; u] as one product: one dot per stage instead of two (a loop of one trajectory
    # 1.5-2x faster on the CPU, README "Speed on the CPU"). The optimisation barrier keeps it one
    # product in batched loops (vmap, state-major), where XLA would split the product of a
    # concatenation back into A x + B u (batches of 512 and 4096 7-17 % faster; the same numbers
    # for one trajectory, and no effect on the gradients).
    AB = jnp.concatenate([A_p, B_p], axis=1)

    def rhs(t, x, nz, stage):
        u = law(t, x if nz is None else x + (nz if batch is None else nz[:, None]))
        xdot = AB @ jax.lax.optimization_barrier(jnp.concatenate([x, jnp.clip(u, -lim, lim)], axis=0))
        return (xdot if w is None else xdot + w), u

    table = None
    if tangents is not None:
        d_controller, d_reference = tangents
        if getattr(controller, "reference_at_t", False) and not isinstance(reference, Setpoint):
            table = _reference_table(reference, d_reference, n_steps, dt, dtype)

        def rhs(t, X, nz, stage):  # the sensitivity form of the same right-hand side
            x, S = X[:, 0], X[:, 1:]
            if stage is None:
                ref, d_ref = reference, d_reference
            else:
                ref, d_ref = _Tabulated(stage[0]), _Tabulated(stage[1])

            def law(c, r, z):
                return c(t, z if nz is None else z + nz, r)[0]

            def one(dc, dr, dx):
                return jax.jvp(law, (controller, ref, x), (dc, dr, dx))

            u, du = jax.vmap(one, in_axes=(0, 0, 1), out_axes=(None, 1))(d_controller, d_ref, S)
            # The saturation's derivative: 1 inside the limits, 0 outside (jnp.clip's own rule, which
            # differs only where u equals a limit exactly, costs three more fusions per stage).
            u_app = jnp.clip(u, -u_limit, u_limit)
            du_app = jnp.where((jnp.abs(u) <= u_limit)[:, None], du, 0.0)
            Xdot = _narrow_matmul(A_p, X) + _narrow_matmul(B_p, jnp.concatenate([u_app[:, None], du_app], axis=1))
            if b_w is not None:
                Xdot = Xdot.at[:, 0].add(b_w)
            return Xdot, u_app  # (the recorder of a sensitivity run stores states only)

    def rk4(i, x, row):
        t = i.astype(dtype) * dt
        nz = None if noise is None else noise.at(i, x.shape[:1], dtype)

        def stage(k):
            if row is None:
                return None
            values, d_values = row
            return tuple(values[k, j] for j in range(3)), tuple(d_values[:, k, j] for j in range(3))

        k1, u = rhs(t, x, nz, stage(0))
        k2, _ = rhs(t + 0.5 * dt, x + 0.5 * dt * k1, nz, stage(1))
        k3, _ = rhs(t + 0.5 * dt, x + 0.5 * dt * k2, nz, stage(1))
        k4, _ = rhs(t + dt, x + dt * k3, nz, stage(2))
        return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4), u

    if tangents is None:
        # Under reverse mode, keep only the stages' matrix products and recompute the rest in the
        # reverse pass: fewer residuals written per step (the tuning cost's gradient ~10% faster
        # on the CPU, README "Speed on the CPU"); a forward run is unchanged.
        rk4 = jax.checkpoint(rk4, policy=jax.checkpoint_policies.dots_saveable, prevent_cse=False)

    if batch is None:
        loop = _Loop(plant.C, reference, dt, n_steps, x0, u_limit, _command(controller, reference, dt, noise, dtype))
        init, update, emit, finish = (
            functools.partial(method, loop) for method in (record.init, record.update, record.emit, record.finish)
        )
        X0 = x0
    else:
        init, update, emit, finish = _batched_recorder(
            plant, controller, reference, x0, u_limit, dt, noise, n_steps, record, batch
        )
        X0 = (x0.T if batch.x0 else jnp.broadcast_to(x0[:, None], (x0.shape[0], batch.size))).astype(dtype)

    def step(carry, i):
        x, rc = carry
        row = None
        if table is not None:
            row = (table[0][i], jax.lax.dynamic_index_in_dim(table[1], i, axis=1, keepdims=False))
        x_new, u = rk4(i, x, row)
        if tangents is None:
            rc = update(rc, i, x, x_new, u)
        return (x_new, rc), None

    carry0 = (X0, init())
    if tangents is not None:
        carry0 = (jnp.concatenate([x0[:, None], jnp.zeros((x0.shape[0], n_tangents(tangents)), dtype)], axis=1), ())
    steps = jnp.arange(n_steps, dtype=jnp.int32)
    every = record.every
    if every is None:
        (x, rc), _ = jax.lax.scan(step, carry0, steps, unroll=unroll)
        emitted = None
    elif every == 1:  # one flat loop: a nested scan of length 1 costs ~2x per step

        def flat(carry, i):
            carry, _ = step(carry, i)
            return carry, emit(carry[1], carry[0])

        (x, rc), emitted = jax.lax.scan(flat, carry0, steps, unroll=unroll)
    else:

        def block(carry, idx):
            carry, _ = jax.lax.scan(step, carry, idx, unroll=unroll)
            return carry, emit(carry[1], carry[0])

        (x, rc), emitted = jax.lax.scan(block, carry0, steps.reshape(n_steps // every, every))
    if tangents is None:
        return finish(rc, x, emitted)
    # emitted: (n_saved - 1, n_x, 1 + p); the tangents of x0 are zero.
    traj = finish(rc, x[:, 0], emitted[:, :, 0])
    dx = jnp.moveaxis(emitted[:, :, 1:], 2, 0)
    return traj, jnp.concatenate([jnp.zeros_like(dx[:, :1]), dx], axis=1)


_run_jit = jax.jit(_run, static_argnames=("n_steps", "record", "unroll", "batch"))


@functools.lru_cache(maxsize=64)
def _vmap_aware(n_steps: int, record: Recorder, unroll: int):
    """One trajectory's loop (``_run``) whose ``jax.vmap`` runs state-major.

    Under ``vmap`` over controllers, references or initial states on one plant (the plant, the
    limits, dt, the disturbance and the noise shared), the batch takes ``simulate_batch``'s loop:
    the states as one (n_states, B) array, each stage's products over contiguous rows, where a
    plain ``vmap`` carries (B, n_states) and transposes the controller's products back and forth
    (README, "Batches of controllers"). Any other batch takes the plain ``vmap``. Derivatives are the
    plain loop's (a ``custom_jvp`` whose rule is ``jax.jvp`` of it), so ``grad``, ``jacfwd``
    and their ``vmap`` are what they were; only the value of a ``vmap`` changes its loop."""

    def plain(args):
        return _run(*args, None, n_steps=n_steps, record=record, unroll=unroll)

    def tied(args):
        # plain, with every output tied to every input by a select that is never taken: under vmap
        # each output is then batched, as the vmap rule declares its outputs. (Batching fixes a
        # custom_jvp's output batch axes from the function when it is traced; its rule, batched
        # later under differentiation, must give the same.) XLA removes the select.
        never = jnp.zeros((), bool)
        for leaf in jax.tree_util.tree_leaves(args):
            if jnp.size(leaf):
                first = jnp.ravel(leaf)[0]
                never = never | (first != first)
        never = never & False
        return jax.tree_util.tree_map(lambda o: jnp.where(never, jnp.zeros_like(o), o), plain(args))

    @jax.custom_batching.custom_vmap
    def batchable(args):
        return plain(args)

    @batchable.def_vmap
    def _rule(axis_size, in_batched, args):
        (in_batched,) = in_batched  # one flag per leaf of args
        flags = [tuple(jax.tree_util.tree_leaves(b)) for b in in_batched]
        plant_b, c_b, r_b, x0_b, *shared_b = flags
        if any(plant_b) or any(any(b) for b in shared_b) or not any(c_b + r_b + x0_b):
            axes = jax.tree_util.tree_map(lambda b: 0 if b else None, in_batched)
            out = jax.vmap(plain, in_axes=(axes,), axis_size=axis_size)(args)
        else:
            plant, controller, reference, x0, *rest = args
            batch = _Batch(axis_size, c_b, r_b, x0_b[0])  # x0: one leaf
            out = _run(plant, controller, reference, x0, *rest, None, n_steps=n_steps, record=record,
                       unroll=unroll, batch=batch)  # fmt: skip
        return out, jax.tree_util.tree_map(lambda _: True, out)

    @jax.custom_jvp
    def run(args):
        return batchable(args)

    @run.defjvp
    def _run_jvp(primals, tangents):
        return jax.jvp(tied, primals, tangents)

    return run


@functools.partial(jax.jit, static_argnames=("n_steps", "record", "unroll"))
def _simulate_jit(args, *, n_steps, record, unroll):
    return _vmap_aware(n_steps, record, unroll)(args)


@dataclasses.dataclass(frozen=True)
class _Batch:
    """Which leaves of a ``simulate_batch`` run carry the batch (its leading axis, of length
    ``size``): one flag per controller leaf and per reference leaf, and whether x0 does."""

    size: int
    controller: tuple[bool, ...]
    reference: tuple[bool, ...]
    x0: bool

    def axes(self, controller: Any, reference: Any) -> tuple[Any, Any]:
        """The ``vmap`` in_axes of the controller and the reference after ``batch_last``: -1 or
        None per leaf."""
        trees = []
        for tree, flags in ((controller, self.controller), (reference, self.reference)):
            treedef = jax.tree_util.tree_structure(tree)
            trees.append(jax.tree_util.tree_unflatten(treedef, [-1 if f else None for f in flags]))
        return tuple(trees)

    def batch_last(self, controller: Any, reference: Any) -> tuple[Any, Any]:
        """The controller and the reference with each batched leaf's batch axis moved last, where
        the state-major loop has it: the law's element-wise operations on gains and on products
        of the state then batch along the same axis (no transposes inside the loop)."""
        trees = []
        for tree, flags in ((controller, self.controller), (reference, self.reference)):
            leaves, treedef = jax.tree_util.tree_flatten(tree)
            moved = [jnp.moveaxis(leaf, 0, -1) if f else leaf for leaf, f in zip(leaves, flags)]
            trees.append(jax.tree_util.tree_unflatten(treedef, moved))
        return tuple(trees)


def _batched_recorder(plant, controller, reference, x0, u_limit, dt, noise, n_steps, record, batch):
    """The recorder's init / update / emit / finish on a state-major batch: each vmapped over the
    trajectories with that trajectory's controller, reference and x0 (carries batch-first)."""
    c_axes, r_axes = batch.axes(controller, reference)
    x0_axis = 0 if batch.x0 else None
    dtype = x0.dtype

    def with_loop(method):
        def one(c, r, z0, *args):
            loop = _Loop(plant.C, r, dt, n_steps, z0, u_limit, _command(c, r, dt, noise, dtype))
            return method(loop, *args)

        return one

    def init():
        return jax.vmap(with_loop(record.init), in_axes=(c_axes, r_axes, x0_axis), axis_size=batch.size)(
            controller, reference, x0
        )

    def update(rc, i, x, x_new, u):
        one = with_loop(lambda loop, rc, x, x_new, u: record.update(loop, rc, i, x, x_new, u))
        return jax.vmap(one, in_axes=(c_axes, r_axes, x0_axis, 0, 1, 1, 1))(controller, reference, x0, rc, x, x_new, u)

    def emit(rc, x):
        return jax.vmap(with_loop(record.emit), in_axes=(c_axes, r_axes, x0_axis, 0, 1))(
            controller, reference, x0, rc, x
        )

    def finish(rc, x, emitted):
        # emitted: (n_emitted, B, ...) from emit's batch-first output
        return jax.vmap(
            with_loop(record.finish), in_axes=(c_axes, r_axes, x0_axis, 0, 1, None if emitted is None else 1)
        )(controller, reference, x0, rc, x, emitted)

    return init, update, emit, finish


def _zero_reference(plant: Model, dtype: Any) -> Setpoint:
    return Setpoint(jnp.zeros(plant.n_outputs, dtype))


def _closed_loop_rhs(plant, controller, x):
    u, _ = controller(jnp.zeros((), x.dtype), x, _zero_reference(plant, x.dtype))
    return plant.A @ x + plant.B @ u


@jax.jit
def _jacobian(plant, controller):
    x = jnp.zeros(plant.A.shape[-1], jnp.result_type(plant.A))
    return jax.jacfwd(lambda z: _closed_loop_rhs(plant, controller, z))(x)


def closed_loop_jacobian(plant: Model, controller: Any) -> jax.Array:
    """Jacobian [1/s] of the closed-loop right-hand side x -> A x + B u(0, x, 0) at rest,
    with zero tracking error and without saturation (``jax.jacfwd``).

    For the sliding mode laws this is where a smoothed switch has its steepest slope
    (sigma'(0) = 1 for ``tanh``, ``sat`` and ``smooth``: each channel adds the rate k/eps);
    ``sign`` has no finite slope and contributes nothing.
    """
    _check_loop(plant, controller)
    return _jacobian(plant, controller)


def _check_loop(plant: Any, controller: Any, batch: bool = False) -> None:
    """The checks ``simulate`` makes of a plant and a controller, for the step-size helpers:
    the types, the controller's own ``validate`` (gains of the wrong shape, an unknown
    switching) and a finite plant, so that none of them ends in a broadcasting error."""
    if not isinstance(plant, Model):
        raise TypeError(f"plant must be a jaxflex.Model (build_model), got {type(plant).__name__}")
    if not callable(controller):
        raise TypeError(f"controller must be a jaxflex.Controller, got {type(controller).__name__}")
    if not batch and hasattr(controller, "validate"):  # a batch's leaves carry a leading axis
        controller.validate(plant)
    check_model_finite(plant, "the plant")


def _rates(plant: Model, controller: Any, u_limit: Any, batch: bool, checked: bool = False) -> tuple[float, float]:
    """(fastest closed-loop rate, fastest open-loop rate or 0) [1/s]. ``checked``: the caller has made
    ``_check_loop``'s checks already (``simulate``'s own)."""
    if not checked:
        _check_loop(plant, controller, batch)
    # Concrete plant and controller inside an outer trace (e.g. jit over the reference alone): evaluate
    # the Jacobian now, operation by operation, rather than staging it into that trace; outside a
    # trace, the compiled Jacobian (one program per controller type, ~6 ms less per eager simulate).
    with jax.ensure_compile_time_eval() if tracing() else contextlib.nullcontext():
        jac = jax.vmap(_jacobian, in_axes=(None, 0))(plant, controller) if batch else _jacobian(plant, controller)
    jac = np.asarray(jac, dtype=float)
    if not np.all(np.isfinite(jac)):
        raise ValueError("the linearised closed loop is not finite: check the controller's gains and the plant")
    closed = float(np.max(np.abs(np.linalg.eigvals(jac))))
    if not batch and hasattr(controller, "rates"):
        # The law's own named rates (e.g. k/eps) are eigenvalues of the nominal loop; taking them
        # exactly keeps the bound free of the eigensolver's last-bit noise.
        closed = max([closed, *controller.rates().values()])
    open_loop = 0.0
    if u_limit is not None and np.any(np.isfinite(np.asarray(u_limit, dtype=float))):
        open_loop = float(np.max(np.abs(np.linalg.eigvals(np.asarray(plant.A, dtype=float)))))
    return closed, open_loop


def max_stable_dt(plant: Model, controller: Any, u_limit: Any = None, *, batch: bool = False) -> float:
    """Largest RK4 step [s] that ``simulate`` accepts for ``controller`` on ``plant``.

    The bound is RK4_STABILITY_LIMIT / max|mu| over the eigenvalues mu of
    ``closed_loop_jacobian`` and, when a finite ``u_limit`` can saturate the inputs, over
    those of the open-loop plant (which then take over). ``batch=True`` takes a controller
    with a leading batch axis on its leaves and returns the bound of the fastest one.
    Needs concrete values (not under ``jit``).
    """
    if not is_concrete(plant, controller):
        raise ValueError("max_stable_dt needs concrete values: call it outside jit/vmap/grad")
    closed, open_loop = _rates(plant, controller, u_limit, batch)
    return float(RK4_STABILITY_LIMIT / max(closed, open_loop, 1e-300))


def advised_dt(limit: float) -> float:
    """``limit`` (a ``max_stable_dt``) to 4 significant digits, never above what ``simulate`` accepts:
    the step an error message advises."""
    value = float(f"{limit:.4g}")
    if value <= limit * (1 + 1e-12):
        return value
    scale = 10.0 ** (np.floor(np.log10(limit)) - 3)
    return float(np.floor(limit / scale) * scale)


def check_step_size(plant: Model, controller: Any, dt: float, u_limit: Any = None, *, batch: bool = False) -> None:
    """Raise ``ValueError`` naming the fastest rate and the largest accepted dt if RK4 at
    ``dt`` would be unstable for ``controller`` on ``plant`` (concrete values only)."""
    _check_step_size(plant, controller, dt, u_limit, batch=batch)


def _check_step_size(
    plant: Model, controller: Any, dt: float, u_limit: Any = None, *, batch: bool = False, checked: bool = False
) -> None:
    if dt is None or isinstance(dt, (str, bytes, bool)) or np.ndim(dt) != 0:
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    check_positive("dt", dt)
    dt = float(dt)
    closed, open_loop = _rates(plant, controller, u_limit, batch, checked)
    fastest = max(closed, open_loop, 1e-300)
    limit = RK4_STABILITY_LIMIT / fastest
    if dt <= limit * (1 + 1e-12):
        return
    reason = f"the fastest rate of the linearised closed loop is {fastest:.4g} 1/s"
    remedy = "gains that make the loop slower"
    if open_loop >= 0.999 * fastest:
        reason = (
            f"the open-loop plant's fastest mode is {open_loop:.4g} rad/s, which governs while u_limit "
            "saturates the inputs"
        )
        remedy = "no u_limit"
    elif not batch:
        named = controller.rates() if hasattr(controller, "rates") else {}
        if named:
            name, rate = max(named.items(), key=lambda kv: kv[1])
            if rate >= 0.999 * fastest:
                reason = f"{name} = {rate:.4g} 1/s, so dt times that rate is {rate * dt:.3g}"
                remedy = "a larger gains.eps"
    raise ValueError(
        f"dt = {dt:g} s is beyond RK4's stability limit: {reason}, and dt times that rate must stay "
        f"below {RK4_STABILITY_LIMIT}. Use dt <= {advised_dt(limit):g} s (or {remedy})."
    )


def _host(value: Any, dtype: Any) -> Any:
    """``value`` as an array of ``dtype``: a concrete value that is not a JAX array stays a numpy
    array, which the loop's ``jit`` places on the device with its other arguments (an eager
    ``jnp.asarray``, ``jnp.full`` or ``jnp.broadcast_to`` is a dispatched program of its own, ~0.1-0.2 ms
    each on a 2-core host); JAX arrays and tracers go through ``jnp.asarray``."""
    if isinstance(value, jax.Array) or not is_concrete(value):
        return jnp.asarray(value, dtype=dtype)
    return np.asarray(value, dtype=dtype)


def _as_limit(u_limit: Any, n_in: int, dtype: Any) -> Any:
    if u_limit is None:
        return np.full(n_in, np.inf, dtype)
    u_limit = _host(u_limit, dtype)
    if np.ndim(u_limit) == 0 and isinstance(u_limit, np.ndarray):
        u_limit = np.full(n_in, u_limit, dtype)
    elif np.ndim(u_limit) == 0:  # a JAX array or a tracer
        u_limit = jnp.broadcast_to(u_limit, (n_in,))
    check_shape("u_limit", u_limit, (n_in,))
    return u_limit


def _steps(t_final: Any, dt: Any) -> int:
    for name, value in (("t_final", t_final), ("dt", dt)):
        if isinstance(value, jax.core.Tracer):
            raise ValueError(f"{name} must be a concrete float (it fixes the number of steps), not a traced value")
        if value is None or isinstance(value, (str, bytes, bool)) or np.ndim(value) != 0:
            raise ValueError(f"{name} must be a positive number of seconds, got {value!r}")
        check_positive(name, value)
    ratio = float(t_final) / float(dt)
    if ratio > MAX_STEPS:
        raise ValueError(
            f"t_final / dt = {float(t_final):g} s / {float(dt):g} s = {ratio:.3g} steps, more than the "
            f"{MAX_STEPS} (2**31 - 1) a run takes: use a larger dt"
        )
    n_steps = round(ratio)
    if n_steps < 1 or abs(ratio - n_steps) > 1e-6 * max(1.0, ratio):
        raise ValueError(
            f"t_final = {float(t_final):g} s must be a positive multiple of dt = {float(dt):g} s (ratio {ratio:.6g})"
        )
    return n_steps


def simulate(
    plant: Model,
    controller: Any,
    reference: Any,
    *,
    t_final: float,
    dt: float,
    x0: Any = None,
    u_limit: Any = None,
    disturbance: Any = None,
    noise: SensorNoise | None = None,
    record: Recorder | None = None,
    save_every: int | None = None,
    unroll: int = 1,
    implementation: Continuous | Sampled = CONTINUOUS,
) -> Any:
    """Simulate ``controller`` on ``plant`` tracking ``reference`` with fixed-step RK4.

    Args:
        plant: the true plant (a ``Model``); the controller holds the nominal model it was
            built on, which may differ.
        controller: a ``jaxflex.Controller`` (``DecoupledSMC.build(model, gains)``, ...).
        reference: a ``jaxflex.Reference``, or an array: a set-point per output [m]
            ([L theta_d (tip arc), modal tip displacements]; README, Model notes 10).
        t_final: horizon [s], a multiple of ``dt`` (static: it sets the number of steps).
        dt: RK4 step [s].
        x0: initial state [theta, a, theta', a'] (default: at rest, zero).
        u_limit: saturation of the applied voltages [V], scalar or per input (default: none).
        disturbance: constant generalised force on q = [theta, a_i] [N m, N], shape
            (1 + n_modes,) (default: none).
        noise: ``SensorNoise`` on the measured state (default: none).
        record: what to keep: ``Store(every)`` (default ``Store(1)``: a ``Trajectory``) or
            ``RunningMetrics(tol, explode_m)`` (``Metrics``, no stored response).
        save_every: shorthand for ``record=Store(save_every)``.
        unroll: steps per scan iteration handed to ``lax.scan`` (a performance knob).
        implementation: ``Continuous()`` (default: the law at every RK4 stage on the exact state)
            or ``Sampled(period, delay, sensors)``: the law sampled every ``period`` on what the
            sensors give, its command held and applied ``delay`` samples later; the plant may
            then have more modes than the controller's design model (a truth plant; README,
            "The real-time loop").

    Returns:
        What ``record`` returns: by default a ``Trajectory`` with ``1 + t_final / (dt * every)``
        samples, t = 0 first.

    Works under ``jit``, ``vmap`` (over the controller's and the reference's leaves, x0,
    plant, u_limit, disturbance, noise) and ``grad``. A ``vmap`` over controllers, references
    or x0 alone (one plant) integrates state-major, as ``simulate_batch`` does; derivatives
    always take the plain loop. Outside of tracing the inputs are checked first, including
    RK4's step-size limit (``max_stable_dt``).

    Example:
        >>> model = build_model(LinkParams.paper())
        >>> ctrl = DecoupledSMC.build(model, SMCGains.paper())
        >>> traj = simulate(model, ctrl, jnp.array([1.1 * jnp.pi / 4, 0.0, 0.0]), t_final=2.0, dt=1e-4)
    """
    n_steps, record = _recorder(t_final, dt, record, save_every, unroll)
    if implementation is not CONTINUOUS:
        check_implementation(implementation)
        if isinstance(implementation, Sampled):
            args, statics = _prepare_sampled(
                plant, controller, reference, dt, x0, u_limit, disturbance, noise, implementation
            )
            return _run_sampled_jit(*args, n_steps=n_steps, record=record, unroll=int(unroll), **statics)
    if is_stateful(controller):
        raise ValueError(
            f"{type(controller).__name__} carries a state from sample to sample: run it with "
            "implementation=jaxflex.Sampled(period, delay, sensors)"
        )
    args = _prepare(plant, controller, reference, dt, x0, u_limit, disturbance, noise)
    return _simulate_jit(args, n_steps=n_steps, record=record, unroll=int(unroll))


def _prepare_sampled(plant, controller, reference, dt, x0, u_limit, disturbance, noise, implementation):
    """``simulate``'s checks of a sampled run: (the loop's positional arguments, its static sizes)."""
    if not isinstance(plant, Model):
        raise TypeError(f"plant must be a jaxflex.Model (build_model), got {type(plant).__name__}")
    if not callable(controller):
        raise TypeError(f"controller must be a jaxflex.Controller, got {type(controller).__name__}")
    dtype = jnp.result_type(plant.A)
    reference = as_reference(reference, dtype)
    n_c = design_outputs(reference)
    design_modes = n_c - 1
    if not 1 <= design_modes <= plant.n_modes:
        raise ValueError(
            f"the reference has {n_c} outputs, so the controller's design model has {design_modes} modes: the plant "
            f"must have at least as many (it has {plant.n_modes})"
        )
    reference.validate(n_c)
    sensors = implementation.sensors
    if sensors is not None:
        sensors.check(plant)
        if noise is not None:
            raise ValueError("noise: give the sensors' own noise (jaxflex.Sensors) with Sampled(sensors=...), not both")
        if not getattr(controller, "reads_sensors", False):
            raise ValueError(
                f"{type(controller).__name__} is a state-feedback law and the loop measures through sensors: wrap it "
                "in jaxflex.OutputFeedback(law, estimator) (an estimator turns the sensors' vector into a state)"
            )
    elif getattr(controller, "reads_sensors", False):
        raise ValueError(
            f"{type(controller).__name__} reads sensors: give them, implementation=jaxflex.Sampled(..., sensors=...)"
        )
    n_sub = implementation.substeps(dt)
    if hasattr(controller, "check_loop"):  # (jaxflex.OutputFeedback: its delay, period and sensors)
        controller.check_loop(implementation)
    if (
        getattr(controller, "reads_sensors", False)
        and getattr(controller, "u_limit", 0) is None
        and u_limit is not None
    ):
        # the plant saturates: tell the estimator the applied (clipped) input
        controller = dataclasses.replace(controller, u_limit=_as_limit(u_limit, plant.n_inputs, dtype))
    design = truncate(plant, design_modes) if is_concrete(plant) else None
    if design is not None and hasattr(controller, "validate") and is_concrete(controller):
        controller.validate(design)
    n_x = plant.n_states
    x0 = np.zeros(n_x, dtype) if x0 is None else jnp.asarray(x0, dtype=dtype)
    check_shape("x0", x0, (n_x,))
    u_limit_arr = _as_limit(u_limit, plant.n_inputs, dtype)
    b_w = _disturbance_force(plant, disturbance, dtype)
    if noise is not None:
        check_shape("noise.std", noise.std, (2 * n_c,))
        _check_std(noise.std)
    if is_concrete(x0, u_limit_arr):
        if not np.all(np.isfinite(np.asarray(x0))):
            raise ValueError(f"x0 must be finite, got {fmt(x0)}")
        lim = np.asarray(u_limit_arr)
        if np.any(np.isnan(lim) | (lim <= 0)):
            raise ValueError(f"u_limit must be > 0 per input [V] (+inf: no limit), got {fmt(lim)}")
    if is_concrete(plant, controller, implementation):
        check_model_finite(plant, "the plant")
        if implementation.integrator == "rk4":
            check_rk4_between_samples(plant, float(dt))
        check_sampled_stability(plant, controller, implementation, design_modes)
    args = (plant, controller, reference, x0, u_limit_arr, _host(dt, dtype), b_w, noise, implementation)
    return args, {"n_sub": n_sub, "design_modes": design_modes}


def _leaf_flags(name: str, tree: Any, axes: Any) -> tuple[bool, ...]:
    """One flag per leaf of ``tree``: whether ``axes`` (0 / None, a pytree prefix of ``tree``) batches it."""
    if axes is None or _is_axis(axes):
        return tuple(axes is not None for _ in jax.tree_util.tree_leaves(tree))
    try:
        full = jax.tree_util.tree_map(
            lambda a, sub: jax.tree_util.tree_map(lambda _: a, sub), axes, tree, is_leaf=lambda a: a is None
        )
    except (ValueError, TypeError) as err:
        raise ValueError(
            f"{name}: the axes must be 0, None or a pytree prefix of the {name} with 0/None leaves ({err})"
        ) from None
    paths = jax.tree_util.tree_flatten_with_path(full, is_leaf=lambda a: a is None)[0]
    for path, f in paths:
        if f is None or _is_axis(f):
            continue
        where = jax.tree_util.keystr(path) or "(the root)"
        got = (
            f"an array of shape {tuple(np.shape(f))}"
            if isinstance(f, (jax.Array, np.ndarray)) and np.ndim(f)
            else f"{f!r} ({type(f).__name__})"
        )
        raise ValueError(
            f"{name}: axes leaf {where} is {got}, not a batch axis: every leaf of the axes must be 0 (an int: "
            "batched along its leading axis) or None (shared), e.g. ctrl.replace(gains=SMCGains(0, 0, 0), "
            'feedback=None, G=None) batches the gains alone (README, "Batches of controllers")'
        )
    return tuple(f is not None for _, f in paths)


def _is_axis(value: Any) -> bool:
    """``value`` is the batch axis 0 (an int, not a bool or an array)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)) and value == 0


def _batch_size(name: str, tree: Any, flags: tuple[bool, ...], sizes: dict[str, int]) -> None:
    for leaf, batched in zip(jax.tree_util.tree_leaves(tree), flags):
        if batched:
            if jnp.ndim(leaf) < 1:
                raise ValueError(f"{name}: a batched leaf needs a leading batch axis, got a scalar")
            sizes.setdefault(f"{name} (leaf of shape {jnp.shape(leaf)})", int(jnp.shape(leaf)[0]))


def _check_batched_gains(controllers: Any, flags: tuple[bool, ...], size: int) -> None:
    """What each controller's ``validate`` checks of its ``SMCGains`` (finite and > 0), over every
    element of the batch at once: ``simulate_batch`` runs the controller's own ``validate`` on its
    first element only (the shapes and the structure are every element's). Concrete leaves only."""
    from .controllers import SMCGains

    gains_ids = {}
    for path, node in jax.tree_util.tree_flatten_with_path(controllers, is_leaf=lambda n: isinstance(n, SMCGains))[0]:
        if isinstance(node, SMCGains):
            prefix = jax.tree_util.keystr(path).lstrip(".")
            gains_ids.update({id(getattr(node, f)): f"{prefix}.{f}" for f in ("lam", "k", "eps")})
    for leaf, batched in zip(jax.tree_util.tree_leaves(controllers), flags):
        name = gains_ids.get(id(leaf))
        if name is None or not is_concrete(leaf):
            continue
        arr = np.asarray(leaf, dtype=float)
        bad = ~(np.isfinite(arr) & (arr > 0))  # NaN: bad
        if not np.any(bad):
            continue
        if not batched:  # shared: as the first element's validate says it
            check_positive(name, arr)
        j = int(np.argmax(np.any(bad.reshape(bad.shape[0], -1), axis=1)))
        what = "finite" if not np.all(np.isfinite(arr[j])) else "> 0"
        raise ValueError(f"{name} must be {what} in every batch element: element {j} (of {size}) has {fmt(arr[j])}")


def _element(tree: Any, flags: tuple[bool, ...], j: int) -> Any:
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return jax.tree_util.tree_unflatten(treedef, [leaf[j] if f else leaf for leaf, f in zip(leaves, flags)])


def _stacked(tree: Any, flags: tuple[bool, ...], size: int) -> Any:
    """Every leaf with the leading batch axis (shared leaves broadcast): what ``batch=True`` of
    the step-size helpers takes."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return jax.tree_util.tree_unflatten(
        treedef, [leaf if f else jnp.broadcast_to(leaf, (size, *jnp.shape(leaf))) for leaf, f in zip(leaves, flags)]
    )


def simulate_batch(
    plant: Model,
    controllers: Any,
    reference: Any,
    *,
    t_final: float,
    dt: float,
    axes: Any = 0,
    reference_axes: Any = None,
    x0: Any = None,
    u_limit: Any = None,
    disturbance: Any = None,
    noise: SensorNoise | None = None,
    record: Recorder | None = None,
    save_every: int | None = None,
    unroll: int = 1,
    implementation: Continuous | Sampled = CONTINUOUS,
) -> Any:
    """``jax.vmap(simulate)`` over a batch of controllers (and references, initial states) on
    one plant, integrated state-major: the loop carries the states as one (n_states, B) array.

    Each RK4 stage then makes the plant's products one (n, n) x (n, B) matrix product over
    contiguous rows and every element-wise operation runs along the batch, where a plain
    ``vmap`` carries (B, n_states) and works on rows of n_states (1.5-2.4x slower on the CPU,
    ``jaxflex bench`` row 2). ``jax.vmap(simulate, in_axes=...)`` over controllers, references
    or x0 takes this loop too and gives the same numbers; ``simulate_batch`` states the batch
    (``axes``) and checks it. Works under ``jit``, ``grad`` and sharding of the batch (put the
    batched leaves on a mesh: the batch axis is the states' last).

    Args:
        plant: the one plant of every trajectory (vmap ``simulate`` over plants instead).
        controllers: a controller whose batched leaves carry a leading batch axis of length B.
        reference: a reference (or a set-point array), shared unless ``reference_axes`` says.
        axes: which controller leaves are batched, as ``vmap``'s ``in_axes`` for the
            controllers: 0 (every leaf), or a pytree prefix of the controller with 0 (batched)
            or None (shared) leaves, e.g. ``ctrl.replace(gains=SMCGains(0, 0, 0), feedback=None,
            G=None)`` for a gain sweep over one decoupling.
        reference_axes: the same for the reference (default None: shared).
        x0: initial state, shape (n_states,) shared or (B, n_states) per trajectory.
        t_final, dt, u_limit, disturbance, noise, record, save_every, unroll, implementation: as
            ``simulate`` (shared by every trajectory). A ``Sampled`` batch runs ``jax.vmap`` of the
            sampled loop (batch-major), its first element checked as ``simulate`` checks one run.

    Returns:
        What ``jax.vmap(simulate)`` returns: ``record``'s result with a leading batch axis.
    """
    n_steps, record = _recorder(t_final, dt, record, save_every, unroll)
    c_flags = _leaf_flags("controllers", controllers, axes)
    if not callable(controllers):
        raise TypeError(f"controllers must be a jaxflex.Controller, got {type(controllers).__name__}")
    dtype = jnp.result_type(plant.A) if isinstance(plant, Model) else None
    reference = as_reference(reference, dtype)
    r_flags = _leaf_flags("reference", reference, reference_axes)
    sizes: dict[str, int] = {}
    _batch_size("controllers", controllers, c_flags, sizes)
    _batch_size("reference", reference, r_flags, sizes)
    x0_batched = x0 is not None and jnp.ndim(x0) == 2
    if x0_batched:
        sizes.setdefault(f"x0 (shape {jnp.shape(x0)})", int(jnp.shape(x0)[0]))
    if not sizes:
        raise ValueError("simulate_batch: nothing is batched (axes, reference_axes and x0 leave every leaf shared)")
    if len(set(sizes.values())) > 1:
        listed = ", ".join(f"{k}: {v}" for k, v in sizes.items())
        raise ValueError(f"simulate_batch: the batched leaves disagree on the batch size B ({listed})")
    size = next(iter(sizes.values()))
    if size < 1:
        raise ValueError("simulate_batch: the batch is empty (B = 0)")
    first = _element(controllers, c_flags, 0)
    x0_one = None if x0 is None else (jnp.asarray(x0)[0] if x0_batched else x0)
    if implementation is not CONTINUOUS:
        check_implementation(implementation)
    if isinstance(implementation, Sampled):
        r_one = _element(reference, r_flags, 0)
        args, statics = _prepare_sampled(plant, first, r_one, dt, x0_one, u_limit, disturbance, noise, implementation)
        _check_batched_gains(controllers, c_flags, size)
        c_axes = jax.tree_util.tree_unflatten(
            jax.tree_util.tree_structure(controllers), [0 if f else None for f in c_flags]
        )
        r_axes = jax.tree_util.tree_unflatten(
            jax.tree_util.tree_structure(reference), [0 if f else None for f in r_flags]
        )
        x0_all = jnp.asarray(x0, dtype=args[3].dtype) if x0_batched else args[3]
        if x0_batched:
            check_shape("x0", x0_all, (size, plant.n_states))

        def one(c, r, z0):
            return _run_sampled_jit(plant, c, r, z0, *args[4:], n_steps=n_steps, record=record, unroll=int(unroll),
                                    **statics)  # fmt: skip

        return jax.vmap(one, in_axes=(c_axes, r_axes, 0 if x0_batched else None))(controllers, reference, x0_all)
    if is_stateful(controllers):
        raise ValueError(
            f"{type(controllers).__name__} carries a state from sample to sample: run it with "
            "implementation=jaxflex.Sampled(period, delay, sensors)"
        )
    # One trajectory's checks (types, shapes, the plant), the step size then for the whole batch.
    args = _prepare(plant, first, _element(reference, r_flags, 0), dt, x0_one, u_limit, disturbance, noise, step=False)
    _check_batched_gains(controllers, c_flags, size)
    if is_concrete(plant, controllers, u_limit):
        check_step_size(plant, _stacked(controllers, c_flags, size), float(dt), u_limit, batch=True)
    if x0_batched:
        x0 = jnp.asarray(x0, dtype=args[3].dtype)
        check_shape("x0", x0, (size, plant.n_states))
        if is_concrete(x0) and not np.all(np.isfinite(np.asarray(x0))):
            raise ValueError("x0 must be finite")
    else:
        x0 = args[3]
    batch = _Batch(size, c_flags, r_flags, x0_batched)
    return _run_jit(
        plant,
        controllers,
        reference,
        x0,
        *args[4:],
        None,
        n_steps=n_steps,
        record=record,
        unroll=int(unroll),
        batch=batch,
    )


def _recorder(t_final: Any, dt: Any, record: Any, save_every: Any, unroll: Any) -> tuple[int, Recorder]:
    n_steps = _steps(t_final, dt)
    if record is not None and save_every is not None:
        raise ValueError("give record= or save_every=, not both")
    if record is None:
        record = Store(1 if save_every is None else save_every)
    if isinstance(record, Store) and isinstance(record.every, np.integer):
        record = Store(int(record.every))
    if not isinstance(record, Recorder):
        raise TypeError(f"record must be a jaxflex recorder (Store, RunningMetrics), got {type(record).__name__}")
    record.check(n_steps)
    if not isinstance(unroll, (int, np.integer)) or unroll < 1:
        raise ValueError(f"unroll must be a positive integer, got {unroll!r}")
    return n_steps, record


def _disturbance_force(plant: Model, disturbance: Any, dtype: Any) -> Any:
    """b_w = [0; M^-1 w] of a constant generalised force w on q = [theta, a_i] (checked; None for none),
    padded with a 0 for a motor's current (``jaxflex.with_motor``)."""
    if disturbance is None:
        return None
    n_q, n_x = 1 + plant.n_modes, plant.n_states
    check_numeric("disturbance", disturbance)
    w = jnp.asarray(disturbance, dtype=dtype)
    check_shape("disturbance", w, (n_q,))
    if is_concrete(w) and not np.all(np.isfinite(np.asarray(w))):
        raise ValueError(f"disturbance must be finite [N m on theta, N on each a_i], shape ({n_q},), got {fmt(w)}")
    parts = [jnp.zeros(n_q, dtype), jnp.linalg.solve(plant.M, w)]
    if n_x > 2 * n_q:
        parts.append(jnp.zeros(n_x - 2 * n_q, dtype))
    return jnp.concatenate(parts)


def _prepare(plant, controller, reference, dt, x0, u_limit, disturbance, noise, step: bool = True) -> tuple:
    """``simulate``'s checks of its inputs; the positional arguments of the loop (``_run``)."""
    if not isinstance(plant, Model):
        raise TypeError(f"plant must be a jaxflex.Model (build_model), got {type(plant).__name__}")
    if not callable(controller):
        raise TypeError(f"controller must be a jaxflex.Controller, got {type(controller).__name__}")
    if int(plant.A.shape[-1]) != 2 * (1 + plant.n_modes):
        raise ValueError(
            "plant has motor electrics (jaxflex.with_motor): a truth plant for the sampled loop, where the controller "
            "reads only its sensors; run it with implementation=jaxflex.Sampled(period, delay, sensors)"
        )

    n_out, n_in, n_x = plant.n_outputs, plant.n_inputs, plant.n_states
    dtype = jnp.result_type(plant.A)
    reference = as_reference(reference, dtype)
    if hasattr(controller, "validate"):
        controller.validate(plant)
    reference.validate(n_out)
    x0 = np.zeros(n_x, dtype) if x0 is None else jnp.asarray(x0, dtype=dtype)  # zeros: see _host
    check_shape("x0", x0, (n_x,))
    u_limit_given = u_limit  # as given (None or concrete), for the step-size check inside an outer trace
    u_limit = _as_limit(u_limit, n_in, dtype)
    b_w = _disturbance_force(plant, disturbance, dtype)
    if noise is not None:
        check_shape("noise.std", noise.std, (n_x,))
        _check_std(noise.std)
    if is_concrete(x0, u_limit):
        if not np.all(np.isfinite(np.asarray(x0))):
            raise ValueError(f"x0 must be finite, got {fmt(x0)}")
        # One rule for limits: finite and > 0, or +inf for no limit (-inf and NaN are refused).
        lim = np.asarray(u_limit)
        if np.any(np.isnan(lim) | (lim <= 0)):
            raise ValueError(f"u_limit must be > 0 per input [V] (+inf: no limit), got {fmt(lim)}")
    if is_concrete(plant, controller, u_limit_given):
        check_model_finite(plant, "the plant")
        if step:  # the plant and the controller were checked above
            _check_step_size(plant, controller, float(dt), u_limit_given, checked=True)

    return plant, controller, reference, x0, u_limit, _host(dt, dtype), b_w, noise


def _check_tangents(name: str, tangent: Any, primal: Any, p: int) -> None:
    """Every leaf of ``tangent`` must be the matching leaf of ``primal`` with a leading axis of p."""
    t_leaves, t_tree = jax.tree_util.tree_flatten(tangent)
    p_leaves, p_tree = jax.tree_util.tree_flatten(primal)
    if t_tree != p_tree:
        raise ValueError(f"tangents: {name} must have the structure of the {name} ({p_tree}), got {t_tree}")
    for t, v in zip(t_leaves, p_leaves):
        if jnp.shape(t) != (p, *jnp.shape(v)):
            raise ValueError(
                f"tangents: every {name} leaf needs shape (n_tangents, *leaf.shape) = {(p, *jnp.shape(v))}, "
                f"got {jnp.shape(t)}"
            )


def simulate_jvp(
    plant: Model,
    controller: Any,
    reference: Any,
    tangents: tuple[Any, Any],
    *,
    t_final: float,
    dt: float,
    x0: Any = None,
    u_limit: Any = None,
    disturbance: Any = None,
    noise: SensorNoise | None = None,
    save_every: int | None = None,
    unroll: int = 1,
) -> tuple[Trajectory, jax.Array]:
    """``simulate`` and the forward sensitivities of its stored states, in one RK4 loop.

    ``tangents = (d_controller, d_reference)``: p directions in the controller's and the
    reference's leaves, pytrees of their structure whose leaves carry a leading axis of p
    (for the tuner: ``jax.jvp`` of its parameter map along each basis vector). Each RK4
    stage carries X = [x | dx_1 .. dx_p]: the controller is differentiated there by
    ``jax.jvp`` (vmapped over the p directions), the plant's products act on all columns at
    once. For a few directions this is the cheapest derivative of a whole run (no stored
    residuals, no reverse pass); ``tuning``'s forward-mode gradient is built on it.

    For a controller whose ``reference_at_t`` is true (every built-in law: it reads the
    reference at its own ``t`` only) the reference and its tangents are evaluated at every
    stage time ahead of the loop, vectorised, instead of inside it.

    Returns:
        (trajectory, dx): ``simulate``'s ``Trajectory`` (``Store(save_every)``) and dx of
        shape (p, n_saved, n_states), dx[j] the derivative of ``trajectory.x`` along
        direction j (zero at t = 0: x0 is not differentiated). The states equal
        ``simulate``'s to round-off; the plant, x0, u_limit, the disturbance and the noise
        are held fixed.
    """
    n_steps, record = _recorder(t_final, dt, None, save_every, unroll)
    args = _prepare(plant, controller, reference, dt, x0, u_limit, disturbance, noise)
    reference = args[2]
    if not (isinstance(tangents, (tuple, list)) and len(tangents) == 2):
        raise ValueError("tangents must be a pair (d_controller, d_reference)")
    d_controller, d_reference = tangents
    if isinstance(d_reference, (jax.Array, np.ndarray)) and isinstance(reference, Setpoint):
        d_reference = Setpoint(jnp.asarray(d_reference, dtype=args[3].dtype))
    p = n_tangents((d_controller, d_reference))
    if p < 1:
        raise ValueError("tangents: give at least one direction (a leading axis of length >= 1)")
    _check_tangents("controller", d_controller, controller, p)
    _check_tangents("reference", d_reference, reference, p)
    return _run_jit(*args, (d_controller, d_reference), n_steps=n_steps, record=record, unroll=int(unroll))


def trajectory_from_states(
    plant: Model,
    controller: Any,
    reference: Any,
    xs: jax.Array,
    *,
    dt: Any,
    save_every: int = 1,
    u_limit: Any = None,
    noise: SensorNoise | None = None,
) -> Trajectory:
    """The ``Trajectory`` that ``simulate`` returns, rebuilt from its stored states ``xs``.

    ``xs`` of shape (n_saved, n_states), stored every ``save_every`` steps of ``dt`` [s] from
    t = 0; the commands, outputs and the reference are evaluated as ``simulate`` evaluates
    them. Pure JAX and differentiable in every argument: with ``simulate_jvp`` it gives a
    cost of a run as a function of (parameters, states), whose reverse pass over the stored
    samples is cheap next to one through the RK4 loop.
    """
    dtype = xs.dtype
    reference = as_reference(reference, dtype)
    u_limit = _as_limit(u_limit, plant.n_inputs, dtype)
    dt = jnp.asarray(dt, dtype=dtype)
    command = _command(controller, reference, dt, noise, dtype)
    loop = _Loop(plant.C, reference, dt, (xs.shape[0] - 1) * int(save_every), xs[0], u_limit, command)
    return Store(int(save_every)).finish(loop, (), xs[-1], xs[1:])
