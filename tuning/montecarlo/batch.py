"""The batch runner: one controller on a batch of sampled plants, jitted and sharded over devices.

Every sample's plant is built from its own ``LinkParams`` by ``jf.build_model`` inside
``vmap`` (one FEM eigenproblem per sample), each device's share on that device in a program
of its own, and then closed with the controller through the one integrator, ``jf.simulate``,
in one program sharded over the devices:

* ``"stream"``: ``record=jf.RunningMetrics(tol, explode_m)``, the metrics kept in the scan
  carry (memory independent of the horizon, resolution ``dt``);
* ``"simulate"``: ``record=jf.Store(save_every)`` and ``jf.trajectory_metrics`` on the stored
  response (resolution ``dt * save_every``, memory ~ horizon).

Both get the sample's initial tip deflection (``x0``), its constant joint torque
(``disturbance=[tau, 0, ...]``) and its sensor noise (``jf.SensorNoise``). The sample axis
is split over a ``Mesh`` with ``shard_map`` (even on one device, so that every device count
runs the same per-device program and the numbers agree to the last bit).

The plants are not built inside the sharded program: on jax 0.10's CPU runtime, with several
host devices, a ``shard_map`` program that holds both the FEM eigenproblem and the closed-loop
scan never returns (README, Monte Carlo robustness, "Several CPU devices on jax 0.10").
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

import jaxflex as jf

from ..sampling import Samples

ENGINES = ("stream", "simulate")
AXIS = "samples"


@dataclasses.dataclass(frozen=True)
class BatchConfig:
    """The static settings of a batch (hashable: one compiled program per setting)."""

    engine: str
    t_final: float
    dt: float
    tol: float
    explode_m: float
    save_every: int
    noisy: bool
    disturbed: bool
    saturate: bool
    unroll: int
    n_elements: int
    n_modes: int
    cross: bool
    tip_tol_m: float = 1e-4  # the tip band of the slew time [m]
    truth_modes: int = 0  # > n_modes: each sample's plant is its truth model with this many modes
    motor: tuple[float, ...] | None = None  # (R, L, k_t, k_b) of the truth plant's motor electrics


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Shared:
    """What every sample of a batch shares (replicated over the devices).

    Attributes:
        controller: the ``jf.Controller`` under test (built on the nominal model).
        reference: the ``jf.Reference`` it tracks.
        u_limit: saturation of the applied voltages [V] per input (``None``: none).
        noise_std: sensor-noise standard deviation per state (``None``: noiseless).
        implementation: ``jf.Continuous()`` or ``jf.Sampled(...)``; a sampled loop's sensors get each
            sample's own noise key (folded into theirs).
    """

    controller: Any
    reference: Any
    u_limit: jax.Array | None
    noise_std: jax.Array | None
    implementation: Any = dataclasses.field(default_factory=jf.Continuous)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Items:
    """The per-sample inputs of a batch, each with the sample axis first.

    Attributes:
        params: ``jf.LinkParams`` of each sample's plant.
        tip_deflection: initial tip deflection in the first mode [m].
        disturbance_torque: constant joint torque [N m].
        noise_key: raw PRNG key data of each sample's sensor noise.
        noise_on: 1 for a sample, 0 for the (noiseless) nominal plant.
    """

    params: jf.LinkParams
    tip_deflection: jax.Array
    disturbance_torque: jax.Array
    noise_key: jax.Array
    noise_on: jax.Array

    def __len__(self) -> int:
        return int(np.shape(self.tip_deflection)[0])

    def take(self, idx: Any) -> Items:
        return jax.tree_util.tree_map(lambda a: a[idx], self)


def items_of(samples: Samples, nominal: jf.LinkParams | None = None) -> Items:
    """Batch inputs of ``samples``, with the ``nominal`` plant appended last (noiseless, undisturbed)."""
    n = len(samples)
    items = Items(
        samples.params,
        samples.tip_deflection,
        samples.disturbance_torque,
        samples.noise_key,
        jnp.ones(n, samples.tip_deflection.dtype),
    )
    if nominal is None:
        return items
    nom = Items(
        jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], nominal),
        jnp.zeros(1, items.tip_deflection.dtype),
        jnp.zeros(1, items.disturbance_torque.dtype),
        jnp.zeros((1, *items.noise_key.shape[1:]), items.noise_key.dtype),
        jnp.zeros(1, items.noise_on.dtype),
    )
    return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), items, nom)


def build_plant(cfg: BatchConfig, params: jf.LinkParams) -> jf.Model:
    """The model of one sample's parameters (pure JAX): its truth model with ``cfg.truth_modes`` modes
    when that is more than the design model's."""
    if cfg.truth_modes > cfg.n_modes:
        n_el = max(cfg.n_elements, jf.plant.min_elements(cfg.truth_modes))
        plant = jf.truth_model(params, cfg.truth_modes, n_el, pzt_cross_stiffness=cfg.cross)
    else:
        plant = jf.build_model(params, cfg.n_elements, cfg.n_modes, pzt_cross_stiffness=cfg.cross)
    return plant if cfg.motor is None else jf.with_motor(plant, jf.MotorElectrics(*map(jnp.asarray, cfg.motor)))


