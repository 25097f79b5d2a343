"""The package layout: no import cycle between modules, phases below the layers that use them.

Every ``import`` statement of every module under ``stabcli/`` counts, wherever
it is: at the top, inside a function (a function-level import hides a cycle
from Python, not from the design) and under ``if TYPE_CHECKING:`` (the module's
signatures depend on the other one; mypy follows it; and an import moved
behind ``TYPE_CHECKING`` to break a cycle is the same hiding as a
function-level one). ``from pkg import name`` is an edge to ``pkg.name`` when
that is a module, else to ``pkg``. Importing ``a.b.c`` also runs ``a/__init__``
and ``a/b/__init__``; those implicit edges to parent packages are *not*
added, so a package ``__init__`` that re-exports its own submodules is not a
cycle (its explicit imports are edges like any other).
"""

from __future__ import annotations

import ast
import itertools
import sys
import textwrap
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import pytest

import stabcli

PACKAGE_DIR = Path(stabcli.__file__).resolve().parent

#: The phase packages (paper Fig. 8) ...
PHASES = ("stabcli.motion", "stabcli.intention", "stabcli.compensation", "stabcli.smoothers", "stabcli.io")
#: ... never import the layers that use them, directly or through another module.
USERS = ("stabcli.stabilizer", "stabcli.analysis", "stabcli.jobs", "stabcli.evaluate", "stabcli.cli")


@dataclass(frozen=True)
class Import:
    """One edge of the module graph, with where it comes from."""

    source: str
    target: str
    path: Path
    line: int
    where: str  # "top level", "in function", "under TYPE_CHECKING"

    def __str__(self) -> str:
        return f"{self.source} -> {self.target}  ({self.path.name}:{self.line}, {self.where})"


