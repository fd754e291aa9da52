"""Which way imports go (docs/architecture.md), read from the source of every module: a new
import across a boundary fails here, not in a review."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
OURS = ("protocol", "storage", "server", "clients", "tests", "bench")

# What each folder may import of ours, besides itself.
ALLOWED = {
    "protocol": (),
    "storage": ("protocol",),
    "server": ("protocol", "storage"),
    "clients": ("protocol",),
    "bench": ("protocol", "storage", "server", "clients"),  # the installed package only
}
# The tools that compose the packages, each named in docs/architecture.md ("The tool belt").
COMPOSERS = {
    "server.cli": ("clients",),  # the command line assembles every package's commands
    "clients.simulator.demo": ("server.process", "storage"),  # a server, the simulator, a model
}


def _modules() -> list[tuple[str, Path]]:
    found = []
    for top in ALLOWED:
        for path in sorted((ROOT / top).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            found.append((".".join(p for p in parts if p != "__init__"), path))
    return found


def _imports(path: Path) -> list[str]:
    names = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.append(node.module)
    return names


def _within(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


@pytest.mark.parametrize("module,path", _modules(), ids=lambda v: v if isinstance(v, str) else "")
def test_each_module_imports_only_what_its_folder_may(module, path):
    top = module.split(".")[0]
    allowed = (top, *ALLOWED[top], *COMPOSERS.get(module, ()))
    crossing = [
        name for name in _imports(path) if _within(name, OURS) and not _within(name, allowed)
    ]
    assert crossing == [], f"{module} imports {crossing}; docs/architecture.md says which way"


def test_the_server_process_handle_imports_nothing_of_the_server_but_its_errors():
    names = _imports(ROOT / "server" / "process.py")
    assert [n for n in names if _within(n, OURS)] == ["server.errors"]


@pytest.mark.parametrize("path", sorted((ROOT / "bench").glob("*.py")), ids=lambda p: p.name)
def test_a_benchmark_runs_as_a_script_on_the_installed_package(path):
    """`python bench/x.py` puts bench/ first on the path, not the checkout: a benchmark that
    imports another one, or edits sys.path to do so, works only from where it was written."""
    names = _imports(path)
    assert not [n for n in names if _within(n, ("bench",))]
    tree = ast.parse(path.read_text())
    touches_path = [
        node.lineno
        for node in ast.walk(tree)
        if isinstance(node, ast.Attribute)
        and node.attr == "path"
        and isinstance(node.value, ast.Name)
        and node.value.id == "sys"
    ]
    assert touches_path == [], f"{path.name} uses sys.path at lines {touches_path}"


def test_conftest_holds_only_fixtures_and_the_helpers_live_in_named_modules():
    tree = ast.parse((ROOT / "tests" / "conftest.py").read_text())
    defined = [n for n in tree.body if isinstance(n, ast.FunctionDef | ast.ClassDef | ast.Assign)]
    not_fixtures = [
        getattr(n, "name", None) or ast.unparse(n)
        for n in defined
        if not (
            isinstance(n, ast.FunctionDef)
            and any("fixture" in ast.unparse(d) for d in n.decorator_list)
        )
    ]
    assert not_fixtures == []
    for path in sorted((ROOT / "tests").rglob("*.py")):
        assert "tests.conftest" not in _imports(path), f"{path.name}: import from a named module"
