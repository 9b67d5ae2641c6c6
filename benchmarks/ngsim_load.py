"""Load time and peak memory of the raw NGSIM loader on a full-period-sized file.

Generates a ~1.2 M-row raw I-80 text file (the size of one real 15-minute period)
with :mod:`envs.ngsim.synthetic`, then loads it in fresh subprocesses so each peak
RSS is that load's own:

- ``load_raw`` with chunk sizes 50k, 200k (default) and one single chunk;
- a naive ``pandas.read_csv`` of the whole file without dtypes (for reference);
- ``load_raw`` writing the parquet cache, then a second load reading it.

Run::

    .venv/bin/python benchmarks/ngsim_load.py [--rows 1200000] [--keep DIR]

Writes ``benchmarks/results/ngsim_load.json`` and prints :func:`section`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from _common import RESULTS, run_meta, table, write_result

_CHILD = r"""
import json, resource, sys, time, tracemalloc
mode, path, arg, cache_dir = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
import numpy as np, pandas as pd
from envs.ngsim.loader import RAW_COLUMNS, load_raw


def peak_mb():
    # VmHWM belongs to this process image (reset by exec); ru_maxrss is inherited
    # from the parent across fork+exec on Linux and would report its peak.
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


base = peak_mb()
trace = arg < 0
if trace:
    tracemalloc.start()
t0 = time.perf_counter()
if mode == "naive":
    df = pd.read_csv(path, sep=r"\s+", header=None, names=list(RAW_COLUMNS))
    extra = {}
else:
    df = load_raw(path, cache=(mode == "cache"), cache_dir=cache_dir,
                  chunksize=abs(arg) if arg else 200_000)
    extra = {"from_cache": df.attrs["ngsim"]["from_cache"]}
dt = time.perf_counter() - t0
peak_traced = tracemalloc.get_traced_memory()[1] / 2**20 if trace else None
rss = peak_mb()
print(json.dumps({"seconds": dt, "rows": len(df), "maxrss_mb": rss,
                  "baseline_rss_mb": base, "rss_delta_mb": rss - base,
                  "tracemalloc_peak_mb": peak_traced,
                  "table_mb": float(df.memory_usage(deep=True).sum()) / 2**20,
                  **extra}))
"""


_GEN = r"""
import sys
import numpy as np
from envs.ngsim.synthetic import generate_period, write_txt
path, n_bg, seed = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
df, _, _ = generate_period("0400-0415", np.random.default_rng(seed), n_background=n_bg)
write_txt(df, path)
print(len(df))
"""


def _generate(path: Path, rows: int, seed: int) -> int:
    # In a subprocess, so this process stays small for the measurements.
    # ~200 frames per background vehicle; the planted scenarios add ~5k rows.
    n_bg = max(1, (rows - 5000) // 200)
    out = subprocess.run(
        [sys.executable, "-c", _GEN, str(path), str(n_bg), str(seed)],
        capture_output=True,
        text=True,
        check=True,
    )
    return int(out.stdout.strip().splitlines()[-1])


def _child(mode: str, path: Path, arg: int, cache_dir: Path) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, mode, str(path), str(arg), str(cache_dir)],
        capture_output=True,
        text=True,
        check=True,
        env=env,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=1_200_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", type=Path, default=None, help="keep the raw file here")
    ap.add_argument("--out", type=Path, default=RESULTS, help="results directory")
    args = ap.parse_args(argv)
    work = (
        Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="ngsim_bench_"))
    )
    work.mkdir(parents=True, exist_ok=True)
    path = work / "trajectories-0400-0415.txt"
    t0 = time.perf_counter()
    n_rows = _generate(path, args.rows, args.seed)
    gen_s = time.perf_counter() - t0
    size_mb = path.stat().st_size / 2**20
    print(f"generated {n_rows} rows, {size_mb:.0f} MB in {gen_s:.1f} s: {path}")

    cache_dir = work / "cache"
    runs = {}
    for name, mode, arg in [
        ("load_raw chunksize=50k", "load", 50_000),
        ("load_raw chunksize=200k (default)", "load", 200_000),
        ("load_raw single chunk", "load", n_rows + 1),
        ("naive read_csv, no dtypes", "naive", 0),
        ("load_raw + write cache", "cache", 200_000),
        ("load_raw from cache", "cache", 200_000),
        ("load_raw 200k, tracemalloc", "load", -200_000),
    ]:
        r = _child(mode, path, arg, cache_dir)
        runs[name] = r
        traced = r["tracemalloc_peak_mb"]
        print(
            f"{name:36s} {r['seconds']:7.2f} s  peak RSS {r['maxrss_mb']:7.0f} MB "
            f"(+{r['rss_delta_mb']:.0f} over imports)"
            + (f"  tracemalloc peak {traced:.0f} MB" if traced is not None else "")
        )
    result = {
        "meta": run_meta("ngsim_load", argv),
        "rows": n_rows,
        "file_mb": size_mb,
        "generate_seconds": gen_s,
        "runs": runs,
        "limit_mb": 2048,
        "within_limit": all(
            r["maxrss_mb"] < 2048 for k, r in runs.items() if "naive" not in k
        ),
    }
    write_result(args.out / "ngsim_load.json", result)
    print(section(result))
    if not args.keep:
        for p in sorted(work.rglob("*"), reverse=True):
            p.unlink() if p.is_file() else p.rmdir()
        work.rmdir()
    return 0


def section(result: dict[str, Any]) -> str:
    """The benchmark's part of docs/results.md, from its JSON ``result``."""
    rows = [
        [
            name,
            f"{r['seconds']:.2f}",
            f"{r['maxrss_mb']:.0f}",
            f"{r['rss_delta_mb']:.0f}",
        ]
        for name, r in result["runs"].items()
        if r["tracemalloc_peak_mb"] is None
    ]
    return "\n".join(
        [
            f"`{result['meta']['command']}`: a generated raw I-80 file of "
            f"{result['rows']:,} rows ({result['file_mb']:.0f} MB, the size of one "
            "real 15-minute period), each load in a fresh process:",
            "",
            *table(["load", "wall [s]", "peak RSS [MB]", "over imports [MB]"], rows),
            "",
        ]
    )


if __name__ == "__main__":
    sys.exit(main())
