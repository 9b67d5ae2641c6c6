"""What every figure of :mod:`sb3_ext.experiments.plots` shares: matplotlib
on the Agg backend, the caption under the axes and the atomic PNG write."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from envs._io import atomic_write

__all__ = ["caption", "pyplot", "save"]


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def caption(fig: Any, text: str) -> None:
    """A caption under the axes (:func:`save` leaves room for it)."""
    fig.text(
        0.01, 0.01, text, fontsize=7, ha="left", va="bottom", wrap=True, gid="caption"
    )


def save(fig: Any, path: str | os.PathLike[str], dpi: int = 110) -> Path:
    """Lay out, write and close ``fig``; returns the path written."""
    captioned = any(t.get_gid() == "caption" for t in fig.texts)
    # Keep the axes above a caption (see caption()).
    fig.tight_layout(rect=(0.0, 0.09 if captioned else 0.0, 1.0, 1.0))
    out = Path(path)
    fmt = out.suffix.lstrip(".") or "png"  # the temporary name has no suffix
    atomic_write(out, lambda tmp: fig.savefig(tmp, dpi=dpi, format=fmt))
    pyplot().close(fig)
    return out