def module_names(root: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` file of the package at ``root``."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(tree: ast.AST) -> Iterable[tuple[ast.Import | ast.ImportFrom, str]]:
    """Every import node with its context, at any depth."""

    def visit(node: ast.AST, where: str) -> Iterable[tuple[ast.Import | ast.ImportFrom, str]]:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node, where
            return
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for stmt in node.body:
                yield from visit(stmt, "under TYPE_CHECKING")
            for stmt in node.orelse:
                yield from visit(stmt, where)
            return
        inner = "in function" if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)) else where
        for child in ast.iter_child_nodes(node):
            yield from visit(child, inner)

    yield from visit(tree, "top level")


def _known(name: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of ``name`` that is a module of the package."""
    parts = name.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in modules:
            return candidate
        parts.pop()
    return None


def import_graph(root: Path) -> tuple[dict[str, set[str]], list[Import]]:
    """The module graph of the package at ``root``: name -> imported names, and every edge."""
    modules = module_names(root)
    top = root.name
    graph: dict[str, set[str]] = {name: set() for name in modules}
    edges: list[Import] = []
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        package = name if is_package else name.rpartition(".")[0]
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node, where in _imports(tree):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                if node.level:
                    base_parts = package.split(".")
                    if node.level > 1:
                        base_parts = base_parts[: len(base_parts) - (node.level - 1)]
                    base = ".".join(base_parts + ([node.module] if node.module else []))
                else:
                    base = node.module or ""
                for alias in node.names:
                    sub = f"{base}.{alias.name}"
                    targets.append(sub if sub in modules else base)
            for target in dict.fromkeys(targets):  # one edge per statement and target
                if target != top and not target.startswith(top + "."):
                    continue
                resolved = _known(target, modules)
                if resolved is None or resolved == name:
                    continue
                graph[name].add(resolved)
                edges.append(Import(name, resolved, path, node.lineno, where))
    return graph, edges


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components with more than one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 10 * len(graph) + 100))
    try:
        for v in sorted(graph):
            if v not in index:
                visit(v)
    finally:
        sys.setrecursionlimit(limit)
    return out


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One shortest cycle per strongly connected component, as ``[a, b, ..., a]``."""
    cycles = []
    for comp in strongly_connected(graph):
        members = set(comp)
        start = comp[0]
        # Breadth-first search inside the component for the shortest way back to start.
        parent: dict[str, str] = {}
        frontier = [start]
        found = None
        while frontier and found is None:
            nxt = []
            for v in frontier:
                for w in sorted(graph[v] & members):
                    if w == start:
                        found = v
                        break
                    if w not in parent:
                        parent[w] = v
                        nxt.append(w)
                if found is not None:
                    break
            frontier = nxt
        assert found is not None
        path = [found]
        while path[-1] != start:
            path.append(parent[path[-1]])
        cycles.append([*reversed(path), start])
    return cycles


def describe_cycles(cycles: list[list[str]], edges: list[Import]) -> str:
    lines = []
    for cycle in cycles:
        lines.append("import cycle: " + " -> ".join(cycle))
        for a, b in itertools.pairwise(cycle):
            lines.extend(f"    {e}" for e in edges if e.source == a and e.target == b)
    return "\n".join(lines)


def _in(name: str, packages: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in packages)


def layering_violations(
    graph: dict[str, set[str]], edges: list[Import], lower: tuple[str, ...], upper: tuple[str, ...]
) -> list[str]:
    """Modules of ``lower`` that reach a module of ``upper``, with the import chain."""
    first_edge = {}
    for e in edges:
        first_edge.setdefault((e.source, e.target), e)
    out = []
    for start in sorted(m for m in graph if _in(m, lower)):
        parent: dict[str, str] = {start: start}
        frontier = [start]
        while frontier:
            nxt = []
            for v in frontier:
                for w in sorted(graph[v]):
                    if w in parent:
                        continue
                    parent[w] = v
                    if _in(w, upper):
                        chain = [w]
                        while chain[-1] != start:
                            chain.append(parent[chain[-1]])
                        chain.reverse()
                        steps = "; ".join(str(first_edge[(a, b)]) for a, b in itertools.pairwise(chain))
                        out.append(f"{start} reaches {w}: {steps}")
                    else:
                        nxt.append(w)
            frontier = nxt
    return out


# --- the real package ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def stabcli_graph() -> tuple[dict[str, set[str]], list[Import]]:
    return import_graph(PACKAGE_DIR)


def test_the_graph_sees_the_real_imports(stabcli_graph: tuple[dict[str, set[str]], list[Import]]) -> None:
    """Guard against a parser that finds nothing and so passes vacuously."""
    graph, edges = stabcli_graph
    assert len(graph) >= 25
    assert sum(len(v) for v in graph.values()) >= 40
    # Absolute top-level imports that must be present in any layout of this code.
    assert "stabcli.motion.estimation" in graph["stabcli.stabilizer"]
    assert "stabcli.errors" in graph["stabcli.config"]
    # A function-level import in the CLI.
    assert any(e.source.startswith("stabcli.cli.") and e.where == "in function" for e in edges)


def test_no_import_cycle(stabcli_graph: tuple[dict[str, set[str]], list[Import]]) -> None:
    graph, edges = stabcli_graph
    cycles = find_cycles(graph)
    assert not cycles, "\n" + describe_cycles(cycles, edges)


def test_phases_never_import_the_layers_that_use_them(
    stabcli_graph: tuple[dict[str, set[str]], list[Import]],
) -> None:
    graph, edges = stabcli_graph
    assert any(_in(m, PHASES) for m in graph)
    bad = layering_violations(graph, edges, PHASES, USERS)
    assert not bad, "\n" + "\n".join(bad)


# --- the checks themselves can fail ------------------------------------------------------------------------------


def _package(root: Path, files: dict[str, str]) -> Path:
    pkg = root / "fakepkg"
    for rel, text in files.items():
        path = pkg / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text), encoding="utf-8")
    return pkg


ACYCLIC = {
    "__init__.py": "from fakepkg.core import types\n",
    "core/__init__.py": "from fakepkg.core.types import Name\n",  # re-export: not a cycle
    "core/types.py": "import os\nimport numpy as np\nName = str\n",
    "phase/__init__.py": "",
    "phase/a.py": "from fakepkg.core.types import Name\nfrom fakepkg.core import types\n",
    "phase/b.py": "from . import a\nfrom .a import Name\nfrom ..core import types\n",
    "app.py": "import fakepkg.phase.b\n\ndef run():\n    from fakepkg.phase import a\n",
}


def test_acyclic_fake_package_passes(tmp_path: Path) -> None:
    graph, _ = import_graph(_package(tmp_path, ACYCLIC))
    assert graph["fakepkg.phase.b"] == {"fakepkg.phase.a", "fakepkg.core.types"}
    assert graph["fakepkg.phase.a"] == {"fakepkg.core.types"}
    assert graph["fakepkg.app"] == {"fakepkg.phase.b", "fakepkg.phase.a"}
    assert graph["fakepkg"] == {"fakepkg.core.types"}
    assert graph["fakepkg.core"] == {"fakepkg.core.types"}
    assert find_cycles(graph) == []
    assert layering_violations(graph, [], ("fakepkg.phase",), ("fakepkg.app",)) == []


@pytest.mark.parametrize(
    ("a_text", "b_text", "where"),
    [
        ("import fakepkg.b\n", "import fakepkg.a\n", "a.py:1, top level"),
        ("from fakepkg import b\n", "from fakepkg.a import thing\n", "a.py:1, top level"),
        ("from . import b\n", "from .a import thing\n", "a.py:1, top level"),
        ("def f():\n    from fakepkg.b import g\n", "import fakepkg.a\n", "a.py:2, in function"),
        ("try:\n    import fakepkg.b\nexcept ImportError:\n    pass\n", "import fakepkg.a\n", "a.py:2, top level"),
        (
            "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from fakepkg.b import B\n",
            "from fakepkg import a\n",
            "a.py:3, under TYPE_CHECKING",
        ),
        (
            "import typing\nif typing.TYPE_CHECKING:\n    pass\nelse:\n    import fakepkg.b as bb\n",
            "class C:\n    def m(self):\n        from fakepkg import a\n",
            "a.py:5, top level",
        ),
    ],
)
def test_a_cycle_is_found_and_printed(tmp_path: Path, a_text: str, b_text: str, where: str) -> None:
    pkg = _package(tmp_path, {"__init__.py": "", "a.py": a_text, "b.py": b_text, "c.py": "from fakepkg import a\n"})
    graph, edges = import_graph(pkg)
    cycles = find_cycles(graph)
    assert cycles == [["fakepkg.a", "fakepkg.b", "fakepkg.a"]]
    text = describe_cycles(cycles, edges)
    assert "fakepkg.a -> fakepkg.b -> fakepkg.a" in text
    assert where in text


def test_a_longer_cycle_through_a_subpackage(tmp_path: Path) -> None:
    pkg = _package(
        tmp_path,
        {
            "__init__.py": "",
            "x/__init__.py": "",
            "x/one.py": "from ..y import two\n",
            "y/__init__.py": "",
            "y/two.py": "from fakepkg.z import three\n",
            "z.py": "if True:\n    from fakepkg.x.one import f\n",
        },
    )
    graph, _ = import_graph(pkg)
    cycles = find_cycles(graph)
    assert len(cycles) == 1 and set(cycles[0]) == {"fakepkg.x.one", "fakepkg.y.two", "fakepkg.z"}
    assert len(cycles[0]) == 4 and cycles[0][0] == cycles[0][-1]


def test_a_layering_violation_is_found_directly_and_through_another_module(tmp_path: Path) -> None:
    pkg = _package(
        tmp_path,
        {
            "__init__.py": "",
            "jobs.py": "",
            "core.py": "def f():\n    from fakepkg import jobs\n",
            "phase/__init__.py": "",
            "phase/direct.py": "from fakepkg.jobs import run\n",
            "phase/indirect.py": "import fakepkg.core\n",
            "phase/clean.py": "import os\n",
        },
    )
    graph, edges = import_graph(pkg)
    bad = layering_violations(graph, edges, ("fakepkg.phase",), ("fakepkg.jobs",))
    assert len(bad) == 2
    assert bad[0].startswith("fakepkg.phase.direct reaches fakepkg.jobs: fakepkg.phase.direct -> fakepkg.jobs")
    assert bad[1].startswith("fakepkg.phase.indirect reaches fakepkg.jobs: fakepkg.phase.indirect -> fakepkg.core")
    assert "core.py:2, in function" in bad[1]


# --- the layers, bottom to top ----------------------------------------------------------------------------------

#: The base layer: the nouns every layer uses (config, errors, types, geometry) ...
BASE = ("stabcli.config", "stabcli.errors", "stabcli.types", "stabcli.geometry")
#: ... and the layers above it, in order: a module imports only its own layer and those below.
LAYERS: tuple[tuple[str, ...], ...] = (
    BASE,
    PHASES,
    ("stabcli.stabilizer",),
    ("stabcli.analysis",),
    ("stabcli.jobs",),
    ("stabcli.evaluate", "stabcli.synth"),
    ("stabcli.cli", "stabcli.__main__"),
)


def layer_of(module: str) -> int | None:
    for i, layer in enumerate(LAYERS):
        if _in(module, layer):
            return i
    return None


def upward_arrows(edges: list[Import]) -> list[str]:
    """Edges from a module to a module of a higher layer."""
    out = []
    for e in edges:
        a, b = layer_of(e.source), layer_of(e.target)
        if a is not None and b is not None and b > a:
            out.append(str(e))
    return out


def test_every_module_has_a_layer(stabcli_graph: tuple[dict[str, set[str]], list[Import]]) -> None:
    graph, _ = stabcli_graph
    assert [m for m in graph if m != "stabcli" and layer_of(m) is None] == []


def test_the_base_layer_imports_only_the_base_layer(stabcli_graph: tuple[dict[str, set[str]], list[Import]]) -> None:
    _, edges = stabcli_graph
    bad = [str(e) for e in edges if _in(e.source, BASE) and not _in(e.target, BASE)]
    assert not bad, "\n" + "\n".join(bad)


def test_no_upward_arrow(stabcli_graph: tuple[dict[str, set[str]], list[Import]]) -> None:
    _, edges = stabcli_graph
    bad = upward_arrows(edges)
    assert not bad, "\n" + "\n".join(bad)


def test_an_upward_arrow_is_found(tmp_path: Path) -> None:
    pkg = _package(tmp_path, {"__init__.py": "", "types.py": "from fakepkg import jobs\n", "jobs.py": ""})
    _, edges = import_graph(pkg)
    renamed = [Import(e.source.replace("fakepkg", "stabcli"), e.target.replace("fakepkg", "stabcli"), e.path, e.line,
                      e.where) for e in edges]
    assert upward_arrows(renamed) == ["stabcli.types -> stabcli.jobs  (types.py:1, top level)"]


# --- only io/ opens files for writing ---------------------------------------------------------------------------

#: Calls that write a file whatever their arguments.
WRITING_CALLS = {"write_text", "write_bytes", "savefig", "imwrite", "replace", "rename", "copyfile", "copy",
                 "copy2", "move", "save", "savez", "savez_compressed", "dump"}
#: Receivers of ``replace``/``rename``/``copy``/``dump``/``save`` that make them file writes.
WRITING_RECEIVERS = {"os": {"replace", "rename", "open"}, "shutil": {"copyfile", "copy", "copy2", "move"},
                     "np": {"save", "savez", "savez_compressed"}, "numpy": {"save", "savez", "savez_compressed"},
                     "json": {"dump"}, "pickle": {"dump"}, "cv2": {"imwrite"}}


def _mode_writes(node: ast.Call, position: int) -> bool:
    mode: ast.expr | None = node.args[position] if len(node.args) > position else None
    for kw in node.keywords:
        if kw.arg == "mode":
            mode = kw.value
    return isinstance(mode, ast.Constant) and isinstance(mode.value, str) and any(c in mode.value for c in "wax+")


def file_writes(tree: ast.AST) -> list[tuple[int, str]]:
    """``(line, what)`` of every call in ``tree`` that opens or replaces a file for writing."""
    out = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        if isinstance(f, ast.Name) and f.id == "open" and _mode_writes(node, 1):
            out.append((node.lineno, "open(..., write mode)"))
        elif isinstance(f, ast.Attribute):
            receiver = f.value.id if isinstance(f.value, ast.Name) else None
            if f.attr == "open" and receiver not in WRITING_RECEIVERS and receiver != "av" and _mode_writes(node, 0):
                out.append((node.lineno, ".open(write mode)"))
            elif f.attr == "open" and receiver == "av" and _mode_writes(node, 1):
                out.append((node.lineno, "av.open(..., write mode)"))
            elif receiver in WRITING_RECEIVERS and f.attr in WRITING_RECEIVERS[receiver]:
                out.append((node.lineno, f"{receiver}.{f.attr}"))
            elif receiver not in WRITING_RECEIVERS and f.attr in ("write_text", "write_bytes", "savefig"):
                out.append((node.lineno, f".{f.attr}"))
    return sorted(out)


def test_only_io_opens_files_for_writing() -> None:
    bad = []
    for name, path in module_names(PACKAGE_DIR).items():
        if _in(name, ("stabcli.io",)):
            continue
        for line, what in file_writes(ast.parse(path.read_text(encoding="utf-8"))):
            bad.append(f"{name}:{line}: {what}")
    assert not bad, "\n" + "\n".join(bad)


@pytest.mark.parametrize("code", [
    "open(p, 'w')", "open(p, mode='ab')", "p.open('w', encoding='utf-8')", "p.write_text('x')", "p.write_bytes(b'')",
    "fig.savefig(p)", "os.replace(a, b)", "os.rename(a, b)", "shutil.copy(a, b)", "np.save(p, a)",
    "json.dump(d, fh)", "cv2.imwrite(p, img)", "av.open(p, 'w')", "os.open(p, os.O_WRONLY)",
])
def test_a_file_write_is_found(code: str) -> None:
    assert len(file_writes(ast.parse(code))) == 1


@pytest.mark.parametrize("code", ["open(p)", "p.open()", "p.open('rb')", "av.open(p)", "p.read_text()", "s.replace('a', 'b')"])
def test_a_read_is_not_a_write(code: str) -> None:
    assert file_writes(ast.parse(code)) == []


# --- methods know themselves ------------------------------------------------------------------------------------


def method_literals(tree: ast.AST, names: set[str]) -> list[tuple[int, str]]:
    """``(line, name)`` of every string constant that is exactly a method name."""
    return sorted((n.lineno, n.value) for n in ast.walk(tree)
                  if isinstance(n, ast.Constant) and isinstance(n.value, str) and n.value in names)


def test_no_method_name_is_compared_outside_the_registry() -> None:
    """A method's name is a literal only in ``smoothers/registry.py``; everything else asks its ``MethodSpec``.
    ``none`` is left out: it is also the word for "no command" and "no model" in ``--map`` and the summary."""
    from stabcli.smoothers.registry import METHODS

    names = {m.name for m in METHODS} - {"none"}
    bad = []
    for name, path in module_names(PACKAGE_DIR).items():
        if name == "stabcli.smoothers.registry":
            continue
        bad += [f"{name}:{line}: {value!r}" for line, value in method_literals(ast.parse(path.read_text()), names)]
    assert not bad, "\n" + "\n".join(bad)


def test_a_method_literal_is_found() -> None:
    code = 'if method == "kalman-control":\n    pass\nhelp = "kalman-control with commands"\n'
    assert method_literals(ast.parse(code), {"kalman-control"}) == [(1, "kalman-control")]


# --- sizes --------------------------------------------------------------------------------------------------------

#: A module longer than this holds more than one concept: split it.
MAX_MODULE_LINES = 700


def test_no_module_outgrows_one_concept() -> None:
    long = {name: n for name, path in module_names(PACKAGE_DIR).items()
            if (n := len(path.read_text(encoding="utf-8").splitlines())) > MAX_MODULE_LINES}
    assert not long, long


def test_the_stabilize_command_takes_its_options_in_bundles() -> None:
    """Options arrive as one config per bundle, not one parameter each (at most 15)."""
    import inspect

    from stabcli.cli.stabilize import stabilize

    assert stabilize.callback is not None
    parameters = inspect.signature(inspect.unwrap(stabilize.callback)).parameters
    assert len(parameters) <= 15, list(parameters)
    assert len(stabilize.params) > 30  # the options themselves are all still there
