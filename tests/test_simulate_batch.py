"""``simulate_batch``: the state-major batch of one plant equals ``vmap`` of ``simulate``."""

import dataclasses
import os
import subprocess
import sys

import jax
import jax.extend.core
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf

L = 1.1
KW = dict(t_final=0.2, dt=1e-4)


@pytest.fixture(scope="module")
def setup():
    model = jf.build_model(jf.LinkParams.paper())
    ctrl = jf.DecoupledSMC.build(model, jf.SMCGains.paper())
    lam = jnp.array([[10.0, 10.0, 10.0], [5.0, 20.0, 8.0], [15.0, 7.0, 12.0], [8.0, 12.0, 9.0]])
    k = jnp.array([[10.0, 0.1, 0.01], [4.0, 0.2, 0.02], [12.0, 0.05, 0.005], [6.0, 0.1, 0.02]])
    ctrls = ctrl.replace(gains=jf.SMCGains(lam, k, k / 1000))
    axes = ctrl.replace(gains=jf.SMCGains(0, 0, 0), feedback=None, G=None)
    return model, ctrls, axes


def _close(a, b, rtol=1e-10):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape
        finite = np.isfinite(y)
        assert np.array_equal(finite, np.isfinite(x))
        scale = np.abs(y[finite]).max() if finite.any() else 1.0
        np.testing.assert_allclose(x[finite], y[finite], rtol=rtol, atol=rtol * scale)


def _vmapped(model, ctrls, axes, reference, ref_axes=None, x0=None, **kw):
    x0_axis = None if x0 is None or jnp.ndim(x0) == 1 else 0
    return jax.vmap(lambda c, r, z: jf.simulate(model, c, r, x0=z, **kw), in_axes=(axes, ref_axes, x0_axis))(
        ctrls, reference, x0
    )


def _looped(model, ctrls, axes, reference, **kw):
    """One ``simulate`` per controller of the batch, stacked: the reference of both batched forms."""
    from jaxflex._integrate import _leaf_flags

    flags = _leaf_flags("controllers", ctrls, axes)
    leaves, treedef = jax.tree_util.tree_flatten(ctrls)
    size = next(leaf.shape[0] for leaf, f in zip(leaves, flags) if f)
    runs = [
        jf.simulate(model, treedef.unflatten([x[j] if f else x for x, f in zip(leaves, flags)]), reference, **kw)
        for j in range(size)
    ]
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *runs)


def _scan_carries(jaxpr):
    """The carry shapes of every scan in a (closed) jaxpr, nested ones included."""
    shapes = []
    for eqn in jaxpr.jaxpr.eqns if hasattr(jaxpr, "jaxpr") else jaxpr.eqns:
        if eqn.primitive.name == "scan":
            if "num_consts" in eqn.params:  # jax 0.10
                n_c, n_carry = eqn.params["num_consts"], eqn.params["num_carry"]
                carry = eqn.invars[n_c : n_c + n_carry]
            else:  # jax 0.12: the inputs as a flat tree of (constants, carry, scanned inputs)
                _, carry, _ = eqn.params["ft_in"].update(eqn.invars).unpack()
            shapes += [tuple(v.aval.shape) for v in carry]
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            shapes += _scan_carries(sub)
    return shapes


def test_equals_vmap_of_simulate_for_trajectories_and_metrics(setup):
    model, ctrls, axes = setup
    y_ref = jnp.array([L * np.pi / 4, 1e-4, 1e-5])
    for record in (jf.Store(1), jf.Store(500), jf.RunningMetrics()):
        kw = dict(record=record, u_limit=[10.0, 200.0, 200.0], **KW)
        a = jf.simulate_batch(model, ctrls, y_ref, axes=axes, **kw)
        b = _vmapped(model, ctrls, axes, y_ref, **kw)
        c = _looped(model, ctrls, axes, y_ref, **kw)
        assert type(a) is type(b) is type(c)
        _close(a, c)
        _close(b, c)
        _close(a, b)
    traj = jf.simulate_batch(model, ctrls, y_ref, axes=axes, save_every=500, **KW)
    assert traj.x.shape == (4, 5, 6) and traj.u.shape == (4, 5, 3)
    # The batch really differs: four gain sets, four responses.
    assert float(jnp.min(jnp.abs(traj.x[1:, -1, 0] - traj.x[0, -1, 0]))) > 1e-6


def test_batched_reference_initial_state_and_disturbance(setup):
    model, ctrls, axes = setup
    stop = jnp.array([[0.8, 0.0, 0.0], [0.5, 0.0, 0.0], [-0.3, 0.0, 0.0], [0.2, 0.0, 0.0]])
    slews = jf.QuinticSlew(
        jnp.zeros((4, 3)), stop, jnp.array([0.1, 0.15, 0.12, 0.2]), jnp.array([0.0, 0.01, 0.02, 0.0])
    )
    x0 = jnp.zeros((4, 6)).at[:, 1].set(jnp.array([1e-4, -2e-4, 0.0, 5e-5]))
    kw = dict(disturbance=jnp.array([0.01, 0.0, 0.0]), save_every=100, **KW)
    a = jf.simulate_batch(model, ctrls, slews, axes=axes, reference_axes=0, x0=x0, **kw)
    b = _vmapped(model, ctrls, axes, slews, 0, x0, **kw)
    _close(a, b)
    # A shared controller with batched references alone is a batch too.
    one = jax.tree_util.tree_map(lambda g: g[1], ctrls.gains)
    a = jf.simulate_batch(model, ctrls.replace(gains=one), slews, axes=None, reference_axes=0, **kw)
    b = jax.vmap(lambda r: jf.simulate(model, ctrls.replace(gains=one), r, **kw))(slews)
    _close(a, b)


