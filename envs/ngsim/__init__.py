"""NGSIM I-80 ramp merges: raw loader, one-on-one merge extraction, NGSIMMerge-v0.

Submodules
----------
raw
    The raw NGSIM I-80 format: columns, units, period labels, plausibility checks.
loader
    Raw NGSIM readers (per-period text files and the US DOT combined CSV).
sample
    The tidy real car-following sample: its lookup and reader.
car_following
    The tidy car-following sample as 2-D trajectory pieces (noise fit / coverage).
episodes
    :class:`MergeEpisode` and :class:`MergeDataset`.
tracks
    A recorded vehicle on the 0.1 s grid: smoothing, velocity, heading.
extract
    Paper app. D merge extraction, deterministic splits, ``build_dataset``.
storage
    Dataset directories: write, read, verify.
scenarios, synthetic
    Generator of raw-format files with planted merges (tests, shipped dataset).
config
    :class:`ExtractConfig` and :class:`NGSIMMergeConfig`.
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
