"""``pcbf train | evaluate``.

Heavy imports (torch, SB3) happen inside the command functions so that
``pcbf --help`` stays fast. ``compare`` and ``demo``: :mod:`sb3_ext.cli.compare`.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from . import CLIError
from .options import (
    add_filter_args,
    add_model_args,
    check_algo,
    check_env,
    check_json_path,
    check_out,
    describe_filter,
    filter_settings,
    json_option,
    net_arch,
    options,
)

__all__ = ["register"]


# ---------------------------------------------------------------------------
# train


def _preset_config(
    args: argparse.Namespace,
    algo: str,
    env_id: str,
    env_kwargs: dict[str, Any],
    algo_kwargs: dict[str, Any],
) -> Any:
    """``--preset NAME``: the preset's run, explicit options on top."""
    import dataclasses

    from sb3_ext.presets import preset

    with options(preset="--preset", algo="--algo", host_speed_kmh="--env-kwargs"):
        p = preset(
            args.preset,
            env_id,
            host_speed_kmh=float(env_kwargs.get("host_speed_kmh", 40.0)),
        )
        base = p.train_config(
            algo, seed=args.seed, timesteps=args.timesteps, filter=args.filter
        )
    if args.timesteps % p.rollout_steps:
        raise CLIError(
            f"--timesteps: the {args.preset!r} preset updates every "
            f"{p.rollout_steps} steps; give a multiple of it, got {args.timesteps}"
        )
    return dataclasses.replace(
        base,
        env_kwargs={**base.env_kwargs, **env_kwargs},
        algo_kwargs={**base.algo_kwargs, **algo_kwargs},
        policy_kwargs=net_arch(args.net_arch) or base.policy_kwargs,
        filter_settings=filter_settings(args, base.filter_settings),
        preset=p.name,
    )


def _train_config(args: argparse.Namespace, algo: str, env_id: str) -> Any:
    """The run's :class:`TrainConfig` from the options (``--preset``'s, or
    the options alone)."""
    from sb3_ext.experiments.config import TrainConfig

    with options():
        env_kwargs = json_option("--env-kwargs", args.env_kwargs)
        algo_kwargs = json_option("--algo-kwargs", args.algo_kwargs)
        if args.preset is not None:
            if args.start_states is not None:
                raise CLIError("--start-states: a --preset brings its own start states")
            return _preset_config(args, algo, env_id, env_kwargs, algo_kwargs)
        return TrainConfig(
            algo=algo,
            env_id=env_id,
            filter=args.filter,
            seed=args.seed,
            timesteps=args.timesteps,
            env_kwargs=env_kwargs,
            filter_settings=filter_settings(args),
            algo_kwargs=algo_kwargs,
            policy_kwargs=net_arch(args.net_arch),
            start_states=(
                None
                if args.start_states is None
                else json_option("--start-states", args.start_states)
            ),
        )


def _cmd_train(args: argparse.Namespace) -> int:
    algo = check_algo(args.algo)
    env_id = check_env(args.env)
    from sb3_ext.experiments.train import train

    # Every option is checked before --out is created: a rejected command
    # leaves nothing behind.
    cfg = _train_config(args, algo, env_id)
    if args.checkpoint_every is not None:
        from pcbf_filter.validation import int_at_least

        with options():
            int_at_least("checkpoint_every", args.checkpoint_every, 1)
    tag = "filtered" if args.filter else "unfiltered"
    out = check_out(Path(args.out or f"runs/{algo}_{tag}_s{args.seed}"))
    with options():
        res = train(
            cfg,
            out,
            progress=args.progress,
            tensorboard_log=None if args.no_tensorboard else out / "tb",
            verbose=args.verbose,
            checkpoint_every=args.checkpoint_every,
            resume=args.resume,
        )
    if args.filter and not cfg.train_filtered:
        print(
            f"note: {algo} builds the CBF rows itself and trains without the wrapper; "
            "`pcbf evaluate MODEL` deploys it through the filter (model.json says "
            "--filter)"
        )
    resumed = f", resumed at {res.resumed_from}" if res.resumed_from else ""
    print(
        f"trained {algo} on {env_id} ({'PCBF' if cfg.train_filtered else 'no filter'}, "
        f"seed {cfg.seed}, {cfg.timesteps} steps{resumed}, {res.wall_time_s:.1f} s, "
        f"{len(res.episodes)} episodes) -> {res.model_path}"
    )
    return 0


# ---------------------------------------------------------------------------
# evaluate


def _check_evaluate_options(
    args: argparse.Namespace,
) -> tuple[Path, Any, dict[str, Any]]:
    """Every option checked before the model is loaded: the model's path, the
    evaluation protocol and ``--env-kwargs``."""
    from sb3_ext.experiments.config import EvalConfig

    model_path = Path(args.model)
    if model_path.is_dir():
        raise CLIError(f"MODEL: {args.model!r} is a directory, not a model.zip")
    if not model_path.is_file() and not model_path.with_suffix(".zip").is_file():
        raise FileNotFoundError(f"MODEL: no such file {args.model!r}")
    if args.algo is not None:
        check_algo(args.algo)
    if args.env is not None:
        check_env(args.env)
    env_kwargs = json_option("--env-kwargs", args.env_kwargs)
    with options():
        eval_config = EvalConfig(
            episodes=args.episodes,
            seed_base=args.seed_base,
            deterministic=not args.stochastic,
        )
        filter_settings(args)
    return model_path, eval_config, env_kwargs


