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


def test_moved_names_keep_their_import_paths_and_old_pickles_load():
    """FilterConfig and SafetyState live in config.py and safety_state.py;
    ``pcbf_filter.state`` (which saved models' pickles name) and
    ``pcbf_filter.constraints`` still hold the names they held."""
    import pickle

    import pcbf_filter
    from pcbf_filter import constraints, state

    for name in ("FilterConfig", "SafetyState"):
        assert getattr(state, name) is getattr(pcbf_filter, name)
    for name in ("constraints_from_state", "constraints_from_states"):
        assert getattr(state, name) is getattr(pcbf_filter, name)
    for name in ("noise_quantile", "pairwise_constraints", "rows_per_vehicle"):
        assert getattr(constraints, name) is getattr(pcbf_filter, name)
    cfg = pcbf_filter.FilterConfig(alpha1=2.0, lookahead="fallback")
    new = pickle.dumps(cfg, protocol=0)
    old = new.replace(b"pcbf_filter.config\n", b"pcbf_filter.state\n")
    assert old != new
    assert pickle.loads(old) == cfg
