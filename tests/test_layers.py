"""The product's imports go one way: layers, no cycles, never the experiments.

Every ``import`` and ``from ... import`` of every product module is read with ``ast`` -
those inside functions too, which is where a cycle hides - and checked against the
layers of docs/architecture.md (a module may import its own package and any lower
layer, nothing above or beside it):

    9  services.cli                                              the `swervenav` dispatcher
    8  benchmarks                                                `swervenav bench`: measures everything below
    7  services.launcher, services.eval_cli, dashboard           the stack, `swervenav eval`, the operator's side
    6  services.evaluate                                         the method's table: methods x scenarios x tasks
    5  services.rollout                                          one closed-loop trial (evaluation, data collection)
    4  services.policy                                           SAC: networks, training, the service
    3  services.task                                             the RL task: state, reward, Gymnasium env
    2  services.planner, services.record                         A*, DWA, TEB, the shield; MCAP record, replay, Foxglove
    1  services.sim, services.fuzzy                              the simulator; the fuzzy mode controller
    0  services.common                                           messages, bus, robot parameters
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PRODUCT = ("services", "dashboard", "benchmarks")
LAYERS: dict[str, int] = {
    "services.common": 0,
    "services.sim": 1, "services.fuzzy": 1,
    "services.planner": 2, "services.record": 2,
    "services.task": 3,
    "services.policy": 4,
    "services.rollout": 5,
    "services.evaluate": 6,
    "services.launcher": 7, "services.eval_cli": 7, "dashboard": 7,
    "benchmarks": 8,
    "services.cli": 9,
}


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def product_modules() -> dict[str, Path]:
    return {module_name(p): p for top in PRODUCT for p in sorted((ROOT / top).rglob("*.py"))}


def imports_of(path: Path, name: str) -> list[tuple[str, int]]:
    """(imported module, line) of every import in the file, function bodies included."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the package
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.append((mod, node.lineno))
            out += [(f"{mod}.{a.name}", node.lineno) for a in node.names]  # `from pkg import module`
    return out


def layer_of(module: str) -> tuple[str, int] | None:
    """(the layer's package, its rank) of a product module; None for anything else."""
    best = None
    for pkg, rank in LAYERS.items():
        if module == pkg or module.startswith(pkg + "."):
            if best is None or len(pkg) > len(best[0]):
                best = (pkg, rank)
    return best


def graph() -> dict[str, set[str]]:
    """Product module -> the product modules it imports (names that are modules only)."""
    mods = product_modules()
    return {name: {m for m, _ in imports_of(path, name) if m in mods and m != name}
            for name, path in mods.items()}


def test_every_product_module_has_a_layer():
    missing = sorted(n for n in product_modules() if layer_of(n) is None and n not in ("services",))
    assert not missing, f"modules outside every layer of tests/test_layers.py: {missing}"


def test_no_module_imports_a_higher_or_a_sibling_layer():
    bad = []
    for name, path in product_modules().items():
        mine = layer_of(name)
        if mine is None:
            continue
        for mod, line in imports_of(path, name):
            theirs = layer_of(mod)
            if theirs is None or theirs[0] == mine[0]:
                continue
            if theirs[1] >= mine[1]:
                bad.append(f"{path.relative_to(ROOT)}:{line} ({mine[0]}, layer {mine[1]}) imports {mod} "
                           f"({theirs[0]}, layer {theirs[1]})")
    assert not bad, "imports that go up or sideways:\n" + "\n".join(bad)


def test_the_product_never_imports_the_experiments():
    bad = [f"{p.relative_to(ROOT)}:{line} imports {mod}" for name, p in product_modules().items()
           for mod, line in imports_of(p, name) if mod == "experiments" or mod.startswith("experiments.")]
    assert not bad, "\n".join(bad)


def _cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(g.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    g = graph()
    for name in list(g):  # a package's __init__ imported by its own modules is no cycle of theirs
        g[name] = {m for m in g[name] if not name.startswith(m + ".")}
    cycles = _cycles(g)
    assert not cycles, "import cycles (imports inside functions included):\n" + "\n".join(
        " <-> ".join(c) for c in cycles)


def test_the_checker_sees_a_cycle_and_an_upward_import():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []
    assert layer_of("services.sim.world") == ("services.sim", 1)
    assert layer_of("services.common.msgs.keys") == ("services.common", 0)
    assert layer_of("numpy") is None


@pytest.mark.parametrize("name", ["services.sim.service", "services.planner.dwa", "dashboard.app"])
def test_the_checker_reads_real_modules(name):
    mods = product_modules()
    assert name in mods and imports_of(mods[name], name)
