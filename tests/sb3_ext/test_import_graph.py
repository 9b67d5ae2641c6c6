"""The project's modules import each other without cycles; dead names stay gone."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import envs

ROOT = Path(envs.__file__).resolve().parent.parent
PACKAGES = ("pcbf_filter", "envs", "sb3_ext")


def _modules() -> dict[str, tuple[Path, bool]]:
    mods = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            mods[".".join(parts[:-1] if is_pkg else parts)] = (path, is_pkg)
    return mods


def _graph() -> dict[str, set[str]]:
    """Module -> project modules it imports (also inside functions)."""
    mods = _modules()
    graph: dict[str, set[str]] = {}
    for name, (path, is_pkg) in mods.items():
        base = name.split(".") if is_pkg else name.split(".")[:-1]
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                parts = base[: len(base) - node.level + 1] if node.level else []
                target = ".".join(parts + ([node.module] if node.module else []))
                candidates = [target] + [f"{target}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                candidates = [a.name for a in node.names]
            else:
                continue
            # A package's own __init__ is loaded before its modules anyway.
            deps.update(
                c
                for c in candidates
                if c in mods and c != name and not name.startswith(c + ".")
            )
        graph[name] = {d for d in deps if not mods[d][1]}
    return graph


def test_no_import_cycle_between_modules():
    graph = _graph()
    cycles = []

    def visit(node: str, stack: list[str]) -> None:
        for dep in sorted(graph[node]):
            if dep in stack:
                cycles.append(" -> ".join([*stack[stack.index(dep) :], dep]))
            elif len(stack) < 10:
                visit(dep, [*stack, dep])

    for module in sorted(graph):
        visit(module, [module])
    assert cycles == []


def test_presets_and_their_names_agree():
    from sb3_ext.experiments.config import PRESET_NAMES, TrainConfig
    from sb3_ext.presets import PRESETS

    assert tuple(PRESETS) == PRESET_NAMES
    with pytest.raises(ValueError, match="preset"):
        TrainConfig(algo="ppo", preset="nope")


@pytest.mark.parametrize(
    ("module", "name"),
    [
        ("envs.ramp_merge", "EGO_OBS"),
        ("envs.ramp_merge", "HOST_OBS"),
        ("envs.ngsim.loader", "OUTPUT_COLUMNS"),
        ("envs._config", "ConfigMixin.field_names"),
    ],
)
def test_dead_names_are_gone(module, name):
    import importlib

    obj = importlib.import_module(module)
    *owners, last = name.split(".")
    for owner in owners:
        obj = getattr(obj, owner)
    assert not hasattr(obj, last)


def test_every_config_key_check_raises_unknown_key_error():
    import gymnasium as gym

    from envs.ngsim.extract import ExtractConfig
    from envs.ramp_merge import RampMergeConfig
    from pcbf_filter import UnknownKeyError
    from sb3_ext.experiments.config import EvalConfig, FilterSettings, TrainConfig

    calls = [
        lambda: FilterSettings.from_dict({"alpah": 1.0}),
        lambda: TrainConfig.from_dict({"algo": "ppo", "alpah": 1}),
        lambda: EvalConfig.from_dict({"alpah": 1}),
        lambda: ExtractConfig.from_dict({"alpah": 1}),
        lambda: RampMergeConfig().replace(alpah=1),
        lambda: gym.make("HighwayRampMerge-v0", config={"alpah": 1}),
    ]
    for call in calls:
        with pytest.raises(UnknownKeyError) as err:
            call()
        assert err.value.argument == "alpah"
