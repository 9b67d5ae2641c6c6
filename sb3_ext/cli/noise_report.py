"""The coverage tables and figures of ``pcbf noise`` (:mod:`sb3_ext.cli.noise`).

Coverage is checked along the car-following directions (a follower's leader
straight ahead, a leader's follower behind) and along the 8 directions of
:data:`pcbf_filter.noise.DEFAULT_DIRECTIONS`; see :mod:`sb3_ext.cli.noise`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from envs._io import atomic_write

if TYPE_CHECKING:
    from envs.ngsim.car_following import CarFollowingData
    from pcbf_filter.noise import CoverageReport, NoiseModel

__all__ = [
    "DT",
    "car_following_checks",
    "coverage_tables",
    "part_reports",
    "print_summary",
    "print_tables",
    "residual_plot",
    "table",
]

DT = 0.1  # NGSIM frame interval [s], envs.ngsim.loader.FRAME_DT
_PLOT_ETAS = np.round(
    np.concatenate([np.arange(0.55, 0.95, 0.05), [0.95, 0.975, 0.99, 0.995]]), 4
)


def car_following_checks(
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

    x, dirs = car_following_checks(data, predictor)
    return residual_coverage(model, x, dirs, etas)


def part_reports(
    models: dict[str, NoiseModel],
    part: CarFollowingData,
    predictor: str,
    etas: Any,
) -> tuple[dict[str, CoverageReport], dict[str, CoverageReport]]:
    """Each model's coverage on ``part``: along the car-following directions
    and along the 8 default directions."""
    from pcbf_filter.noise import coverage_check

    cf = {
        n: _car_following_coverage(m, part, predictor, etas) for n, m in models.items()
    }
    alld = {
        n: coverage_check(
            m, part.positions, part.velocities, DT, eta=etas, predictor=predictor
        )
        for n, m in models.items()
    }
    return cf, alld


def coverage_tables(
    models: dict[str, NoiseModel],
    fit: CarFollowingData,
    test: CarFollowingData,
    predictor: str,
    etas: tuple[float, ...],
) -> dict[str, Any]:
    """The ``coverage`` record of ``pcbf noise fit``: :func:`part_reports` of
    the test and fit parts (an empty part is left out)."""
    tables: dict[str, Any] = {}
    for part_name, part in (("test", test), ("fit", fit)):
        if part.n_rows == 0:
            continue
        cf, alld = part_reports(models, part, predictor, etas)
        tables[part_name] = {
            "car_following": {n: r.to_dict() for n, r in cf.items()},
            "all_directions": {n: r.to_dict() for n, r in alld.items()},
        }
    return tables


def table(title: str, reports: dict[str, CoverageReport]) -> str:
    """Coverage per eta of each model in ``reports``, with 3 standard errors."""
    names = list(reports)
    first = reports[names[0]]
    lines = [f"{title} (n = {first.n} steps)"]
    lines.append("  eta     3*SE   " + "".join(f"{name:>12}" for name in names))
    for i, eta in enumerate(first.eta):
        cells = "".join(f"{reports[name].coverage[i]:12.4f}" for name in names)
        lines.append(f"  {eta:<6.3f} {3 * first.standard_error[i]:.4f} {cells}")
    return "\n".join(lines)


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


def print_tables(tables: dict[str, Any]) -> None:
    """Print :func:`coverage_tables`' record as tables."""
    labels = {"test": "out-of-sample (test part)", "fit": "in-sample (fit part)"}
    for part_name in ("test", "fit"):
        if part_name not in tables:
            continue
        for kind, what in (
            ("car_following", "car-following directions"),
            ("all_directions", "8 directions"),
        ):
            reps = {n: _report_from_dict(r) for n, r in tables[part_name][kind].items()}
            print(table(f"coverage, {labels[part_name]}, {what}", reps))


def print_summary(
    model: NoiseModel,
    calibrated: NoiseModel,
    tables: dict[str, Any],
    info: dict[str, Any],
    out_path: Path,
) -> None:
    """What ``pcbf noise fit`` prints: the split, the fit, the tables."""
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
    print_tables(tables)
    print(f"wrote {out_path}")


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


def residual_plot(
    path: Path,
    models: dict[str, NoiseModel],
    part: CarFollowingData,
    predictor: str,
    title: str,
) -> None:
    """``part``'s residual histograms with each model's density, and its
    car-following coverage against eta, into the PNG ``path``."""
    from pcbf_filter.noise import noise_residuals

    x = noise_residuals(part.positions, part.velocities, DT, predictor)
    curves = {
        n: _car_following_coverage(m, part, predictor, _PLOT_ETAS)
        for n, m in models.items()
    }
    _plot(path, x, models, curves, title)
