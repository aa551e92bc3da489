"""The XLA:CPU small-loop option set on ``import jaxflex`` (README, "Speed on the CPU")."""

from __future__ import annotations

import importlib.metadata
import json
import os
import pathlib
import subprocess
import sys

import pytest

from jaxflex import _xla

OPTION = _xla.SMALL_LOOP_OPTION
ENTRY = f"{OPTION}={_xla.SMALL_LOOP_BYTES}"


@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        ("", f"--xla_backend_extra_options={ENTRY}"),
        (
            "--xla_force_host_platform_device_count=4",
            f"--xla_force_host_platform_device_count=4 --xla_backend_extra_options={ENTRY}",
        ),
        # Into the user's own list of backend options, not a second flag that would replace it.
        (
            "--xla_backend_extra_options=a=1 --xla_dump_to=/tmp/d",
            f"--xla_backend_extra_options=a=1,{ENTRY} --xla_dump_to=/tmp/d",
        ),
        ("--xla_backend_extra_options=", f"--xla_backend_extra_options={ENTRY}"),
        # The user's own threshold wins.
        (f"--xla_backend_extra_options={OPTION}=0", f"--xla_backend_extra_options={OPTION}=0"),
    ],
)
def test_the_option_joins_the_users_flags(flags, expected):
    assert _xla.with_small_loop_option(flags) == expected


def test_configure_respects_the_opt_out_old_jaxlib_and_runs_once():
    env = {"XLA_FLAGS": "--xla_cpu_enable_fast_math=false"}
    assert _xla.configure(env, jaxlib_version="0.10.2")
    assert env["XLA_FLAGS"] == f"--xla_cpu_enable_fast_math=false --xla_backend_extra_options={ENTRY}"
    assert not _xla.configure(env, jaxlib_version="0.10.2")  # already there: unchanged
    kept = {_xla.OPT_OUT: "1"}
    assert not _xla.configure(kept, jaxlib_version="0.10.2") and "XLA_FLAGS" not in kept
    old = {}
    assert not _xla.configure(old, jaxlib_version="0.6.2") and "XLA_FLAGS" not in old
    assert _xla.configure(new := {}, jaxlib_version="0.12.1.dev20260101") and OPTION in new["XLA_FLAGS"]


SCRIPT = r"""
import json, os
import jax
import jaxflex as jf
from benchmarks import bench as b

loop = b.paper_loop(0.05, 1e-4)
final = b.jaxflex_final_state(loop)
txt = jax.jit(final).lower(loop.controller, loop.reference).compile().as_text()
g = loop.controller.gains
batch = b.batch_controllers(loop, *(jax.numpy.broadcast_to(v, (8,) + v.shape) for v in (g.lam, g.k, g.eps)))
vtxt = jax.jit(jax.vmap(final, in_axes=(b.batch_axes(loop), None))).lower(batch, loop.reference).compile().as_text()
x = jf.simulate(loop.model, loop.controller, loop.reference, t_final=loop.t_final, dt=loop.dt, u_limit=loop.u_limit).x
print("RESULT " + json.dumps({"flags": os.environ.get("XLA_FLAGS", ""), "one_kernel": "xla_cpu_small_call" in txt,
                              "batch_one_kernel": "xla_cpu_small_call" in vtxt, "x": x.tolist()}))
"""


def _run(env_extra: dict[str, str]) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", _xla.OPT_OUT)}
    env.update(env_extra, JAX_PLATFORMS="cpu")
    root = pathlib.Path(__file__).resolve().parent.parent
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT], env=env, cwd=root, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT "))
    return json.loads(line[len("RESULT ") :])


def test_one_trajectory_compiles_as_one_kernel_with_the_same_numbers():
    import numpy as np

    on = _run({})
    off = _run({_xla.OPT_OUT: "1"})
    assert OPTION in on["flags"] and OPTION not in off["flags"]
    # One trajectory's RK4 loop is one compiled function with the option (and, on jaxlib < 0.12,
    # dispatched kernels without it: jax 0.12's own default already compiles this short loop as
    # one); a batch of 8 moves more than the threshold per step and is left as it was.
    assert on["one_kernel"]
    if _xla._version(importlib.metadata.version("jaxlib"))[:2] < (0, 12):
        assert not off["one_kernel"]
    assert not on["batch_one_kernel"] and not off["batch_one_kernel"]
    x_on, x_off = np.asarray(on["x"]), np.asarray(off["x"])
    scale = np.abs(x_off).max(axis=0)
    assert np.max(np.abs(x_on - x_off) / scale) <= 1e-12
