"""
Who may import whom (``docs/architecture.md``): the rooms of the package in layers, no import that runs upward, no
import circle, the environment free of torch, cvxpy, SB3 and the filter, and no module over 500 lines.

Every import counts, at module level, inside functions and under ``TYPE_CHECKING`` alike.
"""

from __future__ import annotations

import ast
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "sb3_usdc"
# the rooms, lowest first: a module may import its own room and the rooms below it
LAYERS = (
    ("sb3_usdc.version", "sb3_usdc.geometry", "sb3_usdc.scene"),
    ("sb3_usdc.envs",),
    ("sb3_usdc.common",),
    ("sb3_usdc.safety",),
    ("sb3_usdc.dsac",),
    ("sb3_usdc.usdc",),
    (
        "sb3_usdc.zoo",
        "sb3_usdc.train",
        "sb3_usdc.metrics",
        "sb3_usdc.evaluation",
        "sb3_usdc.evaluate",
        "sb3_usdc.baselines",
        "sb3_usdc.grid",
        "sb3_usdc.table1",
        "sb3_usdc.plots",
        "sb3_usdc.experts",
        "sb3_usdc.__main__",
        "sb3_usdc",
    ),
)
# third-party packages a room must not load (the environment and the numpy-only geometry)
FORBIDDEN = {
    "sb3_usdc.geometry": ("torch", "cvxpy", "clarabel", "stable_baselines3", "highway_env", "gymnasium"),
    "sb3_usdc.scene": ("torch", "cvxpy", "clarabel", "stable_baselines3", "highway_env", "gymnasium"),
    "sb3_usdc.envs": ("torch", "cvxpy", "clarabel", "stable_baselines3", "rl_zoo3"),
}
MAX_LINES = 500


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(path): path for path in sorted(PACKAGE.rglob("*.py"))}


def imports_of(name: str) -> set[str]:
    """Every module ``name`` imports (sb3_usdc modules resolved to the module, third-party ones to their top level)."""
    path = MODULES[name]
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names if f"{base}.{alias.name}" in MODULES)
    resolved = set()
    for item in found:
        if item.startswith("sb3_usdc"):
            while item not in MODULES:  # sb3_usdc.envs.road.TASKS -> sb3_usdc.envs.road
                item = item.rpartition(".")[0]
            if item != name:
                resolved.add(item)
        else:
            resolved.add(item.split(".")[0])
    return resolved


def layer_of(name: str) -> int:
    for rank, rooms in enumerate(LAYERS):
        if any(name == room or name.startswith(room + ".") for room in rooms):
            return rank
    raise AssertionError(f"module {name} is in no room of LAYERS: add it to tests/test_architecture.py and the docs")


GRAPH = {name: {other for other in imports_of(name) if other in MODULES} for name in MODULES}


def test_every_module_has_a_room():
    for name in MODULES:
        layer_of(name)


def test_no_import_runs_upward():
    upward = []
    for name, imported in GRAPH.items():
        for other in imported:
            if other != "sb3_usdc" and layer_of(other) > layer_of(name):
                upward.append(f"{name} -> {other}")
    assert not upward, "imports that run upward: " + ", ".join(sorted(upward))


def test_no_import_circle():
    state: dict[str, int] = {}  # 1: on the stack, 2: done

    def visit(name: str, stack: list[str]) -> None:
        state[name] = 1
        for other in sorted(GRAPH[name]):
            if other == "sb3_usdc" or other.startswith("sb3_usdc.__"):
                continue
            if state.get(other) == 1:
                raise AssertionError("import circle: " + " -> ".join([*stack[stack.index(other) :], other]))
            if other not in state:
                visit(other, [*stack, other])
        state[name] = 2

    for name in GRAPH:
        if name not in state:
            visit(name, [name])


def test_rooms_do_not_load_forbidden_packages():
    offending = []
    for name in MODULES:
        for room, packages in FORBIDDEN.items():
            if name == room or name.startswith(room + "."):
                offending += [f"{name} -> {p}" for p in imports_of(name) if p in packages]
    assert not offending, "forbidden imports: " + ", ".join(sorted(offending))


def test_the_environment_runs_without_torch_cvxpy_sb3_or_the_filter():
    code = (
        "import sys, gymnasium as gym, numpy as np\n"
        "import sb3_usdc.envs\n"
        "env = gym.make('sb3_usdc/Intersection-v0')\n"
        "env.reset(seed=0)\n"
        "env.step(np.zeros(2))\n"
        "env.unwrapped.scene()\n"
        "print(sorted(m for m in ('torch', 'cvxpy', 'stable_baselines3', 'sb3_usdc.safety', 'sb3_usdc.common') "
        "if m in sys.modules))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert result.stdout.strip().splitlines()[-1] == "[]", result.stdout + result.stderr


@pytest.mark.parametrize("name", sorted(MODULES))
def test_no_module_over_500_lines(name):
    lines = len(MODULES[name].read_text().splitlines())
    assert lines <= MAX_LINES, f"{name} has {lines} lines (at most {MAX_LINES}): cut it by kind"


@pytest.mark.parametrize(
    ("old", "new", "name"),
    [
        ("sb3_usdc.experts", "sb3_usdc.envs.drivers", "RuleBasedExpert"),
        ("sb3_usdc.evaluation", "sb3_usdc.metrics", "table_rows"),
    ],
)
def test_deprecated_modules_reexport_their_new_home(old, new, name):
    import importlib

    sys.modules.pop(old, None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        module = importlib.import_module(old)
    assert any(issubclass(w.category, DeprecationWarning) and new in str(w.message) for w in caught)
    assert getattr(module, name) is getattr(importlib.import_module(new), name)
