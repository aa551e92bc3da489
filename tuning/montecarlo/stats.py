"""Statistics of a study: metric columns, summaries and rank sensitivities (numpy)."""

from __future__ import annotations

from typing import Any

import numpy as np

import jaxflex as jf

STAT_KEYS = ("mean", "p5", "p50", "p95", "worst")

#: Columns that describe the plant, not the run: their statistics include diverged samples.
PLANT_COLUMNS = ("input_gain_error",)

INPUT_NAMES = ("motor", "pzt1", "pzt2", "pzt3", "pzt4")


def columns(per_sample: dict[str, np.ndarray], n_modes: int) -> dict[str, np.ndarray]:
    """Scalar metric columns (one value per sample) with readable names."""
    n_in = per_sample["peak_voltage_V"].shape[1]
    inputs = ["motor"] + [f"pzt{i + 1}" for i in range(n_in - 1)]
    outputs = ["joint"] + [f"mode{i + 1}" for i in range(n_modes)]
    cols = {f"peak_voltage_{name}_V": per_sample["peak_voltage_V"][:, j] for j, name in enumerate(inputs)}
    cols["settle_time_s"] = per_sample["settle_time_s"]
    cols["slew_time_s"] = per_sample["slew_time_s"]
    cols["max_tip_m"] = per_sample["max_tip_m"]
    cols.update({f"max_modal_tip_mode{i + 1}_m": per_sample["max_modal_tip_m"][:, i] for i in range(n_modes)})
    cols.update(
        {f"abs_final_error_{name}_m": np.abs(per_sample["final_error_m"][:, j]) for j, name in enumerate(outputs)}
    )
    cols["input_gain_error"] = per_sample["input_gain_error"]
    return cols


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


def slew_time_percentiles(per_sample: dict[str, np.ndarray], q: tuple[float, ...] = (50, 95)) -> list[float | None]:
    """Percentiles [s] of the slew time over every sample: a diverged (NaN) or unfinished (inf)
    slew counts as infinitely late, and a percentile that falls on one is ``None``."""
    slew = np.asarray(per_sample["slew_time_s"], dtype=float)
    slew = np.where(np.isnan(slew), np.inf, slew)  # (np.nan_to_num would also turn inf into the largest float)
    with np.errstate(invalid="ignore"):  # inf - inf between two unfinished samples
        values = np.percentile(slew, q)
    return [float(v) if np.isfinite(v) else None for v in values]


def stats(x: np.ndarray) -> dict[str, float | int | None]:
    """n, mean, p5, p50, p95 and worst (largest) of a sample (``None`` for an empty one)."""
    if x.size == 0:
        return {"n": 0, **{k: None for k in STAT_KEYS}}
    p5, p50, p95 = np.percentile(x, [5, 50, 95])
    return {
        "n": int(x.size),
        "mean": float(np.mean(x)),
        "p5": float(p5),
        "p50": float(p50),
        "p95": float(p95),
        "worst": float(np.max(x)),
    }


def _rank(x: np.ndarray) -> np.ndarray:
    order = np.argsort(x, kind="stable")
    r = np.empty(x.size)
    r[order] = np.arange(x.size)
    return r


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation of two samples (0 when either is constant or n < 3)."""
    if x.size < 3:
        return 0.0
    rx, ry = _rank(x), _rank(y)
    sx, sy = rx.std(), ry.std()
    if sx == 0 or sy == 0:
        return 0.0
    return float(np.mean((rx - rx.mean()) * (ry - ry.mean())) / (sx * sy))


def summarize(
    per_sample: dict[str, np.ndarray],
    deviation: dict[str, np.ndarray],
    spec: jf.Spec,
    t_final: float,
    n_modes: int,
) -> dict[str, Any]:
    """Pass rate, failure counts, statistics and rank sensitivities of per-sample results.

    ``spec`` is resolved (``jf.Spec.resolved``). Statistics are over the samples that did
    not diverge (the plant columns: over every sample with a finite value); the settle
    time's are over those that also settled (``n_not_settled`` counts the others).
    ``worst`` is the largest value. ``sensitivity[metric][deviation]`` is the Spearman rank
    correlation between them.
    """
    n = per_sample["diverged"].shape[0]
    ok = ~per_sample["diverged"]
    limits = np.asarray(spec.u_limit_V)
    with np.errstate(invalid="ignore"):
        over = per_sample["peak_voltage_V"] > limits[None, :]
        done = per_sample["settle_time_s"] if spec.tip_tol_m is None else per_sample["slew_time_s"]
        settled = np.isfinite(done)
        modal_bad = np.any(per_sample["max_modal_tip_m"] > spec.max_modal_tip_m, axis=1)
    settle_max = spec.settle_max(t_final)
    cols = columns(per_sample, n_modes)
    table = {}
    for name, col in cols.items():
        x = col[np.isfinite(col)] if name in PLANT_COLUMNS else col[ok]
        if name in ("settle_time_s", "slew_time_s"):
            x = x[np.isfinite(x)]
        table[name] = stats(x)
    devs = deviation_columns(deviation)
    sensitivity = {}
    for name, col in cols.items():
        mask = (True if name in PLANT_COLUMNS else ok) & np.isfinite(col)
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
            "settle_time": int((ok & settled & (done > settle_max)).sum()),
            "modal_tip": int((ok & modal_bad).sum()),
        },
        "n_not_settled": int((ok & ~settled).sum()),
        "stats": table,
        "sensitivity": sensitivity,
    }
