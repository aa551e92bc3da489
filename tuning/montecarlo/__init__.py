"""Monte Carlo robustness of a controller, and a memory-bounded robust tuning cost.

The controller (any ``jf.Controller``) is designed on the nominal model; every sample's
plant is built from its own ``LinkParams`` by ``jaxflex.build_model`` inside ``vmap`` (one
FEM eigenproblem per sample) and driven by that controller through ``jf.simulate``, the one
RK4 integrator. Per sample the study reports ``jf.Metrics`` (peak commanded voltage per
input, joint settle time, peak modal tip contribution, final error, the step the loop
diverged at) and the controller's input-gain error on the plant; the summary gives the pass
rate against a ``jf.Spec`` and mean / p5 / p50 / p95 / worst of every metric over the
samples that did not diverge.

A sample has diverged when its state, outputs or commands become non-finite or an output
exceeds ``explode_m``: its metrics are reported as NaN and it counts as a failure, so the
statistics of the others stay finite.

Modules, one concept each:

* ``results``: ``MonteCarloResult`` and the per-sample entries;
* ``batch``: the jitted batch of closed loops, sharded over devices (``shard_map``);
* ``study``: ``monte_carlo`` and ``SampleStream`` (samples drawn a batch at a time);
* ``partial``: the batches done, kept on disk so that an interrupted study resumes;
* ``screen``: ``screen``, one source of uncertainty at a time;
* ``stats``: metric columns, summaries, Spearman rank sensitivities;
* ``robust``: ``robust_evaluate``, ``robust_cost`` and ``build_plants`` for robust tuning;
* ``cli``: the ``jaxflex montecarlo`` command.
"""

from jaxflex import Spec as Spec  # the pass criteria: one Spec for tuning and Monte Carlo

from .batch import ENGINES as ENGINES
from .results import MonteCarloResult as MonteCarloResult
from .robust import build_plants as build_plants
from .robust import robust_cost as robust_cost
from .robust import robust_evaluate as robust_evaluate
from .screen import screen as screen
from .screen import screen_sources as screen_sources
from .stats import STAT_KEYS as STAT_KEYS
from .stats import columns as columns
from .stats import deviation_columns as deviation_columns
from .stats import spearman as spearman
from .stats import summarize as summarize
from .study import SampleStream as SampleStream
from .study import monte_carlo as monte_carlo

__all__ = [
    "ENGINES",
    "STAT_KEYS",
    "MonteCarloResult",
    "SampleStream",
    "Spec",
    "build_plants",
    "columns",
    "deviation_columns",
    "monte_carlo",
    "robust_cost",
    "robust_evaluate",
    "screen",
    "screen_sources",
    "spearman",
    "summarize",
]
