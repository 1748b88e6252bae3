"""The architecture as a test: every import of the project's packages points down the layers
below, and no module imports itself back through others (imports inside functions count;
those under ``if TYPE_CHECKING:`` do not run and do not count)."""

from __future__ import annotations

import ast
import functools
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("protocol", "agent", "coordinator", "experiments", "bench")

#: Lowest first. A module may import its own layer and those below it, nothing above.
LAYERS: list[tuple[str, ...]] = [
    ("agent", "coordinator"),  # their __init__ modules import nothing
    ("protocol",),
    ("agent.kernels",),
    ("agent.lie",),
    ("agent.gbp",),
    ("agent.measurements",),
    ("agent.factors",),
    ("agent.window",),
    ("agent.robot",),
    (
        "agent.exchange",
        "agent.transport",
        "agent.journal",
        "agent.jsonlog",
        "agent.envsettings",
        "agent.session",
        "agent.credentials",
        "agent.certificates",
        "agent.atomic",
        "agent.warmup",
        "agent.view",
        "agent.siblings",
    ),
    ("agent.node",),
    ("agent.forkserver", "agent.preload"),
    ("coordinator.world",),
    ("coordinator.runs",),
    ("coordinator.outputs",),
    ("coordinator.baselines",),
    ("coordinator.runtime",),
    ("coordinator.deploy",),
    ("coordinator.cli",),
    ("experiments", "bench"),
]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def layer_of(module: str) -> int:
    best, depth = None, -1
    for i, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and p.count(".") > depth:
                best, depth = i, p.count(".")
    assert best is not None, f"{module}: in no layer of tests/test_layers.py"
    return best


def _runtime_nodes(tree: ast.AST):  # noqa: ANN202
    """Every node but the bodies of ``if TYPE_CHECKING:`` blocks."""
    stack = [tree]
    while stack:
        node = stack.pop()
        yield node
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and ast.unparse(child.test).endswith("TYPE_CHECKING"):
                stack.extend(child.orelse)
                continue
            stack.append(child)


def imports(path: Path, modules: set[str]) -> set[str]:
    """The project's modules ``path`` imports (``from a.b import c`` counts as ``a.b.c`` if
    that is a module, else ``a.b``)."""
    out: set[str] = set()
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in _runtime_nodes(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [f"{node.module}.{a.name}" for a in node.names] + [node.module]
        for n in names:
            while n and n not in modules:
                n = n.rpartition(".")[0]
            if n:
                out.add(n)
    return out


@functools.cache
def graph() -> dict[str, set[str]]:
    files = {
        module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py") if p.is_file()
    }
    mods = set(files)
    return {m: imports(p, mods) - {m} for m, p in files.items()}


def _without_parents(m: str, deps: set[str]) -> set[str]:
    """A package's ``__init__`` runs before its modules: importing ``a.b.c`` imports ``a``
    and ``a.b``, which is not a dependency of ``a.b.c`` on them."""
    return {d for d in deps if not m.startswith(d + ".")}


def test_every_import_points_down_the_layers():
    bad = []
    for m, deps in sorted(graph().items()):
        for d in sorted(_without_parents(m, deps)):
            if layer_of(d) > layer_of(m):
                bad.append(f"{m} imports {d} (a higher layer)")
    assert not bad, "\n".join(bad)


def test_no_import_cycle():
    g = {m: _without_parents(m, d) for m, d in graph().items()}
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    cycles = []

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for d in sorted(g.get(m, ())):
            if state.get(d) == 1:
                cycles.append(" -> ".join([*path[path.index(d) :], d]))
            elif d not in state:
                visit(d, [*path, d])
        state[m] = 2

    for m in sorted(g):
        if m not in state:
            visit(m, [m])
    assert not cycles, "\n".join(cycles)


def test_the_layer_table_knows_every_module():
    for m in graph():
        layer_of(m)