def _deployment(
    args: argparse.Namespace, saved: Any, env_kwargs: dict[str, Any]
) -> tuple[str, dict[str, Any], Any, bool]:
    """Env, its keywords, filter settings and whether to filter: the options,
    else as the model was trained (``saved``: its config, or None)."""
    env_id = args.env or (saved.env_id if saved is not None else "RampMerge-v0")
    check_env(env_id)
    if args.env_kwargs is None and saved is not None and env_id == saved.env_id:
        env_kwargs = dict(saved.env_kwargs)
    with options():
        settings = filter_settings(
            args, saved.filter_settings if saved is not None else None
        )
    # Deploy as trained (model.json's --filter) unless --filter/--no-filter.
    filtered = args.filter if args.filter is not None else bool(saved and saved.filter)
    return env_id, env_kwargs, settings, filtered


def _metrics_table(args: argparse.Namespace, head: str, metrics: Any) -> str:
    """The metrics table of ``pcbf evaluate`` under the line ``head``."""
    from sb3_ext.experiments.evaluate import METRIC_DESCRIPTIONS

    lines = [
        f"{head}, {args.episodes} episodes (env seeds {args.seed_base}..."
        f"{args.seed_base + args.episodes - 1}"
        f"{', sampled actions' if args.stochastic else ''})",
        "",
        "| metric | value | meaning |",
        "|---|---:|---|",
    ]
    for key, meaning in METRIC_DESCRIPTIONS.items():
        v = metrics[key]
        lines.append(f"| {key} | {'n/a' if v != v else f'{v:.4g}'} | {meaning} |")
    return "\n".join(lines)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    model_path, eval_config, env_kwargs = _check_evaluate_options(args)
    json_path = check_json_path(args.json)
    from sb3_ext.experiments.compare import dumps_json
    from sb3_ext.experiments.evaluate import evaluate_agent
    from sb3_ext.experiments.train import load_model, single_thread

    with options():
        model, saved = load_model(model_path, args.algo)
    env_id, env_kwargs, settings, filtered = _deployment(args, saved, env_kwargs)
    with single_thread():
        ev = evaluate_agent(
            model,
            env_id,
            filtered=filtered,
            filter_settings=settings,
            env_kwargs=env_kwargs,
            eval_config=eval_config,
        )
    deployment = describe_filter(settings) if filtered else "no filter"
    print(_metrics_table(args, f"{model_path} on {env_id}, {deployment}", ev.metrics))
    if json_path is not None:
        from envs._io import atomic_write

        record = {**ev.metrics, "filtered": filtered, "env_id": env_id}
        atomic_write(json_path, dumps_json(record, indent=2) + "\n")
    return 0


# ---------------------------------------------------------------------------


def _register_train(subparsers: Any) -> None:
    p = subparsers.add_parser("train", help="train one agent (optionally through PCBF)")
    p.add_argument("--algo", required=True, help="ppo, a2c, sac, td3, trpo or saporm")
    p.add_argument("--env", default="RampMerge-v0")
    p.add_argument("--filter", action="store_true", help="train through PCBFWrapper")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timesteps", type=int, default=10_000)
    p.add_argument("--out", help="output folder (default runs/<algo>_<filter>_s<seed>)")
    p.add_argument("--progress", action="store_true", help="show a progress bar")
    p.add_argument("--no-tensorboard", action="store_true")
    p.add_argument("--algo-kwargs", help="JSON object of constructor overrides")
    p.add_argument(
        "--preset",
        help="training protocol: 'paper' = app. C (100 x 20-step rollouts from "
        "saved-state starts, 256-256/256 nets, alpha 0.75, eta 0.99, dt 0.01, "
        "R_safe 8 m, 35 km/h; host speed from --env-kwargs host_speed_kmh, "
        "default 40); explicit options override it (docs/saporm.md)",
    )
    p.add_argument(
        "--start-states",
        help="JSON object of StartStateSampler keywords: whole training episodes "
        'start from its mixture, e.g. {"p_reset": 0.8, "p_saved": 0.1} '
        "(RampMerge family; evaluation keeps the ordinary reset)",
    )
    p.add_argument("--verbose", type=int, default=0, help="SB3 verbosity")
    p.add_argument(
        "--checkpoint-every",
        type=int,
        metavar="N",
        help="save a resumable checkpoint to OUT/checkpoints every N steps",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue from the last checkpoint in OUT (same options)",
    )
    add_model_args(p)
    add_filter_args(p)
    p.set_defaults(func=_cmd_train)


def _register_evaluate(subparsers: Any) -> None:
    p = subparsers.add_parser("evaluate", help="metrics table of a saved model")
    p.add_argument("model", metavar="MODEL", help="model.zip written by pcbf train")
    p.add_argument("--env", help="env id (default: the one it was trained on)")
    p.add_argument("--algo", help="algorithm (default: read from model.json)")
    p.add_argument(
        "--filter",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="deploy through PCBFWrapper, or not (default: as trained, model.json)",
    )
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed-base", type=int, default=10_000, help="episode i: seed+i")
    p.add_argument("--env-kwargs", help="JSON object of gym.make keywords")
    p.add_argument("--json", help="also write the metrics to this JSON file")
    p.add_argument(
        "--stochastic",
        action="store_true",
        help="sample the policy's actions (seeded per episode) instead of "
        "its deterministic action",
    )
    add_filter_args(p)
    p.set_defaults(func=_cmd_evaluate)


def register(subparsers: Any) -> None:
    """Add ``train`` and ``evaluate`` to the ``pcbf`` parser."""
    _register_train(subparsers)
    _register_evaluate(subparsers)
