"""The library's one-way dependency: ``sandwich_rl`` plays any TorchRL env and knows no task."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_the_library_imports_no_benchmark_module():
    code = (
        "import importlib, pkgutil, sys, sandwich_rl\n"
        "for m in pkgutil.iter_modules(sandwich_rl.__path__):\n"
        "    importlib.import_module('sandwich_rl.' + m.name)\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('envs', 'recipes', 'scripts', 'benchmarks')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def _imports(path: Path, package: str) -> set[str]:
    """The modules of ``package`` that ``path`` imports, at any depth (function-level imports too)."""
    import ast

    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        found |= {n.split(".")[1] for n in names if n.startswith(package + ".")}
    return found


def test_the_library_modules_import_each_other_without_a_cycle():
    package = ROOT / "sandwich_rl"
    graph = {p.stem: _imports(p, "sandwich_rl") for p in package.glob("*.py") if p.stem != "__init__"}
    graph = {m: {d for d in deps if d in graph and d != m} for m, deps in graph.items()}
    done, path = set(), []

    def visit(module):
        if module in path:
            raise AssertionError(f"import cycle: {' -> '.join(path[path.index(module):] + [module])}")
        if module not in done:
            path.append(module)
            for dep in sorted(graph[module]):
                visit(dep)
            path.pop()
            done.add(module)

    for module in sorted(graph):
        visit(module)


def test_nothing_imports_a_recipe():
    """Recipes are entry points: run as ``python recipes/<name>.py``, never imported, so editing one
    cannot break a script or a library module that nothing shows depends on it."""
    import ast

    recipes = {p.stem for p in (ROOT / "recipes").glob("*.py")} | {"recipes"}
    found = []
    for folder in ("sandwich_rl", "envs", "recipes", "scripts", "benchmarks", "tests"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
                if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                found += [f"{path.relative_to(ROOT)}: {n}" for n in names if n.split(".")[0] in recipes]
    assert not found, found


def test_every_script_is_listed_and_imports_no_other_folder():
    """``docs/scripts.md`` lists every script with its command; a script imports scripts of its own folder only."""
    import ast

    index = (ROOT / "docs" / "scripts.md").read_text()
    folders = sorted(p.parent.name for p in (ROOT / "scripts").glob("*/__init__.py"))
    assert folders == ["diagnostics", "maintenance", "tools"]
    assert not [p.name for p in (ROOT / "scripts").glob("*.py") if p.name != "__init__.py"], "a script outside the folders"
    for folder in folders:
        for path in sorted((ROOT / "scripts" / folder).glob("[!_]*.py")):
            assert f"python -m scripts.{folder}.{path.stem}" in index, f"docs/scripts.md does not list {path}"
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("scripts."):
                    assert node.module.startswith(f"scripts.{folder}."), f"{path} imports {node.module}"