def test_jit_grad_and_a_controller_written_outside_the_library(setup):
    model, ctrls, axes = setup
    y_ref = jnp.array([L * np.pi / 4, 0.0, 0.0])

    def final(fn, lam):
        c = ctrls.replace(gains=jf.SMCGains(lam, ctrls.gains.k, ctrls.gains.eps))
        return jnp.sum(fn(c)[:, :1] ** 2)

    batch = lambda c: jf.simulate_batch(model, c, y_ref, axes=axes, save_every=2000, **KW).x[:, -1]  # noqa: E731
    vmapped = lambda c: _vmapped(model, c, axes, y_ref, save_every=2000, **KW).x[:, -1]  # noqa: E731
    g1 = jax.jit(jax.grad(lambda lam: final(batch, lam)))(ctrls.gains.lam)
    g2 = jax.grad(lambda lam: final(vmapped, lam))(ctrls.gains.lam)
    assert float(jnp.max(jnp.abs(g1))) > 0
    _close(g1, g2, rtol=1e-8)

    from test_custom_controller import HubPD  # a law the library does not know

    pd = HubPD.build(model)
    pds = dataclasses.replace(pd, kp=jnp.array([5.0, 9.0, 14.0]), kd=jnp.array([3.0, 4.0, 5.0]))
    pd_axes = dataclasses.replace(pd, kp=0, kd=0, c1=None, c1a=None)
    a = jf.simulate_batch(model, pds, y_ref, axes=pd_axes, save_every=500, **KW)
    b = jax.vmap(lambda c: jf.simulate(model, c, y_ref, save_every=500, **KW), in_axes=(pd_axes,))(pds)
    _close(a, b)


def test_vmap_of_simulate_runs_state_major_with_the_plain_derivatives(setup):
    model, ctrls, axes = setup
    y_ref = jnp.array([L * np.pi / 4, 0.0, 0.0])
    kw = dict(save_every=500, **KW)

    def final(c):
        return jf.simulate(model, c, y_ref, **kw).x[-1]

    batched = jax.vmap(final, in_axes=(axes,))
    # A batch of controllers on one plant integrates state-major: the loop carries (n_states, B).
    assert (6, 4) in _scan_carries(jax.make_jaxpr(batched)(ctrls))
    assert (4, 6) not in _scan_carries(jax.make_jaxpr(batched)(ctrls))
    _close(batched(ctrls), _looped(model, ctrls, axes, y_ref, **kw).x[:, -1])

    # Derivatives take the plain loop: the gradient of the batch equals each trajectory's own.
    def batch_cost(lam):
        return jnp.sum(batched(ctrls.replace(gains=jf.SMCGains(lam, ctrls.gains.k, ctrls.gains.eps)))[:, 0] ** 2)

    def one_cost(lam_j, j):
        c = jax.tree_util.tree_map(lambda g: g[j], ctrls.gains)
        return jnp.sum(final(ctrls.replace(gains=jf.SMCGains(lam_j, c.k, c.eps)))[0] ** 2)

    lam = ctrls.gains.lam
    g = jax.jit(jax.grad(batch_cost))(lam)
    want = jnp.stack([jax.grad(one_cost)(lam[j], j) for j in range(4)])
    assert float(jnp.min(jnp.abs(want))) > 0
    _close(g, want, rtol=1e-10)
    _close(jax.jit(jax.jacfwd(batch_cost))(lam), want, rtol=1e-10)
    _close(jax.vmap(jax.grad(one_cost))(lam, jnp.arange(4)), want, rtol=1e-10)

    # A batch of plants keeps the plain vmap (each trajectory's own matrices): (B, n_states).
    params = jf.LinkParams.paper()
    plants = jax.vmap(jf.build_model)(
        jax.tree_util.tree_map(lambda *a: jnp.stack(a), params, params.replace(E=params.E * 1.05))
    )
    ctrl = jax.tree_util.tree_map(lambda g: g[0], ctrls.gains)
    one = ctrls.replace(gains=ctrl)
    on_plants = jax.vmap(lambda p: jf.simulate(p, one, y_ref, **kw).x[-1])
    assert (2, 6) in _scan_carries(jax.make_jaxpr(on_plants)(plants))
    looped = jnp.stack(
        [jf.simulate(jf.build_model(p), one, y_ref, **kw).x[-1] for p in (params, params.replace(E=params.E * 1.05))]
    )
    _close(on_plants(plants), looped)


