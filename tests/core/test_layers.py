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