def run_one(cfg: BatchConfig, shared: Shared, plant: jf.Model, item: Items) -> tuple[jf.Metrics, jax.Array]:
    """(``jf.Metrics``, input-gain error) of one sample on its plant (pure JAX)."""
    dtype = plant.M.dtype
    n_q = 1 + plant.n_modes
    # An initial tip deflection in the first mode: phi_1(L) a_1 = tip (a motor's current, if any, at 0).
    x0 = jnp.zeros(plant.n_states, dtype).at[1].set(item.tip_deflection / plant.phi_tip[0])
    disturbance = jnp.zeros(n_q, dtype).at[0].set(item.disturbance_torque) if cfg.disturbed else None
    noise = jf.SensorNoise(item.noise_key, item.noise_on * shared.noise_std) if cfg.noisy else None
    implementation = shared.implementation
    sensors = getattr(implementation, "sensors", None)
    if sensors is not None:  # each sample's own sensor noise
        key = jax.random.fold_in(jax.random.wrap_key_data(sensors.key_data), item.noise_key[0])
        key = jax.random.fold_in(key, item.noise_key[-1])
        # the nominal plant (noise_on 0) is read without noise; quantisation stays
        own = sensors.replace(key_data=jax.random.key_data(key), tach_std=sensors.tach_std * item.noise_on,
                              film_std=sensors.film_std * item.noise_on)  # fmt: skip
        implementation = implementation.replace(sensors=own)
        noise = None
    run = functools.partial(
        jf.simulate,
        plant,
        shared.controller,
        shared.reference,
        t_final=cfg.t_final,
        dt=cfg.dt,
        x0=x0,
        u_limit=shared.u_limit,
        disturbance=disturbance,
        noise=noise,
        unroll=cfg.unroll,
        implementation=implementation,
    )
    if cfg.engine == "stream":
        metrics = run(record=jf.RunningMetrics(cfg.tol, cfg.explode_m, tip_tol_m=cfg.tip_tol_m))
    else:
        traj = run(record=jf.Store(cfg.save_every))
        metrics = jf.trajectory_metrics(traj, cfg.tol, cfg.explode_m, every=cfg.save_every, tip_tol_m=cfg.tip_tol_m)
    if hasattr(shared.controller, "input_gain_error"):
        gain_error = jnp.asarray(shared.controller.input_gain_error(plant), dtype)
    else:
        gain_error = jnp.full((), jnp.nan, dtype)
    return metrics, gain_error


@functools.lru_cache(maxsize=32)
def batch_fn(devices: tuple, cfg: BatchConfig):
    """A jitted function of (shared, plants, items) -> (metrics, input-gain errors), sharded over ``devices``."""
    batched = jax.vmap(functools.partial(run_one, cfg), in_axes=(None, 0, 0))
    # shard_map even on one device: every device count then runs the same per-device
    # program, so the numbers agree to the last bit, not just to round-off.
    mesh = Mesh(np.array(devices), (AXIS,))
    sharded = jax.shard_map(batched, mesh=mesh, in_specs=(P(), P(AXIS), P(AXIS)), out_specs=P(AXIS), check_vma=False)
    return jax.jit(sharded), mesh


@functools.lru_cache(maxsize=32)
def plants_fn(cfg: BatchConfig):
    """A jitted ``vmap`` of ``build_plant`` (run on one device at a time, a program of its own)."""
    return jax.jit(jax.vmap(functools.partial(build_plant, cfg)))


def resolve_devices(devices: int | Sequence[Any] | None) -> tuple:
    """The devices to shard over: ``None`` (all JAX sees), a count, or a list of devices."""
    available = jax.devices()
    if devices is None:
        return tuple(available)
    if isinstance(devices, (int, np.integer)) and not isinstance(devices, bool):
        if not 1 <= devices <= len(available):
            raise ValueError(f"devices must lie in [1, {len(available)}] (the devices JAX sees), got {devices}")
        return tuple(available[:devices])
    try:
        devs = tuple(devices)
    except TypeError:
        raise ValueError(f"devices must be None, a count or a list of JAX devices, got {devices!r}") from None
    if not devs or not all(isinstance(d, jax.Device) for d in devs):
        raise ValueError(f"devices must be None, a count or a non-empty list of JAX devices, got {devices!r}")
    return devs


def _build_sharded(cfg: BatchConfig, params: jf.LinkParams, devices: tuple, sharding: NamedSharding) -> jf.Model:
    """The plants of ``params``, each device's share built on that device by the same program
    (``plants_fn``: the same per-device shape, hence bit-identical plants for any device count),
    assembled into arrays sharded like the items."""
    k = len(jax.tree_util.tree_leaves(params)[0]) // len(devices)
    build = plants_fn(cfg)
    parts = [
        build(jax.device_put(jax.tree_util.tree_map(lambda a, i=i: a[i * k : (i + 1) * k], params), d))
        for i, d in enumerate(devices)
    ]

    def assemble(*shards):
        shape = (k * len(devices), *shards[0].shape[1:])
        return jax.make_array_from_single_device_arrays(shape, sharding, list(shards))

    return jax.tree_util.tree_map(assemble, *parts)


def run_batch(cfg: BatchConfig, shared: Shared, items: Items, devices: tuple) -> tuple[jf.Metrics, jax.Array]:
    """Metrics and input-gain errors of one batch; with several devices the outputs are sharded over them.

    ``len(items)`` must be a multiple of ``len(devices)``.
    """
    fn, mesh = batch_fn(devices, cfg)
    n = len(items)
    if n % len(devices):
        raise ValueError(f"a batch of {n} samples cannot be split evenly over {len(devices)} devices")
    sharding = NamedSharding(mesh, P(AXIS))
    plants = _build_sharded(cfg, items.params, devices, sharding)
    items = jax.device_put(items, sharding)
    shared = jax.device_put(shared, NamedSharding(mesh, P()))
    return fn(shared, plants, items)
