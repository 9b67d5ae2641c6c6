"""Sphinx configuration: the guides (MyST markdown) and the API reference
(autodoc with numpydoc). Build: ``sphinx-build -W docs docs/_build``; the test
suite builds it with warnings as errors (tests/test_docs.py)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MPLBACKEND", "Agg")

project = "pcbf-sb3"
author = "pcbf-sb3 developers"
copyright = "the pcbf-sb3 developers"
release = version = "0.1.0"

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "numpydoc",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build"]

myst_enable_extensions = ["dollarmath", "amsmath"]
# Headings become link targets, so guides can link to results.md#section.
myst_heading_anchors = 3

autodoc_member_order = "bysource"
autodoc_typehints = "none"  # the numpy docstrings state the types
# A method without a docstring of its own shows none (not gymnasium's or
# SB3's, whose Google-style docstrings numpydoc cannot parse).
autodoc_inherit_docstrings = False
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False

html_theme = "alabaster"
html_title = "pcbf-sb3"
