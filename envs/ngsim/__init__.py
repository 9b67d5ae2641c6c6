"""NGSIM I-80 ramp merges: raw loader, one-on-one merge extraction, NGSIMMerge-v0.

Submodules
----------
loader
    Raw NGSIM readers (per-period text files and the US DOT combined CSV) and the
    tidy real sample reader.
car_following
    The tidy car-following sample as 2-D trajectory pieces (noise fit / coverage).
extract
    Paper app. D merge extraction, deterministic splits, dataset I/O.
synthetic
    Generator of raw-format files with planted merges (tests, shipped dataset).
env
    :class:`NGSIMMergeEnv` (``NGSIMMerge-v0``), the offline merge environment.
plot
    Matplotlib figures of dataset and policy trajectories.
"""

from .extract import (
    ExtractConfig,
    MergeDataset,
    MergeEpisode,
    extract_merges,
    load_dataset,
)
from .loader import NGSIMFormatError, load_raw, load_raw_many, load_sample

__all__ = [
    "ExtractConfig",
    "MergeDataset",
    "MergeEpisode",
    "NGSIMFormatError",
    "extract_merges",
    "load_dataset",
    "load_raw",
    "load_raw_many",
    "load_sample",
]
