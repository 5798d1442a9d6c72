"""The package-level import graph of fdl (docs/architecture.md sec. 2): acyclic, downward, and
sim stands alone."""

import ast
from pathlib import Path

from fdl.methods import PACKAGES

ROOT = Path(__file__).resolve().parents[1]

# docs/architecture.md sec. 2, bottom up: a package may import its own layer's
# packages or lower ones
LAYERS = (
    ("fdl.conventions",),
    (
        "fdl.config",
        "fdl.methods",
        "fdl.experiments",
        "fdl.runs",
        "fdl.checkpoints",
        "fdl.provenance",
        "fdl.digests",
    ),
    ("fdl.models", "fdl.data"),
    ("fdl.interop",),  # datasets to and from other formats (LeRobot)
    ("fdl.targets",),
    ("fdl.stages", "fdl.training"),
    ("fdl.deploy",),
    tuple(
        f"fdl.methods.{name}" for name in PACKAGES
    ),  # each method's own package, reached below via the registry
    (
        "fdl.evaluate",
        "fdl.ablation_matrix",
        "fdl.studies",
        "fdl.paper",
        "fdl.sweeps",
        "fdl.analysis",
        "fdl.bench",
        "fdl.inspection",
    ),
    ("fdl.runtime",),
    ("fdl.cli", "fdl.commands"),
)


def _module(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """Every module a file imports (module level and inside functions; relative
    imports resolved)."""
    module, found = _module(path), set()
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
            found.add(base)
            found |= {f"{base}.{alias.name}" for alias in node.names}  # `from fdl import runs`
    return found


def _package(name: str) -> str:
    """The package of a dotted module name: its first two components, three for a
    method's package."""
    parts = name.split(".")
    return ".".join(
        parts[:3]
        if parts[:2] == ["fdl", "methods"] and parts[2:3] and parts[2] in PACKAGES
        else parts[:2]
    )


def package_graph() -> dict[str, set[str]]:
    """{package: packages it imports} over fdl/, a package being the first two dotted components."""
    graph: dict[str, set[str]] = {}
    for path in sorted((ROOT / "fdl").rglob("*.py")):
        if path.parent == ROOT / "fdl" and path.name == "__init__.py":
            continue  # the root package holds only its docstring
        source = _package(_module(path))
        targets = {_package(n) for n in _imports(path) if n.startswith("fdl.")}
        graph.setdefault(source, set()).update(targets - {source})
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the graph (as a path that returns to its start), or None."""
    state: dict[str, str] = {}

    def visit(node, path):
        state[node] = "open"
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt, path + [nxt])):
                return found
        state[node] = "done"
        return None

    for start in sorted(graph):
        if start not in state and (found := visit(start, [start])):
            return found
    return None


def test_the_package_graph_of_fdl_is_acyclic():
    cycle = _cycle(package_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_cycle_finder_finds_cycles():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_dependencies_run_down_the_layers():
    layer = {package: i for i, packages in enumerate(LAYERS) for package in packages}
    graph = package_graph()
    assert set(graph) <= set(layer), (
        f"packages missing from the layer table: {sorted(set(graph) - set(layer))}"
    )
    upward = [f"{a} -> {b}" for a, targets in graph.items() for b in targets if layer[b] > layer[a]]
    assert not upward, f"imports against the layers: {upward}"


def test_only_the_command_line_imports_the_runtime():
    importers = sorted(a for a, targets in package_graph().items() if "fdl.runtime" in targets)
    assert importers == ["fdl.commands"], importers


def test_nothing_outside_a_method_package_imports_inside_it():
    inside = [
        f"{path.relative_to(ROOT)}: {name}"
        for path in sorted((ROOT / "fdl").rglob("*.py"))
        for name in _imports(path)
        for pkg in PACKAGES
        if name.startswith(f"fdl.methods.{pkg}.")
        and (ROOT / "fdl" / "methods" / pkg) not in path.parents
    ]
    assert not inside, (
        f"import a method package's face (fdl.methods.<name>), not its modules: {inside}"
    )


def test_every_method_package_is_registered_and_every_registered_one_exists():
    folders = {p.parent.name for p in (ROOT / "fdl" / "methods").glob("*/__init__.py")}
    assert folders == set(PACKAGES)


def test_sim_imports_nothing_of_fdl():
    offending = [
        f"{path.relative_to(ROOT)}: {name}"
        for path in sorted((ROOT / "sim").rglob("*.py"))
        for name in _imports(path)
        if name == "fdl" or name.startswith("fdl.")
    ]
    assert not offending, offending


def describe(graph: dict[str, set[str]]) -> str:
    """The package graph layer by layer, top first: each package and what it imports."""
    layer = {package: i for i, packages in enumerate(LAYERS) for package in packages}
    lines = []
    for i in reversed(range(len(LAYERS))):
        lines.append(f"layer {i}")
        for package in LAYERS[i]:
            targets = sorted(graph.get(package, ()), key=lambda b: (-layer.get(b, -1), b))
            lines.append(f"  {package} -> {', '.join(targets) or '(nothing of fdl)'}")
    return "\n".join(lines)


def test_the_graph_description_names_every_package_once():
    text = describe(package_graph())
    assert all(text.count(f"  {package} ->") == 1 for packages in LAYERS for package in packages)


def test_module_docstrings_state_usage_and_contract_in_at_most_30_lines():
    long = {
        str(path.relative_to(ROOT)): n
        for path in sorted((ROOT / "fdl").rglob("*.py"))
        if (doc := ast.get_docstring(ast.parse(path.read_text()), clean=False))
        and (n := doc.count("\n") + 1) > 30
    }
    assert not long, f"move the reasoning to docs/: {long}"


if __name__ == "__main__":  # make graph
    print(describe(package_graph()))
