"""The package's stages import one way: a stage may use the stages below it, never one above, and no two
files import each other (directly or round a loop), lazy imports inside functions included.

Below-to-above, the order the data flows (README, "Layout"): a reader finds where a tensor is made by
going down the list, and a change to a lower stage cannot be broken by a higher one's internals.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "any2policy"
# stage folders, lowest first; the top-level modules (cli.py, demo.py) sit above them all
LAYERS = ("common", "presets", "data", "encoders", "envs", "policy", "objectives", "train", "rl", "eval")
TOP = len(LAYERS)


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path, modules: set[str]) -> set[str]:
    """Every any2policy module `path` imports, anywhere in the file (top level or inside a function)."""
    here = module_name(path)
    package = here if path.name == "__init__.py" else here.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([node.module] if node.module else []))
            # `from pkg import sub` imports the submodule sub where there is one
            found |= {f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names}
    return {m for m in found if m in modules and m != here}


def layer(module: str) -> int:
    parts = module.split(".")
    return LAYERS.index(parts[1]) if len(parts) > 2 or (len(parts) == 2 and parts[1] in LAYERS) else TOP


def graph() -> dict[str, set[str]]:
    files = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    return {m: imports_of(p, set(files)) for m, p in files.items()}


def test_every_stage_folder_is_in_the_layer_list():
    folders = {p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert folders == set(LAYERS)


def test_no_stage_imports_a_stage_above_it():
    upward = sorted(f"{a} -> {b}" for a, bs in graph().items() for b in bs if layer(b) > layer(a))
    assert upward == []


def test_no_import_cycle_across_files():
    g = graph()
    state: dict[str, int] = {}  # 1 = on the current path, 2 = finished
    cycles = []

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for n in sorted(g[m]):
            if state.get(n) == 1:
                cycles.append(" -> ".join(path[path.index(n):] + [n]))
            elif n not in state:
                visit(n, path + [n])
        state[m] = 2

    for m in sorted(g):
        if m not in state:
            visit(m, [m])
    assert cycles == []


def test_the_checks_see_an_upward_import_and_a_cycle(tmp_path, monkeypatch):
    """The walker is not vacuous: a toy package with policy -> train and a <-> b is caught by both checks."""
    pkg = tmp_path / "any2policy"
    for folder, body in {"policy": "from any2policy.train.config import X\n", "train": "",
                         "common": "", "data": "from any2policy.data import b\n"}.items():
        (pkg / folder).mkdir(parents=True)
        (pkg / folder / "__init__.py").write_text("")
        (pkg / folder / ("a.py" if folder in ("policy", "data") else "config.py")).write_text(body)
    (pkg / "data" / "b.py").write_text("from . import a\n")
    (pkg / "__init__.py").write_text("")
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", pkg)
    g = graph()
    assert "any2policy.train.config" in g["any2policy.policy.a"]
    assert layer("any2policy.train.config") > layer("any2policy.policy.a")
    assert g["any2policy.data.a"] == {"any2policy.data.b"} and g["any2policy.data.b"] == {"any2policy.data.a"}
