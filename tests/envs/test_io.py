"""The project's one atomic-write helper, ``envs._io.atomic_write``."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import envs
from envs._io import atomic_write

ROOT = Path(envs.__file__).resolve().parent.parent


def test_every_file_writer_goes_through_the_one_helper():
    # A file is written atomically only by atomic_write: no other module
    # replaces a temporary file by hand (directory swaps use os.rename).
    from envs.ngsim import loader
    from sb3_ext.experiments import compare, train

    assert loader.atomic_write is atomic_write
    assert compare.atomic_write is atomic_write and train.atomic_write is atomic_write
    offenders = [
        str(p.relative_to(ROOT))
        for pkg in ("envs", "sb3_ext", "pcbf_filter")
        for p in (ROOT / pkg).rglob("*.py")
        if p.name != "_io.py"
        and re.search(r"os\.replace\(|def _?atomic_write\b", p.read_text())
    ]
    assert offenders == []


def test_synthetic_writer_failure_leaves_no_temporary_file(tmp_path):
    from envs.ngsim import synthetic

    def fail(path: Path) -> None:
        path.write_text("partial")
        raise RuntimeError("disk gone")

    with pytest.raises(RuntimeError, match="disk gone"):
        synthetic._atomic_text(tmp_path / "sub" / "rows.txt", fail)
    assert list((tmp_path / "sub").iterdir()) == []


def test_atomic_write_replaces_the_old_content(tmp_path):
    out = tmp_path / "a.json"
    atomic_write(out, "old")
    assert atomic_write(out, b"new") == out
    assert out.read_text() == "new"
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]
