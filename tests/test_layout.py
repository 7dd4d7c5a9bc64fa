"""The layout shows the flow: packages import downwards only, no private names across modules
(imported or used as attributes), no import cycles (imports inside functions included), each
package importable on its own, and every command answers --help."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import click
import pytest
from conftest import ROOT

PACKAGES = ("geotiles", "localize", "catalog")  # each may import only those before it


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            parts = p.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return out


def imports(name: str, path: Path, top_level_only: bool = False) -> list[tuple[str, list[str]]]:
    """(module, names) of every import in a module, relative ones resolved."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    found = []
    for node in nodes:
        if isinstance(node, ast.Import):
            found += [(a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - node.level + 1]
                base = ".".join(anchor + ([node.module] if node.module else []))
            found.append((base, [a.name for a in node.names]))
    return found


def test_packages_import_downwards_only():
    for name, path in modules().items():
        mine = PACKAGES.index(name.split(".")[0])
        for mod, _ in imports(name, path):
            top = mod.split(".")[0]
            if top in PACKAGES:
                assert PACKAGES.index(top) <= mine, f"{name} imports {mod}"


def test_no_private_helpers_across_modules():
    for name, path in modules().items():
        for mod, names in imports(name, path):
            if mod.split(".")[0] in PACKAGES and mod != name:
                private = [n for n in names + mod.split(".") if n.startswith("_") and not n.startswith("__")]
                assert not private, f"{name} imports {private} from {mod}"


def private_names(path: Path) -> tuple[set[str], list[tuple[int, str]]]:
    """The private names a module defines (functions, classes, assigned names and attributes) and
    the private attributes it reads of anything but ``self`` and ``cls``: [(line, name)]."""
    defined, used = set(), []
    for n in ast.walk(ast.parse(path.read_text())):
        if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            defined.add(n.name)
        elif isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store):
            defined.add(n.id)
        elif isinstance(n, ast.Attribute):
            if isinstance(n.ctx, ast.Store):
                defined.add(n.attr)
            elif not (isinstance(n.value, ast.Name) and n.value.id in ("self", "cls")):
                used.append((n.lineno, n.attr))
    private = {d for d in defined if d.startswith("_") and not d.startswith("__")}
    return private, [(line, a) for line, a in used if a.startswith("_") and not a.startswith("__")]


def test_no_module_reads_another_modules_private_names():
    """``obj._name`` where only another module of ours defines ``_name`` (e.g. a dataset's private index)."""
    defined, reads = {}, []
    for name, path in modules().items():
        mine, used = private_names(path)
        defined[name] = mine
        reads += [(name, line, a) for line, a in used]
    for name, line, attr in reads:
        others = [m for m, d in defined.items() if m != name and attr in d]
        assert not others or attr in defined[name], f"{name}:{line} reads {attr} of {others[0]}"


def test_no_import_cycles():
    mods = modules()
    graph = {}
    for name, path in mods.items():
        deps = set()
        for mod, names in imports(name, path):
            for cand in [mod] + [f"{mod}.{n}" for n in names]:
                if cand in mods and cand != name:
                    deps.add(cand)
        graph[name] = deps
    seen, stack = {}, []

    def visit(n):
        seen[n] = "open"
        stack.append(n)
        for d in graph[n]:
            if seen.get(d) == "open":
                pytest.fail("import cycle: " + " -> ".join(stack[stack.index(d):] + [d]))
            if d not in seen:
                visit(d)
        stack.pop()
        seen[n] = "done"

    for n in graph:
        if n not in seen:
            visit(n)


@pytest.mark.parametrize("package, absent", [("geotiles", ("localize", "catalog", "torch")),
                                              ("localize.registry", ("catalog", "torch")),
                                              ("catalog.cli", ("torch", "dask", "distributed")),
                                              ("catalog.build", ("torch", "dask", "distributed"))])
def test_packages_import_on_their_own(package, absent):
    code = f"import sys, {package}; print(sorted({{m.split('.')[0] for m in sys.modules}} & {set(absent)!r}))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out


def all_commands(group: click.Group, prefix=()):
    for name, cmd in sorted(group.commands.items()):
        if isinstance(cmd, click.Group):
            yield from all_commands(cmd, prefix + (name,))
        else:
            yield prefix + (name,), cmd


def test_every_command_answers_help_and_shares_its_options(run_dus):
    from catalog.cli import dus

    declared: dict[str, tuple] = {}
    for path, cmd in all_commands(dus):
        code, out, err = run_dus([*path, "--help"])
        assert code == 0 and "Usage: dus " + " ".join(path) in out, (path, err)
        assert "None]" not in out, f"dus {' '.join(path)} --help prints an empty range"
        for p in cmd.params:
            if not isinstance(p, click.Option):
                continue
            for opt in p.opts:
                if opt in ("--window", "--out-dir", "--backbone", "--weights", "--seed", "-c", "--catalog", "-o",
                           "--output", "--quiet", "--overwrite", "--top-k", "--store", "--model", "--size"):
                    choices = tuple(p.type.choices) if isinstance(p.type, click.Choice) else None
                    lo = getattr(p.type, "min", None)
                    sig = (p.type.name, choices, lo)
                    assert declared.setdefault(opt, sig) == sig, f"{opt} of dus {' '.join(path)} differs: {sig}"
    assert "--out" not in declared
