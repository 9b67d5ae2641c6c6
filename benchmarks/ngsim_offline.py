"""Offline SAPO-RM on NGSIM at the paper's scale (sec. 4.2, Figs. 4, 7, 8).

1. Train each preset of :data:`sb3_ext.experiments.offline.OFFLINE_PRESETS`
   named in ``--presets`` (the paper's protocol: 4-step rollouts from dataset
   states, 5,000 per epoch, 100 epochs), or load ``<models-dir>/<preset>.zip``
   if a previous run wrote it.
2. ``--distill PRESET``: distil the filter into that preset's model
   (:func:`sb3_ext.distill_filter`, DAgger on whole train-split episodes).
3. Roll every model out over the whole test split, from each episode's first
   frame with the dataset host replayed, unfiltered and behind
   ``PCBFWrapper`` (the default filter); the references are the dataset ego
   replayed and a PD tracker of it (no learning, :func:`pd_tracker`)
   (:func:`sb3_ext.experiments.offline.evaluate_offline`).
4. ``--ship VARIANT``: copy that model to ``models/saporm_ngsim_offline.zip``
   with its JSON card. ``--figures``: Fig. 7 (the dataset) and Figs. 4 / 8
   (the shipped variant on the test episodes where R_safe bites) under
   ``docs/figures/``.

Usage::

    python benchmarks/ngsim_offline.py [--presets paper,tracking,tracking-order2]
        [--epochs N] [--models-dir runs/ngsim_offline] [--distill tracking]
        [--ship tracking+distill] [--figures]

Writes ``benchmarks/results/ngsim_offline.json`` and prints :func:`section`.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, ROOT, run_meta, table, write_result

FIGURES = ROOT / "docs" / "figures"
SHIPPED = ROOT / "models" / "saporm_ngsim_offline"
DISTILL_SEED = 50_000
DIAG_ROLLOUTS = 1500
#: The PD tracker's env: the ``"tracking"`` preset's ego (lane keeping).
TRACKER_ENV = {"heading_alignment": 5.0}


def _model(preset: Any, models_dir: Path) -> tuple[Any, float]:
    """Step 1: the preset's model (trained here or loaded) and its training
    wall time [s] (from the run that trained it)."""
    from sb3_ext import SAPORM
    from sb3_ext.experiments.offline import train_offline

    name, epochs = preset.name, preset.epochs
    path, meta = models_dir / f"{name}.zip", models_dir / f"{name}.json"
    if path.is_file() and meta.is_file():
        return SAPORM.load(path, device="cpu"), json.loads(meta.read_text())["train_s"]
    t0 = time.perf_counter()
    model = train_offline(preset)
    train_s = time.perf_counter() - t0
    models_dir.mkdir(parents=True, exist_ok=True)
    model.save(path)
    meta.write_text(json.dumps({"train_s": train_s, "epochs": epochs}) + "\n")
    return model, train_s


def _distill(model: Any, preset: str, models_dir: Path) -> tuple[Any, float]:
    """Step 2: ``model`` distilled (a copy; loaded if written before)."""
    import gymnasium as gym

    from sb3_ext import SAPORM, PCBFWrapper, distill_filter
    from sb3_ext.distill import RECIPE
    from sb3_ext.experiments.offline import OFFLINE_PRESETS

    path, meta = (
        models_dir / f"{preset}+distill.zip",
        models_dir / f"{preset}+distill.json",
    )
    if path.is_file() and meta.is_file():
        return SAPORM.load(path, device="cpu"), json.loads(meta.read_text())[
            "distill_s"
        ]
    tmp = models_dir / f"{preset}.copy.zip"
    model.save(tmp)
    student = SAPORM.load(tmp, device="cpu")
    tmp.unlink()
    env_kwargs = dict(OFFLINE_PRESETS[preset].env_kwargs)
    teacher = PCBFWrapper(gym.make("NGSIMMerge-v0", rollout_length=None, **env_kwargs))
    t0 = time.perf_counter()
    distill_filter(student, teacher, **{**RECIPE, "seed": DISTILL_SEED})
    distill_s = time.perf_counter() - t0
    student.save(path)
    meta.write_text(json.dumps({"distill_s": distill_s}) + "\n")
    return student, distill_s


def pd_tracker(obs: Any) -> Any:
    """A reference without learning: a PD controller of the tracking error
    along the dataset heading, ``u = -2 e - 3 (v - v_data)`` [m/s^2] (from
    NGSIMMerge-v0's observation: error, velocity, dataset velocity, heading),
    as the action of the env's default ``u_min, u_max = -6, 3``."""
    import numpy as np

    e, v, vd, t = obs[0:2], obs[2:4], obs[4:6], obs[6:8]
    u = -2.0 * float(e @ t) - 3.0 * float((v - vd) @ t)
    return np.array([np.clip((u + 1.5) / 4.5, -1.0, 1.0)])


def _rows(
    models: dict[str, Any], env_kwargs: dict[str, dict], n: int | None
) -> list[dict]:
    """Step 3: the test-split summary of every variant, unfiltered and
    filtered, after the references': the dataset ego and :func:`pd_tracker`
    (the first ``n`` episodes; all: None)."""
    from sb3_ext.experiments.offline import evaluate_offline

    def summary(policy: Any, kw: dict, filter_kwargs: dict | None = None) -> dict:
        return evaluate_offline(
            policy, env_kwargs=kw, filter_kwargs=filter_kwargs, n_episodes=n
        )[1]

    out = [{"variant": "dataset ego", "filter": False, **summary("dataset", {})}]
    for filt in (False, True):
        s = summary(pd_tracker, TRACKER_ENV, {} if filt else None)
        out.append({"variant": "PD tracker", "filter": filt, **s})
    for name, model in models.items():
        for filt in (False, True):
            s = summary(model, env_kwargs[name], {} if filt else None)
            out.append({"variant": name, "filter": filt, **s})
    return out


def _diagnostics(model: Any, preset: Any, n: int = DIAG_ROLLOUTS) -> dict[str, float]:
    """Why a preset tracks or not, from ``n`` rollouts of its training env
    with the trained policy's stochastic actions (as in training): the critic's
    explained variance of the bootstrapped returns, the share of steps with the
    host inside R_safe (do 4-step rollouts see the conflict?), the share where
    the policy's action violates its own CBF row (is the constraint active?),
    and the mean tracking error the rollouts reach."""
    import dataclasses

    import gymnasium as gym
    import numpy as np
    import torch

    from pcbf_filter import CBFQP, SafetyFilter

    kw = {**preset.env_kwargs, **preset.train_env_kwargs}
    env = gym.make("NGSIMMerge-v0", rollout_length=preset.rollout_length, **kw)
    base = env.unwrapped
    rows = SafetyFilter(
        dataclasses.replace(model.filter_config, lookahead="off"), CBFQP(1, -1.0, 1.0)
    )
    values, returns, inside, active, errors = [], [], 0, 0, []
    for seed in range(n):
        obs, _ = env.reset(seed=seed)
        seen, rewards, done = [obs], [], False
        while not done:
            action, _ = model.predict(obs, deterministic=False)
            state = base.safety_state()
            active += rows.filter(state, action).intervened
            inside += bool(np.linalg.norm(state.p_others[0] - state.p_ego) < 8.0)
            obs, r, terminated, truncated, info = env.step(action)
            seen.append(obs)
            rewards.append(r)
            errors.append(info["tracking_error"])
            done = terminated or truncated
        with torch.no_grad():
            v = model.policy.predict_values(torch.as_tensor(np.array(seen)))
        v = v.numpy().ravel()
        g = 0.0 if terminated else float(v[-1])
        for k in range(len(rewards) - 1, -1, -1):
            g = rewards[k] + model.gamma * g
            values.append(v[k])
            returns.append(g)
    env.close()
    ret, val = np.asarray(returns), np.asarray(values)
    return {
        "rollouts": n,
        "explained_variance": float(1.0 - np.var(ret - val) / np.var(ret)),
        "inside_r_safe_share": inside / len(errors),
        "row_active_share": active / len(errors),
        "tracking_error_in_rollouts_m": float(np.mean(errors)),
    }


def _lower_bound() -> dict[str, float]:
    """The tracking error no R_safe-keeping trajectory can go below: at each
    test step ``|p - p_data| >= r_safe - |p_data - p_host|`` (triangle
    inequality), mean and 95th percentile over the steps [m]."""
    import gymnasium as gym
    import numpy as np

    base = gym.make("NGSIMMerge-v0", split="test").unwrapped
    gap = np.concatenate(
        [np.maximum(base.config.r_safe - e.distance(), 0.0) for e in base.episodes]
    )
    return {"mean_m": float(gap.mean()), "p95_m": float(np.percentile(gap, 95))}


def _ship(variant: str, model: Any, row: dict, command: str, train_s: float) -> None:
    """Step 4: the model and its card."""
    from sb3_ext.experiments.offline import OFFLINE_PRESETS

    preset = OFFLINE_PRESETS[variant.split("+")[0]]
    zip_path = SHIPPED.with_suffix(".zip")
    zip_path.parent.mkdir(parents=True, exist_ok=True)
    model.save(zip_path)
    card = {
        "algo": "saporm",
        "env_id": "NGSIMMerge-v0",
        "env_kwargs": dict(preset.env_kwargs),
        "preset": preset.name,
        "distilled": variant.endswith("+distill"),
        "card": {
            "command": command,
            "train_wall_s": train_s,
            "evaluate": "sb3_ext.experiments.offline.evaluate_offline(model, "
            f"env_kwargs={dict(preset.env_kwargs)!r})",
            "evaluation": {
                k: v for k, v in row.items() if k not in ("variant", "filter")
            },
        },
        "model_sha256": hashlib.sha256(zip_path.read_bytes()).hexdigest(),
    }
    SHIPPED.with_suffix(".json").write_text(json.dumps(card, indent=2) + "\n")


def _figures(model: Any, env_kwargs: dict) -> list[str]:
    """Step 4: Fig. 7 of the whole dataset; Figs. 4 / 8 of the two test
    episodes whose dataset ego comes closest to the host."""
    import gymnasium as gym

    from envs.ngsim.plot import plot_dataset, plot_policy, rollout_policy

    env = gym.make("NGSIMMerge-v0", split="test", rollout_length=None, **env_kwargs)
    base = env.unwrapped
    plot_dataset(base.dataset.episodes, FIGURES / "ngsim_dataset.png")
    closest = sorted(
        range(len(base.episodes)), key=lambda i: base.episodes[i].distance().min()
    )
    names = ["ngsim_dataset.png"]
    for j, i in enumerate(closest[:2]):
        ep = base.episodes[i]
        p = rollout_policy(env, model, episode=i, seed=i)
        name = f"ngsim_offline_{j}.png"
        plot_policy(
            ep,
            p,
            FIGURES / name,
            r_safe=base.config.r_safe,
            title=f"test episode {ep.episode_id}: the shipped policy "
            "(black, unfiltered) vs the dataset ego (green)",
        )
        names.append(name)
    return names


def _cell(x: Any, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def section(result: dict[str, Any]) -> str:
    """The benchmark's part of docs/results.md, from its JSON ``result``."""
    meta = result["meta"]
    rows = [
        [
            r["variant"],
            "PCBF" if r["filter"] else "none",
            f"{r['tracking_error_mean_m']:.2f}",
            f"{r['tracking_error_p95_m']:.2f}",
            f"{r['tracking_error_per_distance']:.1%}",
            f"{r['collisions']}/{r['episodes']}",
            _cell(r["kept_r_safe_share"], ".1%"),
            f"{r['steps_inside_r_safe_share']:.3f}",
            f"{r['merged']}/{r['episodes']}",
            _cell(r["time_to_merge_mean_s"], ".2f"),
        ]
        for r in result["rows"]
    ]
    head = ["variant", "filter", "tracking [m]", "p95 [m]", "per distance"]
    head += ["collisions", "kept R_safe", "R_safe steps", "merged", "t merge [s]"]
    presets = "; ".join(
        f"`{name}`: {p['epochs']} epochs x {p['n_trajectories']} rollouts of "
        f"{p['rollout_length']} steps, env {p['env_kwargs'] or '{}'}, training "
        f"env {p['train_env_kwargs'] or '{}'}, {p['train_s'] / 60:.0f} min"
        for name, p in meta["presets"].items()
    )
    diag = [
        [
            f"`{name}`",
            f"{d['explained_variance']:.3f}",
            f"{d['inside_r_safe_share']:.3f}",
            f"{d['row_active_share']:.3f}",
            f"{d['tracking_error_in_rollouts_m']:.3f}",
        ]
        for name, p in meta["presets"].items()
        for d in [p["diagnostics"]]
    ]
    lb, ds = meta["lower_bound"], meta["dataset"]
    start = result["rows"][0]["starts_inside_r_safe"]
    return "\n".join(
        [
            f"`{meta['command']}`. Dataset: {ds['episodes']} merges, "
            f"{ds['steps']:,} steps (test split {ds['test']} episodes), the shipped "
            "synthetic raw-format set. Presets: " + presets + ". Each test episode "
            "rolled out whole from its first frame, the host replayed; "
            "tracking = mean distance to the dataset ego over all steps (p95: 95th "
            "percentile), per distance = mean tracking error / mean distance the "
            "dataset ego drove; kept R_safe = share of the episodes that start "
            f"outside R_safe = 8 m whose distance never drops below it ({start} of "
            f"{result['rows'][0]['episodes']} start inside: counted apart); "
            "collision = centre distance < 4.5 m; merged = crossed the ramp / "
            "auxiliary-lane boundary.",
            "",
            *table(head, rows, "llrrrrrrrr"),
            "",
            "Keeping R_safe costs tracking: at each step no trajectory outside "
            "R_safe is closer to the dataset ego than `R_safe - d(dataset ego, "
            f"host)`, {lb['mean_m']:.2f} m on average over the test steps "
            f"(p95 {lb['p95_m']:.2f} m).",
            "",
            "What the training rollouts see (each preset's training env and "
            "trained policy, stochastic actions as in training, "
            f"{next(iter(meta['presets'].values()))['diagnostics']['rollouts']} "
            "rollouts): the critic's explained variance of the bootstrapped "
            "returns, the share of steps with the host inside R_safe, the share "
            "where the policy's action violates its CBF row, the mean tracking "
            "error reached:",
            "",
            *table(
                ["preset", "critic EV", "inside R_safe", "row active", "tracking [m]"],
                diag,
            ),
            "",
            *(f"![{Path(f).stem}](figures/{f})\n" for f in result["figures"]),
        ]
    )


def _dataset_meta() -> dict[str, int]:
    import gymnasium as gym

    base = gym.make("NGSIMMerge-v0").unwrapped
    eps = base.dataset.episodes
    return {
        "episodes": len(eps),
        "steps": int(sum(e.n_steps for e in eps)),
        "test": sum(e.split == "test" for e in eps),
    }


def _trained(args: argparse.Namespace) -> tuple[dict, dict, dict, dict]:
    """Steps 1-2 for the options: per variant its model, training wall time
    [s] and env keywords, and per preset what the result records."""
    import dataclasses

    from pcbf_filter.validation import choice
    from sb3_ext.experiments.offline import OFFLINE_PRESETS

    names = [n.strip() for n in args.presets.split(",") if n.strip()]
    models, train_s, env_kwargs, presets = {}, {}, {}, {}
    for name in names:
        pr = OFFLINE_PRESETS[choice("--presets", name, tuple(OFFLINE_PRESETS))]
        given = {"epochs": args.epochs, "n_trajectories": args.n_trajectories}
        pr = dataclasses.replace(pr, **{k: v for k, v in given.items() if v})
        models[name], train_s[name] = _model(pr, args.models_dir)
        env_kwargs[name] = dict(pr.env_kwargs)
        diagnostics = _diagnostics(models[name], pr, args.diag_rollouts)
        presets[name] = {
            "epochs": pr.epochs,
            "n_trajectories": pr.n_trajectories,
            "rollout_length": pr.rollout_length,
            "env_kwargs": dict(pr.env_kwargs),
            "train_env_kwargs": dict(pr.train_env_kwargs),
            "saporm_kwargs": dict(pr.saporm_kwargs),
            "train_s": train_s[name],
            "diagnostics": diagnostics,
        }
    if args.distill is not None:
        choice("--distill", args.distill, tuple(names))
        v = f"{args.distill}+distill"
        models[v], presets[args.distill]["distill_s"] = _distill(
            models[args.distill], args.distill, args.models_dir
        )
        env_kwargs[v], train_s[v] = env_kwargs[args.distill], train_s[args.distill]
    return models, train_s, env_kwargs, presets


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", default="paper,tracking,tracking-order2")
    p.add_argument("--epochs", type=int, default=None, help="default: the preset's")
    p.add_argument(
        "--n-trajectories", type=int, default=None, help="default: the preset's"
    )
    p.add_argument("--episodes", type=int, default=None, help="default: all test")
    p.add_argument("--diag-rollouts", type=int, default=DIAG_ROLLOUTS)
    p.add_argument("--models-dir", type=Path, default=ROOT / "runs" / "ngsim_offline")
    p.add_argument("--distill", default=None, metavar="PRESET")
    p.add_argument("--ship", default=None, metavar="VARIANT")
    p.add_argument("--figures", action="store_true")
    p.add_argument("--out", type=Path, default=RESULTS / "ngsim_offline.json")
    args = p.parse_args(argv)
    import torch

    from pcbf_filter.validation import choice

    torch.set_num_threads(1)
    models, train_s, env_kwargs, presets = _trained(args)
    meta = run_meta("ngsim_offline", argv)
    meta.update(presets=presets, lower_bound=_lower_bound(), dataset=_dataset_meta())
    result = {
        "meta": meta,
        "rows": _rows(models, env_kwargs, args.episodes),
        "figures": [],
    }
    if args.ship is not None:
        choice("--ship", args.ship, tuple(models))
        row = next(
            r for r in result["rows"] if r["variant"] == args.ship and not r["filter"]
        )
        _ship(args.ship, models[args.ship], row, meta["command"], train_s[args.ship])
        result["shipped"] = args.ship
        if args.figures:
            result["figures"] = _figures(models[args.ship], env_kwargs[args.ship])
    write_result(args.out, result)
    print(section(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
