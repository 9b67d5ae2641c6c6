"""The filter core must not pull in the RL stack (dependency direction)."""

import subprocess
import sys


def test_import_pcbf_filter_loads_neither_torch_nor_gymnasium():
    code = (
        "import sys, pcbf_filter, pcbf_filter.noise; "
        "bad = sorted(m for m in ('torch', 'gymnasium', 'stable_baselines3') "
        "if m in sys.modules); print(','.join(bad))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == ""
