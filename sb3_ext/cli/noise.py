"""``pcbf noise fit`` / ``pcbf noise coverage``: the human-driver noise model from data.

Input is the tidy car-following CSV of the NGSIM I-80 sample (columns in
``/work/shared/data/ngsim/README.md``); any file with the same columns works. The
sample is split in time at one frame: the first ``--fit-fraction`` of the rows
(by frame) fit the model, the rest measure its coverage out of sample.

2-D trajectories
----------------
Followers have both coordinates: ``p = (local_x, local_y)`` [m] (lateral,
longitudinal). Their velocity vector is

``--velocity speed`` (default)
    the reported speed ``v_vel`` along the path direction, the unit vector of the
    centred position difference ``p[t+w] - p[t-w]`` (``w = --smooth-window``
    frames, one-sided at a segment's ends; straight ahead ``(0, 1)`` when the
    vehicle stands still);
``--velocity smoothed``
    the centred difference itself, ``(p[t+w] - p[t-w]) / (2 w dt)``.

Leaders have only ``preceding_local_y`` and ``preceding_vel``; they are used in
the coverage check along the longitudinal axis only (reading and splitting the
sample: :mod:`envs.ngsim.car_following`).

Coverage directions
-------------------
The filter's constraint direction is the vector towards the other vehicle. For a
follower that is the leader straight ahead, ``c = (0, 1)`` (same lane; the
sample has no lane changes); for a leader it is its follower, ``c = (0, -1)``.
Both tails of the longitudinal noise are thus tested. The "all directions" table
checks every step along :data:`pcbf_filter.noise.DEFAULT_DIRECTIONS` (8
directions 45 degrees apart, coverage averaged), as a merge would use.
"""

from __future__ import annotations

import argparse
import json
import shlex
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from envs._io import atomic_write

if TYPE_CHECKING:
    from envs.ngsim.car_following import CarFollowingData
    from pcbf_filter.noise import CoverageReport, NoiseModel

__all__ = ["register"]

DT = 0.1  # NGSIM frame interval [s], envs.ngsim.loader.FRAME_DT
_PREDICTORS = {"cv": "constant_velocity", "ca": "constant_acceleration"}
_DEFAULT_ETAS = (0.9, 0.95, 0.99)
_PLOT_ETAS = np.round(
    np.concatenate([np.arange(0.55, 0.95, 0.05), [0.95, 0.975, 0.99, 0.995]]), 4
)


def _cli_error(message: str) -> Exception:
    from sb3_ext.cli import CLIError

    return CLIError(message)


# --------------------------------------------------------------------------- reports


def _car_following_checks(
    data: CarFollowingData, predictor: str
) -> tuple[np.ndarray, np.ndarray]:
    """Residuals of followers and leaders with their car-following directions."""
    from pcbf_filter.noise import noise_residuals

    x = np.concatenate(
        [
            noise_residuals(data.positions, data.velocities, DT, predictor),
            noise_residuals(
                data.leader_positions, data.leader_velocities, DT, predictor
            ),
        ]
    )
    # Residual t exists for t = 0..T-2 (constant velocity) or 1..T-2 (acceleration).
    skip = 0 if predictor == "constant_velocity" else 1
    dirs = np.concatenate(
        [d[skip:-1] for d in data.directions if d.shape[0] > skip + 1]
        + [d[skip:-1] for d in data.leader_directions if d.shape[0] > skip + 1]
    )
    return x, dirs


def _car_following_coverage(
    model: NoiseModel, data: CarFollowingData, predictor: str, etas: Any
) -> CoverageReport:
    from pcbf_filter.noise import residual_coverage

    x, dirs = _car_following_checks(data, predictor)
    return residual_coverage(model, x, dirs, etas)


def _table(title: str, reports: dict[str, CoverageReport]) -> str:
    names = list(reports)
    first = reports[names[0]]
    lines = [f"{title} (n = {first.n} steps)"]
    lines.append("  eta     3*SE   " + "".join(f"{name:>12}" for name in names))
    for i, eta in enumerate(first.eta):
        cells = "".join(f"{reports[name].coverage[i]:12.4f}" for name in names)
        lines.append(f"  {eta:<6.3f} {3 * first.standard_error[i]:.4f} {cells}")
    return "\n".join(lines)


