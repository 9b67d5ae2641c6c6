"""``benchmarks/training_overhead.py``: its breakdown accounts for every step."""

from __future__ import annotations

import pytest


def test_training_overhead_breakdown_accounts_for_every_step(load_benchmark):
    """The breakdown times one look-ahead call per PPO step, sorts each into
    one outcome, and leaves the filter's own function in place afterwards."""
    import pcbf_filter.filter as filter_module

    bench = load_benchmark("training_overhead")
    before = filter_module.choose_action
    rows = bench.breakdown(steps=256, n_steps=64)
    assert filter_module.choose_action is before
    assert sum(r["steps"] for r in rows.values()) == 256
    assert sum(r["share_of_time"] for r in rows.values()) == pytest.approx(1.0)
    # A fresh PPO policy brakes on the ramp, far from the host: the broad
    # phase keeps most of its actions.
    assert rows["kept by the broad phase"]["share_of_steps"] > 0.5
    assert set(rows) <= {
        "kept by the broad phase",
        "kept by the samples",
        "replaced by a recoverable action",
        "no recoverable action (ranked)",
    }
