"""The layout's import rules, read from the source (AST), not from what happens to be imported:

* ``drivers`` never imports ``niuts_daemon``, ``safety`` or ``simroom`` (it is a library of its own);
* ``safety`` never imports ``drivers`` or ``niuts_daemon`` (pure; it declares the Protocols it needs);
* ``niuts_daemon.tracking`` and ``niuts_daemon.robot`` never import ``drivers``, ``safety`` or the service;
* nothing in ``niuts_daemon`` imports ``simroom`` but the CLI, and that lazily (inside a function);
* ``simroom`` never imports the daemon's cycle, stages, tracking or robot (its world is its own);
* no import cycles between modules, function-local imports included (they only hide a cycle).

An import inside a function counts as an import. The checker is tested on a small tree that
breaks each rule, so a rule that cannot fail would show.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.paths import REPO

PACKAGES = ("niuts_daemon", "drivers", "safety", "simroom")

#: (importer prefix, imported prefixes, why)
FORBIDDEN = (
    ("drivers", ("niuts_daemon", "safety", "simroom"), "the device library needs nothing of the daemon"),
    ("safety", ("drivers", "niuts_daemon"), "safety is pure: it declares the Protocols it needs"),
    ("niuts_daemon.tracking", ("drivers", "safety", "niuts_daemon.service"), "tracking is pure computation"),
    ("niuts_daemon.robot", ("drivers", "safety", "niuts_daemon.service"), "the robot models are pure computation"),
    (
        "simroom",
        ("niuts_daemon.cycle", "niuts_daemon.stages", "niuts_daemon.tracking", "niuts_daemon.robot"),
        "the room's world must not move with the daemon's code",
    ),
)

#: Known breaks, each in another engineer's area at the time of writing: listed so the rule
#: holds for everything else. An entry that no longer breaks the rule fails the test (the list
#: only shrinks).
KNOWN = {}


@dataclass(frozen=True)
class Import:
    """One import statement's target, as seen in a module."""

    importer: str
    target: str
    lazy: bool  # inside a function
    line: int


def _module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def scan(root: Path, packages: tuple[str, ...] = PACKAGES) -> tuple[set[str], list[Import]]:
    """Every module under ``root``'s packages, and every import in them."""
    files = {_module_name(root, p): p for pkg in packages for p in sorted((root / pkg).rglob("*.py"))}
    modules = set(files)
    found: list[Import] = []
    for name, path in files.items():
        tree = ast.parse(path.read_text(), str(path))
        is_pkg = path.name == "__init__.py"
        for node, lazy in _walk(tree, False):
            if isinstance(node, ast.Import):
                found += [Import(name, a.name, lazy, node.lineno) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: from the importing module's package
                    pkg = name.split(".") if is_pkg else name.split(".")[:-1]
                    pkg = pkg[: len(pkg) - (node.level - 1)]
                    base = ".".join([*pkg, base] if base else pkg)
                for a in node.names:
                    sub = f"{base}.{a.name}"
                    found.append(Import(name, sub if sub in modules else base, lazy, node.lineno))
    return modules, found


def _walk(node: ast.AST, lazy: bool):
    for child in ast.iter_child_nodes(node):
        inner = lazy or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
        if isinstance(child, (ast.Import, ast.ImportFrom)):
            yield child, lazy
        yield from _walk(child, inner)


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def rule_breaks(imports: list[Import]) -> list[str]:
    """Every import that breaks a rule, as 'importer:line imports target (why)'."""
    out = []
    for imp in imports:
        for importer, targets, why in FORBIDDEN:
            if _under(imp.importer, importer) and any(_under(imp.target, t) for t in targets):
                out.append(f"{imp.importer}:{imp.line} imports {imp.target} ({why})")
        if _under(imp.importer, "niuts_daemon") and _under(imp.target, "simroom"):
            if imp.importer != "niuts_daemon.cli" or not imp.lazy:
                out.append(
                    f"{imp.importer}:{imp.line} imports {imp.target} "
                    "(only the CLI may start the simulated room, and only inside a function)"
                )
    return out


def cycles(modules: set[str], imports: list[Import]) -> list[list[str]]:
    """The import cycles between modules (strongly connected components of more than one module)."""
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for imp in imports:
        if imp.target in modules and imp.target != imp.importer:
            graph[imp.importer].add(imp.target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's algorithm
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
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

    for m in sorted(graph):
        if m not in index:
            visit(m)
    return out


def test_the_import_rules_hold():
    _, imports = scan(REPO)
    breaks = [b for b in rule_breaks(imports) if not _known(b)]
    assert not breaks, "\n".join(breaks)


def test_known_breaks_are_still_breaks():
    _, imports = scan(REPO)
    seen = {(i.importer, i.target) for i in imports}
    gone = [k for k in KNOWN if k not in seen]
    assert not gone, f"no longer imported, take them off KNOWN: {gone}"


def test_no_import_cycles():
    modules, imports = scan(REPO)
    found = cycles(modules, imports)
    assert not found, "import cycles: " + "; ".join(" <-> ".join(c) for c in found)


def _known(line: str) -> bool:
    return any(line.startswith(f"{a}:") and f" imports {b} " in line for a, b in KNOWN)


# -- the checker can fail -----------------------------------------------------------------------
def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir(exist_ok=True)
        (tmp_path / pkg / "__init__.py").touch()
    return tmp_path


@pytest.mark.parametrize(
    "rel, text, expected",
    [
        ("drivers/x.py", "from niuts_daemon.config import Config\n", "drivers.x:1 imports niuts_daemon.config"),
        ("drivers/x.py", "def f():\n    import simroom.room\n", "drivers.x:2 imports simroom.room"),
        ("safety/w.py", "from drivers.power import tripline\n", "safety.w:1 imports drivers.power"),
        ("niuts_daemon/robot/k.py", "import niuts_daemon.service\n", "imports niuts_daemon.service"),
        ("niuts_daemon/tracking/t.py", "from ...drivers import base\n", "imports drivers"),
        ("niuts_daemon/cli.py", "from simroom import hwroom\n", "only the CLI may start the simulated room"),
        ("niuts_daemon/cycle.py", "def f():\n    import simroom\n", "niuts_daemon.cycle:2 imports simroom"),
        ("simroom/room.py", "from niuts_daemon.robot import kinematics\n", "simroom.room:1 imports niuts_daemon.robot"),
    ],
)
def test_each_rule_catches_a_break(tmp_path, rel, text, expected):
    _, imports = scan(_tree(tmp_path, {rel: text}))
    breaks = rule_breaks(imports)
    assert any(expected in b for b in breaks), breaks


def test_what_the_rules_allow_is_allowed(tmp_path):
    files = {
        "niuts_daemon/cli.py": "def sim():\n    from simroom.hwroom import run_args\n",
        "simroom/room.py": "from niuts_daemon.config import Config\nfrom drivers.roomlink import wire\n",
        "drivers/x.py": "from drivers import base\n",
    }
    _, imports = scan(_tree(tmp_path, files))
    assert rule_breaks(imports) == []


def test_a_cycle_hidden_in_a_function_is_found(tmp_path):
    files = {
        "niuts_daemon/robot/a.py": "from niuts_daemon.robot import b\n",
        "niuts_daemon/robot/b.py": "def f():\n    from niuts_daemon.robot.a import X\n",
        "niuts_daemon/robot/__init__.py": "",
    }
    modules, imports = scan(_tree(tmp_path, files))
    assert cycles(modules, imports) == [["niuts_daemon.robot.a", "niuts_daemon.robot.b"]]