def _bins(col: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Freedman-Diaconis bin edges, at most 30 bins over ``[lo, hi]``.

    NGSIM positions are rounded to 1 cm, so 0.1 s residuals cluster on a
    ~0.01 m/s grid; narrower bins would draw a comb.
    """
    q25, q75 = np.quantile(col, [0.25, 0.75])
    width = 2.0 * (q75 - q25) / max(col.size, 1) ** (1 / 3)
    span = hi - lo if hi > lo else 1.0
    width = max(width, span / 30)
    return np.arange(lo, hi + width, width)


def _plot(
    path: Path,
    residuals: np.ndarray,
    models: dict[str, NoiseModel],
    curves: dict[str, CoverageReport],
    title: str,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    for ax, j, label in ((axes[0], 0, "lateral (x)"), (axes[1], 1, "longitudinal (y)")):
        col = residuals[:, j]
        lo, hi = np.quantile(col, [0.001, 0.999])
        ax.hist(col, bins=_bins(col, lo, hi), density=True, color="0.75", label="data")
        grid = np.linspace(lo, hi, 400)
        for name, model in models.items():
            sd = float(np.sqrt(model.cov[j, j]))
            pdf = np.exp(-0.5 * ((grid - model.mean[j]) / sd) ** 2) / (
                sd * np.sqrt(2 * np.pi)
            )
            ax.plot(grid, pdf, label=f"{name} (sd {sd:.3f})")
        ax.set_xlabel(f"residual velocity, {label} [m/s]")
        ax.set_ylabel("density")
        ax.legend(fontsize=8)
    ax = axes[2]
    for name, rep in curves.items():
        ax.plot(rep.eta, rep.coverage, marker="o", ms=3, label=name)
    first = next(iter(curves.values()))
    ax.plot(first.eta, first.eta, "k--", lw=1, label="promise (coverage = eta)")
    ax.fill_between(
        first.eta,
        first.eta - 3 * first.standard_error,
        np.minimum(1, first.eta + 3 * first.standard_error),
        color="k",
        alpha=0.1,
        label="±3 SE",
    )
    ax.set_xlabel("eta")
    ax.set_ylabel("empirical coverage")
    ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fmt = path.suffix.lstrip(".") or "png"  # the temporary name has no suffix
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format=fmt))
    plt.close(fig)


# --------------------------------------------------------------------------- commands


def _data_path(arg: str | None) -> Path:
    if arg:
        return Path(arg)
    from envs.ngsim.loader import find_sample

    found = find_sample()
    if found is None:
        raise _cli_error(
            "no --data given and the NGSIM sample was not found (set "
            "PCBF_NGSIM_SAMPLE or place it in ../shared/data/ngsim/)"
        )
    return found


def _load_parts(
    path: Path, *, fit_fraction: float, velocity: str, smooth_window: int
) -> tuple[CarFollowingData, CarFollowingData, dict[str, Any]]:
    """:func:`envs.ngsim.car_following.load_car_following`, the flags checked
    first so errors name them."""
    from envs.ngsim.car_following import load_car_following as load

    if not 0.0 < fit_fraction < 1.0:
        raise _cli_error(f"--fit-fraction must lie in (0, 1), got {fit_fraction}")
    if velocity not in ("speed", "smoothed"):
        raise _cli_error(f"--velocity must be 'speed' or 'smoothed', got {velocity!r}")
    if smooth_window < 1:
        raise _cli_error(f"--smooth-window must be >= 1, got {smooth_window}")
    return load(
        path,
        fit_fraction=fit_fraction,
        velocity=velocity,
        smooth_window=smooth_window,
        dt=DT,
    )


def _etas(values: list[float] | None) -> tuple[float, ...]:
    return tuple(values) if values else _DEFAULT_ETAS


def _cmd_fit(args: argparse.Namespace) -> int:
    from pcbf_filter.noise import (
        calibrate_noise_model,
        fit_noise_model,
        noise_residuals,
    )

    predictor = _PREDICTORS[args.predictor]
    etas = _etas(args.eta)
    cal_etas = tuple(args.calibrate_eta) if args.calibrate_eta else etas
    path = _data_path(args.data)
    fit, test, info = _load_parts(
        path,
        fit_fraction=args.fit_fraction,
        velocity=args.velocity,
        smooth_window=args.smooth_window,
    )
    model = fit_noise_model(
        fit.positions, fit.velocities, DT, predictor=predictor, robust=args.robust
    )
    x_fit = noise_residuals(fit.positions, fit.velocities, DT, predictor)
    # Calibrate so that, in-sample, both tables reach every eta: each of the 8
    # default directions on the followers' 2-D residuals, and the car-following
    # directions on followers and leaders.
    x_cf, d_cf = _car_following_checks(fit, predictor)
    calibrated = max(
        calibrate_noise_model(model, x_fit, cal_etas),
        calibrate_noise_model(model, x_cf, cal_etas, directions=d_cf),
        key=lambda m: m.inflation,
    )
    models = {"gaussian": model, "calibrated": calibrated}
    tables = _coverage_tables(models, fit, test, predictor, etas)

    out = {
        **model.to_dict(),
        "dt": DT,
        "predictor": predictor,
        "robust": "mcd" if args.robust else None,
        "velocity": args.velocity,
        "smooth_window": args.smooth_window,
        "axes": ["lateral (local_x)", "longitudinal (local_y)"],
        "units": {"mean": "m/s", "cov": "m^2/s^2", "dt": "s"},
        "calibrated": {
            "cov": calibrated.to_dict()["cov"],
            "inflation": calibrated.inflation,
            "eta": list(cal_etas),
            "on": "fit part: each of 8 directions; car-following directions",
        },
        "coverage": tables,
        "source": info,
        "command": _command_line(args, path),
    }
    out_path = Path(args.out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out_path, json.dumps(out, indent=2) + "\n")
    if args.plot:
        _fit_plot(Path(args.plot), models, test, predictor, info)
    if not args.quiet:
        _print_summary(model, calibrated, tables, info, out_path)
    return 0


def _coverage_tables(
    models: dict[str, NoiseModel],
    fit: CarFollowingData,
    test: CarFollowingData,
    predictor: str,
    etas: tuple[float, ...],
) -> dict[str, Any]:
    from pcbf_filter.noise import coverage_check

    tables: dict[str, Any] = {}
    for part_name, part in (("test", test), ("fit", fit)):
        if part.n_rows == 0:
            continue
        cf = {
            n: _car_following_coverage(m, part, predictor, etas)
            for n, m in models.items()
        }
        alld = {
            n: coverage_check(
                m, part.positions, part.velocities, DT, eta=etas, predictor=predictor
            )
            for n, m in models.items()
        }
        tables[part_name] = {
            "car_following": {n: r.to_dict() for n, r in cf.items()},
            "all_directions": {n: r.to_dict() for n, r in alld.items()},
        }
    return tables


def _report_from_dict(d: dict[str, Any]) -> CoverageReport:
    from pcbf_filter.noise import CoverageReport

    n_dir = int(d["n_directions"])
    cov = np.asarray(d["coverage"])
    return CoverageReport(
        eta=np.asarray(d["eta"]),
        coverage=cov,
        n=int(d["n"]),
        standard_error=np.asarray(d["standard_error"]),
        n_directions=n_dir,
        per_direction=cov[:, None],
    )


def _print_tables(tables: dict[str, Any]) -> None:
    labels = {"test": "out-of-sample (test part)", "fit": "in-sample (fit part)"}
    for part_name in ("test", "fit"):
        if part_name not in tables:
            continue
        for kind, what in (
            ("car_following", "car-following directions"),
            ("all_directions", "8 directions"),
        ):
            reps = {n: _report_from_dict(r) for n, r in tables[part_name][kind].items()}
            print(_table(f"coverage, {labels[part_name]}, {what}", reps))


def _print_summary(
    model: NoiseModel,
    calibrated: NoiseModel,
    tables: dict[str, Any],
    info: dict[str, Any],
    out_path: Path,
) -> None:
    np.set_printoptions(precision=5, suppress=False)
    print(
        f"fit on frames {info['fit_frames']} ({info['fit_rows']} rows), "
        f"tested on frames {info['test_frames']} ({info['test_rows']} rows)"
    )
    print(f"n_samples = {model.n_samples}")
    print(f"mean [m/s]      = {np.array2string(model.mean, precision=5)}")
    print(
        f"Sigma [m^2/s^2] = {np.array2string(model.cov, precision=6)}".replace("\n", "")
    )
    print(f"calibrated: Sigma x {calibrated.inflation:.4f}")
    _print_tables(tables)
    print(f"wrote {out_path}")


def _fit_plot(
    path: Path,
    models: dict[str, NoiseModel],
    test: CarFollowingData,
    predictor: str,
    info: dict[str, Any],
) -> None:
    from pcbf_filter.noise import noise_residuals

    if test.n_rows == 0:
        raise _cli_error("the test part is empty; lower --fit-fraction")
    x_test = noise_residuals(test.positions, test.velocities, DT, predictor)
    curves = {
        n: _car_following_coverage(m, test, predictor, _PLOT_ETAS)
        for n, m in models.items()
    }
    _plot(
        path,
        x_test,
        models,
        curves,
        f"{info['file']}: residuals and car-following coverage, test frames "
        f"{info['test_frames'][0]}-{info['test_frames'][1]}",
    )


def _cmd_coverage(args: argparse.Namespace) -> int:
    from pcbf_filter.noise import NoiseModel

    model_path = Path(args.model)
    if not model_path.is_file():
        raise FileNotFoundError(f"model file not found: {model_path}")
    meta = json.loads(model_path.read_text(encoding="utf-8"))
    models = {"gaussian": NoiseModel.from_json(model_path)}
    if isinstance(meta.get("calibrated"), dict):
        models["calibrated"] = NoiseModel.from_json(model_path, calibrated=True)
    predictor = (
        _PREDICTORS[args.predictor]
        if args.predictor
        else meta.get("predictor", "constant_velocity")
    )
    velocity = args.velocity or meta.get("velocity", "speed")
    window = args.smooth_window or int(meta.get("smooth_window", 5))
    etas = _etas(args.eta)
    fit, test, info = _load_parts(
        _data_path(args.data),
        fit_fraction=args.fit_fraction,
        velocity=velocity,
        smooth_window=window,
    )
    if args.part == "all":
        from envs.ngsim.car_following import CarFollowingData

        part = CarFollowingData(
            fit.positions + test.positions,
            fit.velocities + test.velocities,
            fit.directions + test.directions,
            fit.leader_positions + test.leader_positions,
            fit.leader_velocities + test.leader_velocities,
            fit.leader_directions + test.leader_directions,
            (fit.frames[0], test.frames[1]),
            fit.n_rows + test.n_rows,
        )
    else:
        part = test if args.part == "test" else fit
    if part.n_rows == 0:
        raise _cli_error(f"the {args.part} part is empty; change --fit-fraction")
    from pcbf_filter.noise import coverage_check

    result: dict[str, Any] = {"part": args.part, "frames": list(part.frames)}
    cf = {
        n: _car_following_coverage(m, part, predictor, etas) for n, m in models.items()
    }
    alld = {
        n: coverage_check(
            m, part.positions, part.velocities, DT, eta=etas, predictor=predictor
        )
        for n, m in models.items()
    }
    result["car_following"] = {n: r.to_dict() for n, r in cf.items()}
    result["all_directions"] = {n: r.to_dict() for n, r in alld.items()}
    if args.json:
        atomic_write(Path(args.json), json.dumps(result, indent=2) + "\n")
    if args.plot:
        from pcbf_filter.noise import noise_residuals

        x = noise_residuals(part.positions, part.velocities, DT, predictor)
        curves = {
            n: _car_following_coverage(m, part, predictor, _PLOT_ETAS)
            for n, m in models.items()
        }
        _plot(
            Path(args.plot),
            x,
            models,
            curves,
            f"{info['file']}: {args.part} part, "
            f"frames {part.frames[0]}-{part.frames[1]}",
        )
    if not args.quiet:
        print(_table(f"coverage, {args.part} part, car-following directions", cf))
        print(_table(f"coverage, {args.part} part, 8 directions", alld))
    return 0


# --------------------------------------------------------------------------- parser


def _add_data_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--data",
        help="tidy car-following CSV (default: $PCBF_NGSIM_SAMPLE or "
        "../shared/data/ngsim/)",
    )
    p.add_argument(
        "--fit-fraction",
        type=float,
        default=0.7,
        help="share of rows (by frame) in the fit part; the rest is the test part",
    )
    p.add_argument(
        "--eta", type=float, nargs="+", help="confidence levels (default 0.9 0.95 0.99)"
    )
    p.add_argument("--quiet", action="store_true", help="print nothing")


def register(subparsers: Any) -> None:
    """Add ``noise fit`` and ``noise coverage`` to the ``pcbf`` parser."""
    noise = subparsers.add_parser(
        "noise", help="fit / check the human-driver noise model"
    )
    sub = noise.add_subparsers(dest="noise_command", required=True, metavar="ACTION")

    fit = sub.add_parser(
        "fit", help="fit eps ~ N(mean, Sigma) on the fit part, check on test"
    )
    _add_data_args(fit)
    fit.add_argument("--out", default="noise_model.json", help="output JSON")
    fit.add_argument("--plot", help="output PNG (residual histograms, coverage vs eta)")
    fit.add_argument("--predictor", choices=sorted(_PREDICTORS), default="cv")
    fit.add_argument("--robust", action="store_true", help="reweighted MCD fit")
    fit.add_argument("--velocity", choices=("speed", "smoothed"), default="speed")
    fit.add_argument("--smooth-window", type=int, default=5, help="half-width [frames]")
    fit.add_argument(
        "--calibrate-eta",
        type=float,
        nargs="+",
        help="levels the calibrated Sigma must reach in-sample (default: --eta)",
    )
    fit.set_defaults(func=_cmd_fit)

    cov = sub.add_parser(
        "coverage", help="coverage table of a fitted model on the data"
    )
    cov.add_argument("--model", required=True, help="JSON written by `pcbf noise fit`")
    _add_data_args(cov)
    cov.add_argument("--part", choices=("test", "fit", "all"), default="test")
    cov.add_argument(
        "--predictor", choices=sorted(_PREDICTORS), help="default: model's"
    )
    cov.add_argument(
        "--velocity", choices=("speed", "smoothed"), help="default: model's"
    )
    cov.add_argument("--smooth-window", type=int, help="default: model's")
    cov.add_argument("--plot", help="output PNG")
    cov.add_argument("--json", help="also write the tables as JSON")
    cov.set_defaults(func=_cmd_coverage)


def _command_line(args: argparse.Namespace, path: Path) -> str:
    """The ``pcbf noise fit`` call that regenerates this file (data by file name)."""
    parts = ["pcbf", "noise", "fit", "--data", str(path.name)]
    parts += ["--fit-fraction", repr(args.fit_fraction)]
    parts += ["--predictor", args.predictor, "--velocity", args.velocity]
    parts += ["--smooth-window", str(args.smooth_window)]
    if args.robust:
        parts.append("--robust")
    if args.eta:
        parts += ["--eta", *map(repr, args.eta)]
    if args.calibrate_eta:
        parts += ["--calibrate-eta", *map(repr, args.calibrate_eta)]
    parts += ["--out", str(args.out)]
    return " ".join(shlex.quote(p) for p in parts)
