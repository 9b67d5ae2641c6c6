"""Shared fixtures: generated raw NGSIM files and a dataset extracted from them."""

from __future__ import annotations

from pathlib import Path

import pytest

from envs.ngsim.extract import ExtractConfig, build_dataset
from envs.ngsim.synthetic import SyntheticTruth, generate_raw


@pytest.fixture(scope="session")
def synth(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SyntheticTruth]:
    """Raw files (two periods, txt + combined CSV) with known planted merges."""
    d = tmp_path_factory.mktemp("ngsim_raw")
    return d, generate_raw(d, seed=3)


@pytest.fixture(scope="session")
def txt_files(synth: tuple[Path, SyntheticTruth]) -> list[str]:
    return [f for f in synth[1].files if f.endswith(".txt")]


@pytest.fixture(scope="session")
def csv_file(synth: tuple[Path, SyntheticTruth]) -> str:
    return next(f for f in synth[1].files if f.endswith(".csv"))


@pytest.fixture(scope="session")
def dataset_dir(tmp_path_factory: pytest.TempPathFactory, txt_files: list[str]) -> Path:
    """A dataset directory built from the generated text files."""
    out = tmp_path_factory.mktemp("ngsim_ds")
    build_dataset(
        txt_files,
        out,
        ExtractConfig(seed=0),
        cache_dir=tmp_path_factory.mktemp("ngsim_cache"),
    )
    return out


@pytest.fixture()
def cache_dir(tmp_path: Path) -> Path:
    return tmp_path / "cache"
