"""Experiments: train / evaluate / compare filtered and unfiltered agents.

Modules
-------
config
    Algorithm registry and frozen run configs (no torch import).
train
    :func:`~sb3_ext.experiments.train.train`, env construction; what a run
    records (``monitors``), its model files (``model_files``) and resumable
    checkpoints (``checkpoints``).
evaluate
    Safety metrics on fixed, shared evaluation seeds.
compare
    :func:`~sb3_ext.experiments.compare.run_compare`: the comparison's job
    list (``jobs``), local / Ray backends (``backends``), resume (``store``)
    and tables (``tables``).
stats
    Confidence intervals (Student t, Wilson).
plots
    The paper's figures from evaluated episodes (a package).
"""

from .config import ALGOS, EVAL_SEED_BASE, EvalConfig, FilterSettings, TrainConfig

__all__ = ["ALGOS", "EVAL_SEED_BASE", "EvalConfig", "FilterSettings", "TrainConfig"]
