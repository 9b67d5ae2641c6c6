"""The compiled kernels are plain Python functions too: a representative
sample of the look-ahead's tests (its closed-form oracles, the Hypothesis
property of the broad phase, the footprints) run with ``NUMBA_DISABLE_JIT=1``,
so coverage and debugging see the same code that runs compiled. (The few
tests that drive many look-ahead calls take minutes in pure Python and stay
out of the sample.)"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
SAMPLE = ["test_lookahead.py", "test_lookahead_bound.py", "test_footprint.py"]
SLOW = [
    "sandwiched",
    "does_not_trade_away",
    "fallback_keeps",
    "filter_and_filter_batch",
    "infeasible_qp_falls",
]


def test_the_kernels_pass_the_lookahead_tests_as_plain_python():
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1"}
    select = " and ".join(f"not {name}" for name in SLOW)
    out = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
         "-k", select, *(str(HERE / f) for f in SAMPLE)],
        capture_output=True, text=True, env=env, check=False,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    assert " passed" in out.stdout and " failed" not in out.stdout


def test_plain_python_is_what_ran():
    """The sample above really ran without numba: there the kernels are the
    undecorated Python functions."""
    code = (
        "from pcbf_filter.lookahead import sampled; "
        "print(type(sampled._sampled_kernel).__name__)"
    )
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1"}
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=env,
        check=True,
    )
    assert out.stdout.strip() == "function"
