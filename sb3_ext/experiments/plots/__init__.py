"""Figures of the comparison (matplotlib, Agg backend, PNG).

- :func:`plot_episode`: paper Fig. 3 -- ego-host distance with the R_safe line,
  host speed, and the ego control (nominal vs filtered).
- :func:`plot_host_speed_panels`: Figs. 5-6 -- the same three panels for host
  speeds 20 / 30 / 40 km/h.
- :func:`plot_alpha_study`: Fig. 7 -- filtered deployment with two CBF gains
  (0.75 vs 15): distance and longitudinal gap (merge behind vs ahead).
- :func:`plot_learning_curves`: episode return and cost during training.
- :func:`plot_metric_bars`: the main metrics of the table; rates with 95 %
  Wilson score intervals (:func:`wilson_interval`), stated in the figure.
- :func:`ngsim_plots`: Figs. 4, 7, 8 via ``envs.ngsim.plot`` when present.

Speeds are drawn in m/s, as in the tables and the envs (the env keyword
``host_speed_kmh`` only names the paper's host-speed conditions). A host
respawn (RampMerge: a host that reached the destination is put back upstream)
is marked with a dotted vertical line, and the distance line is broken there.

Featured-run figures (host speeds, alpha study, NGSIM) use the first seed's
SAPORM model if SAPORM is compared, else the first algorithm trained through
the filter, deployed with the filter.

Modules: :mod:`.episode` (one episode's panels, Figs. 3, 5-7),
:mod:`.summary` (learning curves, metric bars), :mod:`.featured` (a
comparison's figures, NGSIM), :mod:`._figure` (what they share).
"""

from __future__ import annotations

from ..stats import wilson_interval
from .episode import (
    host_respawns,
    merge_order,
    plot_alpha_study,
    plot_case_panels,
    plot_episode,
    plot_host_speed_panels,
)
from .featured import compare_plots, ngsim_plots
from .summary import plot_learning_curves, plot_metric_bars

__all__ = [
    "compare_plots",
    "host_respawns",
    "merge_order",
    "ngsim_plots",
    "plot_alpha_study",
    "plot_case_panels",
    "plot_episode",
    "plot_host_speed_panels",
    "plot_learning_curves",
    "plot_metric_bars",
    "wilson_interval",
]
