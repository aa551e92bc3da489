"""The uncertainty distribution: defaults, reproducibility, bounds and clear errors."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import jaxflex as jf
from tuning.sampling import (
    DEFAULT_PATCH_SHIFT_M,
    DEFAULT_RELATIVE,
    STRUCTURAL_FIELDS,
    Uncertainty,
    parse_spread,
    sample,
)


def test_same_key_same_samples_and_prefix_property():
    a = sample(jax.random.key(3), 50)
    b = sample(jax.random.key(3), 50)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # Sample i depends on (key, i) only: a shorter draw and an offset draw are slices of it.
    head = sample(jax.random.key(3), 20)
    tail = sample(jax.random.key(3), 30, start=20)
    np.testing.assert_array_equal(np.asarray(head.params.E), np.asarray(a.params.E[:20]))
    np.testing.assert_array_equal(np.asarray(tail.params.d31), np.asarray(a.params.d31[20:]))
    other = sample(jax.random.key(4), 50)
    assert not np.allclose(np.asarray(other.params.E), np.asarray(a.params.E))


def test_uniform_spreads_stay_within_their_half_widths():
    nominal = jf.LinkParams.paper()
    s = sample(jax.random.key(0), 2000)
    for name, spread in DEFAULT_RELATIVE.items():
        rel = np.asarray(getattr(s.params, name)) / np.asarray(getattr(nominal, name)) - 1.0
        assert np.all(np.abs(rel) <= spread * (1 + 1e-12)), name
        # Uniform on [-spread, spread]: the extremes are reached and the std is spread / sqrt(3).
        assert np.abs(rel).max() > 0.95 * spread, name
        np.testing.assert_allclose(rel.std(), spread / np.sqrt(3), rtol=0.1, err_msg=name)
        np.testing.assert_allclose(np.asarray(s.deviation[name]), rel, rtol=1e-9, atol=1e-15)
    shift = np.asarray(s.params.r_s) - np.asarray(nominal.r_s)
    np.testing.assert_allclose(np.asarray(s.params.r_e) - np.asarray(s.params.r_s), 0.025, rtol=1e-9)
    assert np.all(np.abs(shift) <= 1e-3 + 1e-15) and np.abs(shift).max() > 0.9e-3
    # Fields without a spread keep their nominal value.
    np.testing.assert_array_equal(np.asarray(s.params.L), 1.1)
    np.testing.assert_array_equal(np.asarray(s.tip_deflection), 0.0)
    s.params.validate()


def test_normal_kind_is_truncated_and_conditions_are_drawn():
    unc = Uncertainty(
        relative={"E": 0.1}, patch_shift_m=0.0, kind="normal", tip_deflection_m=2e-3, disturbance_torque_Nm=0.01
    )
    s = sample(jax.random.key(1), 4000, unc)
    rel = np.asarray(s.params.E) / 6.9e10 - 1
    assert np.abs(rel).max() <= 0.3 + 1e-12
    np.testing.assert_allclose(rel.std(), 0.1, rtol=0.08)
    np.testing.assert_allclose(np.asarray(s.tip_deflection).std(), 2e-3, rtol=0.08)
    np.testing.assert_allclose(np.asarray(s.disturbance_torque).std(), 0.01, rtol=0.08)
    np.testing.assert_array_equal(np.asarray(s.params.rho), 2700.0)
    assert set(s.deviation) == {"E"}


def test_a_seed_for_a_key_is_refused_with_the_fix():
    with pytest.raises(
        TypeError, match=r"key must be a JAX PRNG key.*got 3 \(int\): for seed 3, pass jax.random.key\(3\)"
    ):
        sample(3, 4)
    with pytest.raises(TypeError, match=r"key must be a JAX PRNG key"):
        sample("0", 4)


@pytest.mark.parametrize(
    ("unc", "message"),
    [
        (Uncertainty(relative={"Young": 0.1}), "unknown or fixed field 'Young'"),
        (Uncertainty(relative={"r_s": 0.1}), "patch_shift_m"),
        (Uncertainty(relative={"E": 1.5}), r"relative\['E'\] = 1.5 must lie in \[0, 1\)"),
        (Uncertainty(relative={"xi": 0.5}, kind="normal"), "3 sigma"),
        (Uncertainty(kind="gauss"), "kind must be one of"),
        (Uncertainty(tip_deflection_m=-1.0), "tip_deflection_m must be a finite number >= 0"),
        (Uncertainty(noise_std=[1.0, -1.0]), "noise_std"),
    ],
)
def test_bad_distributions_name_the_field(unc, message):
    with pytest.raises(ValueError, match=message):
        sample(jax.random.key(0), 4, unc)


def test_non_physical_samples_are_refused_before_simulation():
    # Patches 25 mm from the hub shifted by up to 20 cm would leave the beam.
    nominal = jf.LinkParams.paper()
    unc = Uncertainty(relative={}, patch_shift_m=0.2)
    with pytest.raises(ValueError, match="not physical"):
        sample(jax.random.key(0), 200, unc, nominal)
    with pytest.raises(ValueError, match="positive integer"):
        sample(jax.random.key(0), 0)


def test_presets_scale_and_override():
    assert Uncertainty.preset() == Uncertainty()
    structural = Uncertainty.preset("structural")
    assert set(structural.relative) == set(STRUCTURAL_FIELDS) == {"E", "rho", "J_m", "B_m", "xi"}
    assert structural.patch_shift_m == 0.0
    assert all(structural.relative[k] == DEFAULT_RELATIVE[k] for k in STRUCTURAL_FIELDS)
    half = Uncertainty.preset("default", scale=0.5, spreads={"d31": 0.02, "B_m": 0.0}, kind="normal")
    assert half.relative["E"] == pytest.approx(0.025) and half.relative["d31"] == 0.02 and "B_m" not in half.relative
    assert half.patch_shift_m == pytest.approx(0.5 * DEFAULT_PATCH_SHIFT_M) and half.kind == "normal"
    assert Uncertainty.preset("none", spreads={"E": 0.01}, patch_shift_m=2e-4).relative == {"E": 0.01}
    # A structural sample leaves the actuator constants and the patches at their nominal values.
    s = sample(jax.random.key(1), 16, structural)
    p0 = jf.LinkParams.paper()
    for name in ("k_m", "d31", "E_c", "r_s"):
        np.testing.assert_array_equal(np.asarray(getattr(s.params, name))[0], np.asarray(getattr(p0, name)))
    assert np.ptp(np.asarray(s.params.B_m)) > 0
    with pytest.raises(ValueError, match="preset must be one of"):
        Uncertainty.preset("robust")
    with pytest.raises(ValueError, match="scale must be a finite number >= 0"):
        Uncertainty.preset(scale=-1.0)
    with pytest.raises(ValueError, match="unknown or fixed field 'Q'"):
        Uncertainty.preset(spreads={"Q": 0.1})
    with pytest.raises(ValueError, match="unknown or fixed field 'Young'"):
        Uncertainty.preset(spreads={"Young": 0.0})  # a zero spread of a typo is still a typo
    with pytest.raises(ValueError, match=r"relative\['xi'\] = 1.5 .*after scaling the 'default' preset by scale = 3"):
        Uncertainty.preset(scale=3.0)
    with pytest.raises(ValueError, match="scale must be a finite number"):
        Uncertainty.preset(scale=True)


def test_parse_spread():
    assert parse_spread("d31=0.05") == ("d31", 0.05)
    assert parse_spread(" E = 1e-2") == ("E", 0.01)
    for bad in ("d31", "=0.1", "d31=five"):
        with pytest.raises(ValueError, match="NAME=VALUE"):
            parse_spread(bad)


def test_every_distribution_of_one_kind_shares_one_compiled_sampler():
    from tuning import sampling

    nominal = jf.LinkParams.paper()
    draw = sampling._sampler("uniform")
    before = draw._cache_size()
    one = sample(jax.random.key(2), 8, Uncertainty(relative={"E": 0.1}, patch_shift_m=0.0))
    both = sample(jax.random.key(2), 8, Uncertainty(relative={"E": 0.1, "rho": 0.05}, patch_shift_m=1e-3))
    sample(jax.random.key(2), 8, Uncertainty())
    assert draw._cache_size() - before <= 1  # three distributions, at most one new program
    # A field without a spread keeps its nominal value exactly, and so do patches that do not shift.
    for name in ("rho", "d31", "J_m", "r_s", "r_e"):
        value = np.asarray(getattr(nominal, name))
        np.testing.assert_array_equal(np.asarray(getattr(one.params, name)), np.broadcast_to(value, (8, *value.shape)))
    assert set(one.deviation) == {"E"} and set(both.deviation) == {"E", "rho", "patch_shift"}
    # A field's draw does not depend on which other fields vary.
    np.testing.assert_array_equal(np.asarray(one.params.E), np.asarray(both.params.E))
    assert not np.array_equal(np.asarray(both.params.r_s), np.asarray(one.params.r_s))
