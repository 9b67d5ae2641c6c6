"""Make ``import envs`` find the project package, not this test directory.

``tests/`` is on ``sys.path`` (rootdir conftest, no ``__init__.py``), so without
this ``envs`` would resolve to ``tests/envs`` as a namespace package and the ids
would never be registered. The suite-wide fix is ``pythonpath = ["."]`` in the
pytest options.
"""

import sys
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parents[2])
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)
_mod = sys.modules.get("envs")
if _mod is not None and getattr(_mod, "__file__", None) is None:
    del sys.modules["envs"]  # a namespace package for tests/envs
