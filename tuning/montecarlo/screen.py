"""One-at-a-time screening: which source of uncertainty breaks the controller?"""

from __future__ import annotations

import dataclasses
from typing import IO, Any

import jax

import jaxflex as jf

from ..problem import TuningProblem
from ..sampling import Uncertainty
from .study import SampleStream, monte_carlo


def screen_sources(uncertainty: Uncertainty, what: str = "screen") -> list[tuple[str, float]]:
    """The sources ``screen`` varies one at a time: (field, spread), then ("patch_shift_m", m)."""
    sources = [(name, float(v)) for name, v in uncertainty.relative.items() if v > 0]
    if uncertainty.patch_shift_m > 0:
        sources.append(("patch_shift_m", float(uncertainty.patch_shift_m)))
    if not sources:
        raise ValueError(f"{what}: the uncertainty varies no parameter (every spread is 0)")
    return sources


def screen(
    controller: Any,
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
        controller, problem: as for ``monte_carlo``.
        key: PRNG key of every row (the rows differ only in what is varied).
        n: samples per row.
        uncertainty: the full distribution (default ``Uncertainty()``); its noise,
            disturbance and initial deflection are kept in every row.
        progress: one progress bar over the rows (on stderr or the given stream).
        **kwargs: passed to ``monte_carlo`` (spec, batch_size, devices, nominal_params (the
            samples spread around it), ...).

    Returns:
        ``{"rows": [...], "all": {...}, "n": n}``; each row holds ``source``, ``spread``,
        ``pass_rate``, ``diverged``, ``over_voltage`` (samples over any limit, not
        diverged), ``not_settled`` and the p50 / worst ``input_gain_error`` (``None`` for a
        controller without one).
    """
    uncertainty = Uncertainty() if uncertainty is None else uncertainty
    if not isinstance(uncertainty, Uncertainty):
        raise ValueError(f"uncertainty must be a tuning.Uncertainty, got {type(uncertainty).__name__}")
    uncertainty.validate()
    sources = screen_sources(uncertainty)
    bar = None
    if progress:
        bar = jf.io.Progress(len(sources) + 1, "screen", stream=None if progress is True else progress)

    def row(source: str, spread: float | None, unc: Uncertainty) -> dict[str, Any]:
        samples = SampleStream.create(key, n, unc, kwargs.get("nominal_params"))
        res = monte_carlo(controller, samples, problem, uncertainty=unc, progress=False, **kwargs)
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
