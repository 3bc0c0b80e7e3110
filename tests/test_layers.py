"""The import contract of the three packages (DESIGN.md, "Layers and packages").

- Packages import one way: ``odometry`` <- ``loopclosure`` <- ``eval``.
- The base layer (``odometry.base``) imports nothing of the rest.
- No module imports a private (``_name``) name or module of another module.
- No import cycle between modules.
- ``import loopclosure.closer`` (the plug-in) loads neither the readers, the simulator, the front end, the SLAM
  pipeline, training, ``eval`` nor torch.

Every import statement counts, at module level or inside a function (a deferred import is still a dependency).
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("odometry", "loopclosure", "eval")
RANK = {name: rank for rank, name in enumerate(PACKAGES)}
MAX_LINES = 500


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for package in PACKAGES for p in sorted((ROOT / package).rglob("*.py"))}


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The module an imported dotted name lives in (``a.b.c`` may be the attribute ``c`` of module ``a.b``)."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def _imports(module: str) -> list[tuple[str, str | None, int]]:
    """(imported module, imported name or None, line) for every first-party import of ``module``."""
    tree = ast.parse(MODULES[module].read_text())
    package = module if MODULES[module].name == "__init__.py" else module.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] in PACKAGES:
                    found.append((alias.name, None, node.lineno))
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            if base.split(".")[0] not in PACKAGES:
                continue
            for alias in node.names:
                full = f"{base}.{alias.name}"
                if full in MODULES:  # `from package import module`
                    found.append((full, None, node.lineno))
                else:
                    found.append((base, alias.name, node.lineno))
    return found


def _edges() -> dict[str, set[str]]:
    graph = {}
    for module in MODULES:
        targets = {_resolve(target) for target, _, _ in _imports(module)}
        graph[module] = {t for t in targets if t is not None and t != module}
    return graph


def test_every_module_parses_and_the_tree_is_found():
    assert {"odometry.base.errors", "loopclosure.closer", "eval.cli"} <= set(MODULES)


def test_packages_import_one_way():
    wrong = []
    for module in MODULES:
        for target, _, line in _imports(module):
            if RANK[target.split(".")[0]] > RANK[module.split(".")[0]]:
                wrong.append(f"{module}:{line} imports {target}")
    assert not wrong, "\n".join(wrong)


def test_base_layer_imports_only_the_base():
    wrong = [
        f"{module}:{line} imports {target}"
        for module in MODULES
        if module.startswith("odometry.base")
        for target, _, line in _imports(module)
        if not (target == "odometry.base" or target.startswith("odometry.base."))
    ]
    assert not wrong, "\n".join(wrong)


def test_no_module_imports_another_modules_private_names():
    wrong = []
    for module in MODULES:
        for target, name, line in _imports(module):
            private_module = any(part.startswith("_") and part != "__init__" for part in target.split("."))
            private_name = name is not None and name.startswith("_") and not name.startswith("__")
            if (private_module or private_name) and _resolve(target) != module:
                wrong.append(f"{module}:{line} imports {target}.{name or ''}")
    assert not wrong, "\n".join(wrong)


def test_no_import_cycle_between_modules():
    graph = _edges()
    # Tarjan's strongly connected components; a component of more than one module is a cycle.
    index, low, stack, on_stack, cycles, counter = {}, {}, [], set(), [], [0]

    def visit(node: str) -> None:
        index[node] = low[node] = counter[0]
        counter[0] += 1
        stack.append(node)
        on_stack.add(node)
        for nxt in graph[node]:
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for node in graph:
        if node not in index:
            visit(node)
    assert cycles == []


def test_the_plug_in_loads_no_odometry_eval_or_torch():
    code = "import json, sys; import loopclosure.closer; print(json.dumps(sorted(sys.modules)))"
    env_path = str(ROOT)
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT, env={"PYTHONPATH": env_path}
    )
    loaded = set(json.loads(out.stdout))
    first_party = sorted(m for m in loaded if m.split(".")[0] in PACKAGES)
    forbidden = [
        m
        for m in loaded
        if m.split(".")[0] in ("eval", "torch", "kiss_icp", "trimesh", "rosbags")
        or m.startswith(("odometry.datasets", "odometry.sim", "odometry.frontend", "odometry.frame"))
        or m.startswith(("loopclosure.slam", "loopclosure.training", "loopclosure.cli"))
    ]
    assert not forbidden, forbidden
    assert "loopclosure.closer" in first_party and "odometry.base.errors" in first_party


@pytest.mark.parametrize("package", PACKAGES)
def test_no_file_over_the_line_limit(package):
    # Files under rewrites of their own, whose owners split them (reported to the lead): the simulator's world
    # builder and the sparse engine's coordinate manager.
    exempt = {"odometry/sim/world.py"}
    long = {
        str(p.relative_to(ROOT)): n
        for p in (ROOT / package).rglob("*.py")
        if (n := len(p.read_text().splitlines())) > MAX_LINES and str(p.relative_to(ROOT)) not in exempt
    }
    assert not long, long
