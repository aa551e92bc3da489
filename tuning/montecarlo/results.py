"""``MonteCarloResult``: the per-sample metrics of a study, its deviations and its summary."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np

import jaxflex as jf

#: Per-sample metric arrays, in the order of ``jf.Metrics``' fields.
METRIC_KEYS = ("peak_voltage_V", "settle_time_s", "max_modal_tip_m", "slew_time_s", "max_tip_m", "final_error_m")


@dataclasses.dataclass
class MonteCarloResult:
    """Outcome of ``monte_carlo``.

    Attributes:
        per_sample: name -> numpy array with the sample axis first: ``peak_voltage_V``
            (n, n_inputs), ``settle_time_s`` (n,; inf: not settled), ``max_modal_tip_m``
            (n, n_modes), ``slew_time_s`` (n,; joint settled and tip inside its band; inf:
            not done), ``max_tip_m`` (n,), ``final_error_m`` (n, n_outputs), ``diverged`` (n,),
            ``diverged_step`` (n,; the RK4 step it diverged at, -1 if not), ``passed`` (n,),
            ``index`` (n,), ``input_gain_error`` (n,; the controller's
            ``input_gain_error(plant)`` on the sample's plant, e.g. max |C A_p B_p G - I| of
            ``jf.DecoupledSMC``; NaN for a controller without one). Metrics of diverged
            samples are NaN, except ``input_gain_error`` (a property of the plant).
        deviation: name -> the sampled deviations (``Samples.deviation``) as numpy arrays.
        summary: pass rate, failure counts, statistics, sensitivities and the settings
            (JSON-ready; ``summary["failures"]["diverged_indices"]`` lists the diverged samples).
        nominal: the same per-sample entries for the nominal plant under the same controller.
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

    @property
    def metrics(self) -> jf.Metrics:
        """The per-sample metrics as a ``jf.Metrics`` of numpy arrays (NaN where diverged)."""
        ps = self.per_sample
        return jf.Metrics(*(ps[k] for k in METRIC_KEYS), diverged_step=ps["diverged_step"])


def metrics_dict(metrics: jf.Metrics, input_gain_error: Any) -> dict[str, np.ndarray]:
    """Per-sample entries of a batch of ``jf.Metrics``: a diverged sample's metrics become NaN."""
    metrics = jax.tree_util.tree_map(np.asarray, metrics)
    div_step = metrics.diverged_step
    diverged = div_step >= 0
    out = {}
    for key in METRIC_KEYS:
        value = getattr(metrics, key)
        mask = diverged.reshape(diverged.shape + (1,) * (value.ndim - 1))
        out[key] = np.where(mask, np.nan, value)
    out["diverged"] = diverged
    out["diverged_step"] = div_step
    out["input_gain_error"] = np.asarray(input_gain_error)  # a property of the plant: kept when diverged
    return out


def passed(m: dict[str, np.ndarray], spec: jf.Spec, t_final: float) -> np.ndarray:
    """``spec.passed`` of per-sample entries (a resolved ``jf.Spec``; a diverged sample fails)."""
    metrics = jf.Metrics(*(m[k] for k in METRIC_KEYS), diverged_step=m["diverged_step"])
    return np.asarray(spec.passed(metrics, t_final))


def nominal_report(nominal: dict[str, Any]) -> dict[str, Any]:
    """The nominal plant's entries as JSON-ready values."""
    return {
        "peak_voltage_V": np.asarray(nominal["peak_voltage_V"], float).tolist(),
        "settle_time_s": float(nominal["settle_time_s"]),
        "max_modal_tip_m": np.asarray(nominal["max_modal_tip_m"], float).tolist(),
        "slew_time_s": float(nominal["slew_time_s"]),
        "max_tip_m": float(nominal["max_tip_m"]),
        "final_error_m": np.asarray(nominal["final_error_m"], float).tolist(),
        "diverged": bool(nominal["diverged"]),
        "passed": bool(nominal["passed"]),
        "input_gain_error": float(nominal["input_gain_error"]),
    }
