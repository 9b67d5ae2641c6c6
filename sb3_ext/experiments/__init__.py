"""Experiments: train / evaluate / compare filtered and unfiltered agents.

Modules
-------
config
    Algorithm registry and frozen run configs (no torch import).
train
    :func:`~sb3_ext.experiments.train.train`, env construction, model loading.
evaluate
    Safety metrics on fixed, shared evaluation seeds.
compare
    The comparison's job list, local / Ray backends, resume, tables.
plots
    The paper's figures from evaluated episodes.
"""

from .config import ALGOS, EVAL_SEED_BASE, EvalConfig, FilterSettings, TrainConfig

__all__ = ["ALGOS", "EVAL_SEED_BASE", "EvalConfig", "FilterSettings", "TrainConfig"]
