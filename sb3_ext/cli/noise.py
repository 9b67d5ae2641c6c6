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

from envs._io import atomic_write

from . import CLIError
from .noise_report import (
    DT,
    car_following_checks,
    coverage_tables,
    part_reports,
    print_summary,
    residual_plot,
    table,
)
from .options import options

if TYPE_CHECKING:
    from envs.ngsim.car_following import CarFollowingData
    from pcbf_filter.noise import NoiseModel

__all__ = ["register"]

_PREDICTORS = {"cv": "constant_velocity", "ca": "constant_acceleration"}
_DEFAULT_ETAS = (0.9, 0.95, 0.99)


def _data_path(arg: str | None) -> Path:
    if arg:
        return Path(arg)
    from envs.ngsim.loader import find_sample

    found = find_sample()
    if found is None:
        raise CLIError(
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
    from pcbf_filter.validation import choice, int_at_least, real

    with options(
        fit_fraction="--fit-fraction",
        velocity="--velocity",
        smooth_window="--smooth-window",
    ):
        real("fit_fraction", fit_fraction, low=0, high=1, low_open=True, high_open=True)
        choice("velocity", velocity, ("speed", "smoothed"))
        int_at_least("smooth_window", smooth_window, 1)
    return load(
        path,
        fit_fraction=fit_fraction,
        velocity=velocity,
        smooth_window=smooth_window,
        dt=DT,
    )


def _etas(values: list[float] | None) -> tuple[float, ...]:
    return tuple(values) if values else _DEFAULT_ETAS


def _calibrated(
    model: NoiseModel, fit: CarFollowingData, predictor: str, etas: tuple[float, ...]
) -> NoiseModel:
    """``model`` inflated so that, in-sample, both tables reach every eta: each
    of the 8 default directions on the followers' 2-D residuals, and the
    car-following directions on followers and leaders."""
    from pcbf_filter.noise import calibrate_noise_model, noise_residuals

    x_fit = noise_residuals(fit.positions, fit.velocities, DT, predictor)
    x_cf, d_cf = car_following_checks(fit, predictor)
    return max(
        calibrate_noise_model(model, x_fit, etas),
        calibrate_noise_model(model, x_cf, etas, directions=d_cf),
        key=lambda m: m.inflation,
    )


def _cmd_fit(args: argparse.Namespace) -> int:
    from pcbf_filter.noise import fit_noise_model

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
    calibrated = _calibrated(model, fit, predictor, cal_etas)
    models = {"gaussian": model, "calibrated": calibrated}
    tables = coverage_tables(models, fit, test, predictor, etas)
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
        if test.n_rows == 0:
            raise CLIError("the test part is empty; lower --fit-fraction")
        title = (
            f"{info['file']}: residuals and car-following coverage, test frames "
            f"{info['test_frames'][0]}-{info['test_frames'][1]}"
        )
        residual_plot(Path(args.plot), models, test, predictor, title)
    if not args.quiet:
        print_summary(model, calibrated, tables, info, out_path)
    return 0


def _saved_models(model_path: Path) -> tuple[dict[str, NoiseModel], dict[str, Any]]:
    """The models of a ``pcbf noise fit`` file (``gaussian`` and, if stored,
    ``calibrated``) and the file's settings."""
    from pcbf_filter.noise import NoiseModel

    if not model_path.is_file():
        raise FileNotFoundError(f"model file not found: {model_path}")
    meta = json.loads(model_path.read_text(encoding="utf-8"))
    models = {"gaussian": NoiseModel.from_json(model_path)}
    if isinstance(meta.get("calibrated"), dict):
        models["calibrated"] = NoiseModel.from_json(model_path, calibrated=True)
    return models, meta


def _selected_part(
    name: str, fit: CarFollowingData, test: CarFollowingData
) -> CarFollowingData:
    """``--part``: the test part, the fit part, or both together."""
    if name != "all":
        return test if name == "test" else fit
    from envs.ngsim.car_following import CarFollowingData

    return CarFollowingData(
        fit.positions + test.positions,
        fit.velocities + test.velocities,
        fit.directions + test.directions,
        fit.leader_positions + test.leader_positions,
        fit.leader_velocities + test.leader_velocities,
        fit.leader_directions + test.leader_directions,
        (fit.frames[0], test.frames[1]),
        fit.n_rows + test.n_rows,
    )


def _cmd_coverage(args: argparse.Namespace) -> int:
    models, meta = _saved_models(Path(args.model))
    predictor = (
        _PREDICTORS[args.predictor]
        if args.predictor
        else meta.get("predictor", "constant_velocity")
    )
    fit, test, info = _load_parts(
        _data_path(args.data),
        fit_fraction=args.fit_fraction,
        velocity=args.velocity or meta.get("velocity", "speed"),
        smooth_window=args.smooth_window or int(meta.get("smooth_window", 5)),
    )
    part = _selected_part(args.part, fit, test)
    if part.n_rows == 0:
        raise CLIError(f"the {args.part} part is empty; change --fit-fraction")
    cf, alld = part_reports(models, part, predictor, _etas(args.eta))
    if args.json:
        result = {
            "part": args.part,
            "frames": list(part.frames),
            "car_following": {n: r.to_dict() for n, r in cf.items()},
            "all_directions": {n: r.to_dict() for n, r in alld.items()},
        }
        atomic_write(Path(args.json), json.dumps(result, indent=2) + "\n")
    if args.plot:
        title = (
            f"{info['file']}: {args.part} part, "
            f"frames {part.frames[0]}-{part.frames[1]}"
        )
        residual_plot(Path(args.plot), models, part, predictor, title)
    if not args.quiet:
        print(table(f"coverage, {args.part} part, car-following directions", cf))
        print(table(f"coverage, {args.part} part, 8 directions", alld))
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
