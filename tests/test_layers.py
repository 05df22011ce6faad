"""The package layers, checked from the source (ast): no import circles, no import from a higher
layer. Every import counts, also those inside functions.

    cha_core substrate (lowest first): plotting, config, progress -> body -> avatar -> garments -> drive ->
        render -> physics -> metrics -> motion -> data
    cha_core stages: may import the substrate and earlier stages of STAGES, never a later one
    cha_ros: may import cha_core; only its command modules (cli.py, *_cli.py) import cha_bench
    cha_bench: on top (benchmarks and evaluation of every stage)
cha_core never imports rclpy, cha_msgs or cha_ros (pure algorithms).
"""
from __future__ import annotations

import ast
from pathlib import Path

from helpers import REPO

SUBSTRATE = ("plotting", "config", "progress", "body", "avatar", "garments", "drive", "render", "physics", "metrics",
             "motion", "data")
STAGES = ("selection", "hps", "recon", "separation", "recovery", "editing", "effects", "dynamics", "stream")
ROS_ONLY = ("rclpy", "cha_msgs", "rcl_interfaces", "diagnostic_msgs", "sensor_msgs", "visualization_msgs",
            "std_msgs", "builtin_interfaces", "rosgraph_msgs", "cha_ros", "cha_bench")


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(source: str, module: str, is_package: bool, modules: set[str] = frozenset()) -> set[str]:
    """Absolute names of every module `module` imports (relative imports resolved). `from pkg import
    sub` of a module pkg.sub among `modules` counts as importing pkg.sub (the idiom inside a package)."""
    package = module if is_package else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            submodules = {f"{target}.{alias.name}" for alias in node.names} & set(modules)
            found.update(submodules)
            if len(submodules) < len(node.names):
                found.add(target)
                found.update(f"{target}.{alias.name}" for alias in node.names)
    return found


def import_graph(sources: dict[str, tuple[str, bool]]) -> dict[str, set[str]]:
    """{module: modules of `sources` it imports}; sources: {module: (source text, is_package)}."""
    modules = set(sources)
    return {module: {name for name in imports_of(text, module, is_package, modules)
                     if name in sources and name != module}
            for module, (text, is_package) in sources.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one member (Tarjan), each sorted."""
    index, low, on_stack, stack, result, counter = {}, {}, set(), [], [], [0]

    def visit(node: str) -> None:
        index[node] = low[node] = counter[0]
        counter[0] += 1
        stack.append(node)
        on_stack.add(node)
        for successor in sorted(graph.get(node, ())):
            if successor not in index:
                visit(successor)
                low[node] = min(low[node], low[successor])
            elif successor in on_stack:
                low[node] = min(low[node], index[successor])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                result.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return result


def package_of(module: str) -> str:
    return ".".join(module.split(".")[:2])


def layer_violations(sources: dict[str, tuple[str, bool]]) -> list[str]:
    """Every import that breaks the rules of the module docstring, as 'importer -> imported: why'."""
    order = [f"cha_core.{name}" for name in SUBSTRATE + STAGES]
    rank = {name: position for position, name in enumerate(order)}
    violations = []
    for module, (text, is_package) in sorted(sources.items()):
        for name in sorted(imports_of(text, module, is_package)):
            top = name.split(".")[0]
            if module.startswith("cha_core"):
                if top in ROS_ONLY:
                    violations.append(f"{module} -> {name}: cha_core never imports ROS, cha_ros or cha_bench")
                    continue
                if top != "cha_core" or module == "cha_core":
                    continue
                mine, theirs = package_of(module), package_of(name)
                if mine == theirs or theirs == "cha_core":
                    continue
                if mine not in rank or theirs not in rank:
                    violations.append(f"{module} -> {name}: {mine if mine not in rank else theirs} has no layer")
                elif rank[theirs] > rank[mine]:
                    violations.append(f"{module} -> {name}: {theirs} is above {mine}")
            elif module.startswith("cha_ros") and top == "cha_bench":
                command = module == "cha_ros.cli" or module.endswith("_cli")
                if not command:
                    violations.append(f"{module} -> {name}: only the cha command modules import cha_bench")
    return violations


def repo_sources() -> dict[str, tuple[str, bool]]:
    sources = {}
    for package in ("cha_core", "cha_ros", "cha_bench"):
        for path in sorted((REPO / package).rglob("*.py")):
            sources[module_name(path, REPO)] = (path.read_text(), path.name == "__init__.py")
    return sources


def test_no_import_circles_between_modules_or_cha_core_packages():
    sources = repo_sources()
    graph = import_graph(sources)
    assert cycles(graph) == []
    packages: dict[str, set[str]] = {}
    for module, targets in graph.items():
        if module.startswith("cha_core."):
            packages.setdefault(package_of(module), set()).update(
                package_of(target) for target in targets if target.startswith("cha_core.") and target.count("."))
    assert cycles({package: targets - {package} for package, targets in packages.items()}) == []


def test_no_import_from_a_higher_layer():
    assert layer_violations(repo_sources()) == []


def test_every_cha_core_package_has_a_layer():
    packages = {path.name for path in (REPO / "cha_core").iterdir()
                if path.is_dir() and (path / "__init__.py").exists()}
    modules = {path.stem for path in (REPO / "cha_core").glob("*.py") if path.stem != "__init__"}
    assert packages | modules == set(SUBSTRATE + STAGES)


def test_the_checks_catch_a_reintroduced_circle_and_an_upward_import():
    """The checker itself on made-up sources: a circle like the one dynamics.inference <-> train
    had, a substrate package importing a stage, ROS in the core and a node importing a bench."""
    sources = {
        "cha_core.dynamics.inference": ("from cha_core.dynamics.train import model_config_from_dict\n", False),
        "cha_core.dynamics.train": ("from .inference import Projection\n", False),
        "cha_core.physics.solver": ("def f():\n    from cha_core.dynamics.inference import x\n", False),
        "cha_core.body.model": ("import rclpy\n", False),
        "cha_ros.dynamics_node": ("from cha_bench.dynamics.bench import Row\n", False),
        "cha_ros.train_cli": ("from cha_bench.dynamics.evaluate import evaluate_checkpoint\n", False),
    }
    assert cycles(import_graph(sources)) == [["cha_core.dynamics.inference", "cha_core.dynamics.train"]]
    assert layer_violations(sources) == [
        "cha_core.body.model -> rclpy: cha_core never imports ROS, cha_ros or cha_bench",
        "cha_core.physics.solver -> cha_core.dynamics.inference: cha_core.dynamics is above cha_core.physics",
        "cha_core.physics.solver -> cha_core.dynamics.inference.x: cha_core.dynamics is above cha_core.physics",
        "cha_ros.dynamics_node -> cha_bench.dynamics.bench: only the cha command modules import cha_bench",
        "cha_ros.dynamics_node -> cha_bench.dynamics.bench.Row: only the cha command modules import cha_bench",
    ]
