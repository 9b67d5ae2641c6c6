"""``pcbf ngsim``: NGSIM I-80 merge tooling.

Sub-commands
------------
extract RAW... --out DIR
    Load raw NGSIM files, extract one-on-one merges (paper app. D), split them
    80/10/10 by ego and write ``episodes.parquet``, ``steps.parquet`` and
    ``manifest.json`` into DIR (the ``data_dir`` of ``NGSIMMerge-v0``).
synth --out DIR
    Write raw NGSIM-format files with planted merges (optionally extract them).
plot DATA_DIR --out PNG
    Draw a dataset's ego and host trajectories (paper Fig. 7).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from . import CLIError
from .options import options

__all__ = ["register"]


def register(subparsers: Any) -> None:
    """Add ``ngsim`` and its sub-commands to the ``pcbf`` parser."""
    p = subparsers.add_parser("ngsim", help="NGSIM I-80 ramp-merge data tooling")
    sub = p.add_subparsers(dest="ngsim_command", required=True, metavar="SUBCOMMAND")

    ex = sub.add_parser(
        "extract", help="extract one-on-one merges from raw NGSIM files"
    )
    ex.add_argument(
        "raw", nargs="+", metavar="RAW", help="raw .txt / combined .csv files"
    )
    ex.add_argument("--out", required=True, type=Path, help="output dataset directory")
    _extract_options(ex)
    ex.add_argument(
        "--no-cache", action="store_true", help="do not read/write the parquet cache"
    )
    ex.add_argument(
        "--cache-dir", type=Path, default=None, help="parquet cache directory"
    )
    ex.add_argument(
        "--force",
        action="store_true",
        help="write the dataset even if no merge was found (may replace one)",
    )
    ex.set_defaults(func=_cmd_extract)

    sy = sub.add_parser(
        "synth", help="write raw NGSIM-format files with planted merges"
    )
    sy.add_argument(
        "--out", required=True, type=Path, help="directory for the raw files"
    )
    sy.add_argument("--seed", type=int, default=0)
    sy.add_argument(
        "--format",
        nargs="+",
        choices=("txt", "csv"),
        default=["txt", "csv"],
        dest="formats",
    )
    sy.add_argument("--periods", nargs="+", default=["0400-0415", "0500-0515"])
    sy.add_argument("--n-merges", type=int, default=6, help="plain merges per period")
    sy.add_argument(
        "--n-background", type=int, default=40, help="lane 1-5 vehicles per period"
    )
    sy.add_argument(
        "--dataset",
        type=Path,
        default=None,
        help="also extract the text files into this dataset directory",
    )
    sy.set_defaults(func=_cmd_synth)

    pl = sub.add_parser("plot", help="plot a dataset's trajectories (paper Fig. 7)")
    pl.add_argument("data_dir", type=Path, help="dataset directory (from `extract`)")
    pl.add_argument("--out", required=True, type=Path, help="output .png")
    pl.add_argument("--split", choices=("train", "val", "test", "all"), default="all")
    pl.add_argument("--max-episodes", type=int, default=None)
    pl.set_defaults(func=_cmd_plot)


def _extract_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--host-distance", type=float, default=12.0, help="merge condition [m]"
    )
    p.add_argument(
        "--before", type=float, default=5.0, help="window before the merge [s]"
    )
    p.add_argument(
        "--after", type=float, default=5.0, help="window after the merge [s]"
    )
    p.add_argument("--seed", type=int, default=0, help="split seed")
    p.add_argument(
        "--distance-metric",
        choices=("longitudinal", "euclidean"),
        default="longitudinal",
    )


def _config(args: argparse.Namespace) -> Any:
    from envs.ngsim.extract import ExtractConfig

    return ExtractConfig(
        host_distance=args.host_distance,
        before=args.before,
        after=args.after,
        seed=args.seed,
        distance_metric=args.distance_metric,
    )


def _summary(ds: Any, out: Path) -> str:
    c = ds.manifest["counts"]
    s = ds.manifest["splits"]
    return (
        f"{out}: {c['episodes']} episodes (train {s['train']}, val {s['val']}, test "
        f"{s['test']}) from {c['candidates']} 7->6 candidates; excluded 7->5 "
        f"{c['excluded_direct_to_5']}, no host {c['no_host']}, "
        f"too short {c['too_short']}"
    )


def _cmd_extract(args: argparse.Namespace) -> int:
    for raw in args.raw:
        if Path(raw).is_dir():
            raise CLIError(f"RAW: {raw!r} is a directory, not an NGSIM file")
        if not Path(raw).is_file():
            raise CLIError(f"RAW: no such file {raw!r}")
    if args.out.exists() and not args.out.is_dir():
        raise CLIError(f"--out: {str(args.out)!r} exists and is not a directory")
    from envs.ngsim.extract import build_dataset

    try:
        ds = build_dataset(
            args.raw,
            args.out,
            _config(args),
            cache=not args.no_cache,
            cache_dir=args.cache_dir,
            force=args.force,
        )
    except ValueError as exc:
        raise CLIError(str(exc).replace("raw_paths: ", "RAW: ", 1)) from exc
    print(_summary(ds, args.out))
    return 0


def _cmd_synth(args: argparse.Namespace) -> int:
    from pcbf_filter.validation import int_at_least

    with options(n_merges="--n-merges", n_background="--n-background"):
        int_at_least("n_merges", args.n_merges, 0)
        int_at_least("n_background", args.n_background, 0)
    from envs.ngsim.synthetic import generate_raw

    truth = generate_raw(
        args.out,
        seed=args.seed,
        periods=tuple(args.periods),
        formats=tuple(args.formats),
        n_merges=args.n_merges,
        n_background=args.n_background,
    )
    print(
        f"{args.out}: wrote {len(truth.files)} files, "
        f"{len(truth.merges)} planted merges"
    )
    if args.dataset is not None:
        from envs.ngsim.extract import ExtractConfig, build_dataset

        txt = [f for f in truth.files if f.endswith(".txt")] or list(truth.files)
        ds = build_dataset(
            txt,
            args.dataset,
            ExtractConfig(seed=args.seed),
            cache=False,
            extra_manifest={
                "synthetic": True,
                "generator": {
                    "module": "envs.ngsim.synthetic",
                    "seed": args.seed,
                    "periods": list(args.periods),
                    "n_merges": args.n_merges,
                    "n_background": args.n_background,
                },
            },
        )
        print(_summary(ds, args.dataset))
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from envs.ngsim.extract import load_dataset
    from envs.ngsim.plot import plot_dataset

    ds = load_dataset(args.data_dir)
    eps = ds.episodes if args.split == "all" else ds.split(args.split)
    out = plot_dataset(eps, args.out, max_episodes=args.max_episodes)
    print(json.dumps({"plot": str(out), "episodes": len(eps)}))
    return 0