def test_vmap_of_simulate_composes_with_every_transformation(setup):
    model, ctrls, _ = setup
    ctrl = ctrls.replace(gains=jax.tree_util.tree_map(lambda g: g[0], ctrls.gains))
    y_ref = jnp.array([L * np.pi / 4, 0.0, 0.0])
    kw = dict(t_final=0.05, dt=1e-4, save_every=100)

    def final(lam, x0=None, noise=None):
        c = ctrl.replace(gains=jf.SMCGains(lam, ctrl.gains.k, ctrl.gains.eps))
        return jf.simulate(model, c, y_ref, x0=x0, noise=noise, **kw).x[-1]

    lams = jnp.array([1.0, 1.3, 0.8])[:, None] * ctrl.gains.lam[None, :]
    one = jnp.stack([final(lam) for lam in lams])
    _close(jax.vmap(jax.vmap(final))(jnp.stack([lams, lams])), jnp.stack([one, one]))  # nested
    x0s = jnp.zeros((3, 6)).at[:, 1].set(jnp.array([0.0, 1e-4, -1e-4]))
    _close(jax.vmap(lambda z: final(lams[0], z))(x0s), jnp.stack([final(lams[0], z) for z in x0s]))
    noise = lambda k: jf.SensorNoise.create(k, jnp.full(6, 1e-6))  # noqa: E731 (batched noise: the plain vmap)
    keys = jax.random.split(jax.random.key(0), 3)
    _close(
        jax.vmap(lambda k: final(lams[0], None, noise(k)))(keys),
        jnp.stack([final(lams[0], None, noise(k)) for k in keys]),
    )
    cost = lambda lam: jnp.sum(final(lam) ** 2)  # noqa: E731
    values, _ = jax.linearize(jax.vmap(final), lams)
    _close(values, one)
    hessian = jax.hessian(cost)(lams[1])
    assert float(jnp.max(jnp.abs(hessian))) > 0
    _close(jax.vmap(jax.hessian(cost))(lams)[1], hessian)


SHARDED = """
import jax, numpy as np
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jaxflex as jf
from jax.sharding import Mesh, NamedSharding, PartitionSpec
assert len(jax.devices()) == 2, jax.devices()
model = jf.build_model(jf.LinkParams.paper())
ctrl = jf.DecoupledSMC.build(model, jf.SMCGains.paper())
lam = jnp.array([[10.0, 10.0, 10.0], [5.0, 20.0, 8.0], [15.0, 7.0, 12.0], [8.0, 12.0, 9.0]])
ctrls = ctrl.replace(gains=jf.SMCGains(lam, 10.0 * lam / lam[:1], lam / lam[:1] / 100.0))
axes = ctrl.replace(gains=jf.SMCGains(0, 0, 0), feedback=None, G=None)
sharding = NamedSharding(Mesh(np.array(jax.devices()), ("b",)), PartitionSpec("b"))
sharded = ctrls.replace(gains=jax.tree_util.tree_map(lambda g: jax.device_put(g, sharding), ctrls.gains))
y_ref = jnp.array([1.1 * np.pi / 4, 0.0, 0.0])
run = jax.jit(lambda c: jf.simulate_batch(model, c, y_ref, axes=axes, t_final=0.2, dt=1e-4, save_every=2000).x)
a, b = np.asarray(run(sharded)), np.asarray(run(ctrls))
assert len(run(sharded).sharding.device_set) == 2
np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(b).max())
print("ok", np.abs(a - b).max())
"""


def test_sharded_batch_equals_one_device():
    """Two forced CPU devices (a subprocess: the device count is fixed when JAX starts)."""
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    out = subprocess.run([sys.executable, "-c", SHARDED], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.startswith("ok")


def test_errors_name_the_batch(setup):
    model, ctrls, axes = setup
    y_ref = jnp.zeros(3)
    with pytest.raises(ValueError, match="nothing is batched"):
        jf.simulate_batch(model, ctrls, y_ref, axes=None, **KW)
    with pytest.raises(ValueError, match="disagree on the batch size"):
        jf.simulate_batch(model, ctrls, y_ref, axes=axes, x0=jnp.zeros((3, 6)), **KW)
    with pytest.raises(ValueError, match=r"must be 0 .* or None"):
        jf.simulate_batch(
            model, ctrls, y_ref, axes=ctrls.replace(gains=jf.SMCGains(1, 1, 1), feedback=None, G=None), **KW
        )
    with pytest.raises(ValueError, match="pytree prefix"):
        jf.simulate_batch(model, ctrls, y_ref, axes=(0, None), **KW)
    fast = ctrls.replace(gains=jf.SMCGains(ctrls.gains.lam, ctrls.gains.k, ctrls.gains.eps.at[2, 0].set(1e-5)))
    with pytest.raises(ValueError, match="beyond RK4's stability limit"):
        jf.simulate_batch(model, fast, y_ref, axes=axes, **KW)
    with pytest.raises(ValueError, match="multiple of dt"):
        jf.simulate_batch(model, ctrls, y_ref, axes=axes, t_final=0.2, dt=3e-4)
