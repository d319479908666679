"""The house plan, enforced: which room may import which (lazy imports inside functions included).

    core     <- models, runtime, service, export, bench, tadp (cli)   the torch-free base: numpy only
    runtime  <- service, export, bench, tadp                           onnxruntime, no torch
    models   <- export, bench, tadp                                    torch
    service  <- bench (by subprocess), tadp
    export   <- bench, tadp

A violation names the file, the line and the rule it breaks."""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ROOMS = {"core": "tadp.core", "models": "tadp.models", "export": "tadp.export", "runtime": "tadp.runtime",
         "service": "tadp.service", "bench": "tadp.bench", "tadp": "tadp"}
TORCH = ("torch", "torchvision", "spconv")
FORBIDDEN = {
    "core": TORCH + ("onnxruntime", "fastapi", "tadp.models", "tadp.export", "tadp.runtime", "tadp.service",
                     "tadp.bench"),
    "runtime": TORCH + ("fastapi", "tadp.models", "tadp.export", "tadp.service", "tadp.bench"),
    "service": TORCH + ("tadp.models", "tadp.export", "tadp.bench"),
    "models": ("tadp.export", "tadp.service", "tadp.runtime", "tadp.bench"),
    "export": ("tadp.service", "tadp.bench"),
}


@dataclass(frozen=True)
class Violation:
    path: str
    line: int
    module: str
    rule: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: imports {self.module} ({self.rule})"


def _package_of(path: Path, root: Path) -> list[str]:
    """The package a file's relative imports start from: its folder, under the room's installed name."""
    relative = path.relative_to(root)
    return ".".join([ROOMS[relative.parts[0]], *relative.parts[1:-1]]).split(".")


def _imports(path: Path, root: Path):
    """(line, absolute module name) of every import in the file, at any depth."""
    package = _package_of(path, root)
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            yield node.lineno, module
            for alias in node.names:  # `from tadp import models` imports tadp.models
                yield node.lineno, f"{module}.{alias.name}"


def violations(root: Path) -> list[Violation]:
    found = []
    for room, forbidden in FORBIDDEN.items():
        for path in sorted((root / room).rglob("*.py")):
            for line, module in _imports(path, root):
                for prefix in forbidden:
                    if module == prefix or module.startswith(prefix + "."):
                        found.append(Violation(str(path.relative_to(root)), line, module,
                                               f"{room}/ must not import {prefix}"))
    return found


def test_the_rooms_import_only_what_the_plan_allows():
    found = violations(ROOT)
    assert not found, "layering violations:\n" + "\n".join(map(str, found))


def test_every_room_is_checked():
    rooms = {p.name for p in ROOT.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert rooms == set(ROOMS), f"a package folder with no rule: {rooms ^ set(ROOMS)}"
    # Files are found: an empty scan would pass the first test for the wrong reason.
    assert sum(1 for room in FORBIDDEN for _ in (ROOT / room).rglob("*.py")) > 40


def test_a_forbidden_import_is_named_with_its_file_and_line(tmp_path):
    (tmp_path / "runtime").mkdir()
    (tmp_path / "runtime" / "__init__.py").write_text("")
    (tmp_path / "runtime" / "bad.py").write_text(
        "import numpy as np\n\n\ndef lazy():\n    import torch.nn\n    from ..models import build  # noqa\n")
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "ok.py").write_text("from tadp.core import pipeline\nfrom tadp import runtime\n")
    found = {str(v) for v in violations(tmp_path)}
    assert found == {
        "runtime/bad.py:5: imports torch.nn (runtime/ must not import torch)",
        "runtime/bad.py:6: imports tadp.models (runtime/ must not import tadp.models)",
        "runtime/bad.py:6: imports tadp.models.build (runtime/ must not import tadp.models)",
        "models/ok.py:2: imports tadp.runtime (models/ must not import tadp.runtime)",
    }


def _module_name(path: Path, root: Path) -> str:
    relative = path.relative_to(root)
    parts = [ROOMS[relative.parts[0]], *relative.parts[1:-1]]
    if path.name != "__init__.py":
        parts.append(path.stem)
    return ".".join(parts)


def import_cycles(root: Path) -> list[list[str]]:
    """Cycles among the project's modules (lazy imports included; a package's ``__init__`` left out, since its
    submodules are imported through it by definition), each as the modules around it, sorted."""
    files = {_module_name(p, root): p for room in ROOMS for p in sorted((root / room).rglob("*.py"))}
    modules = {name for name, path in files.items() if path.name != "__init__.py"}
    edges: dict[str, set[str]] = {name: set() for name in modules}
    for name in modules:
        for _, imported in _imports(files[name], root):
            parts = imported.split(".")
            target = next((".".join(parts[:k]) for k in range(len(parts), 0, -1) if ".".join(parts[:k]) in modules),
                          None)
            if target and target != name:
                edges[name].add(target)
    # Tarjan's strongly connected components: a component of more than one module is a cycle.
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for nxt in edges[node]:
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for node in sorted(modules):
        if node not in index:
            visit(node)
    return sorted(cycles)


def test_no_module_imports_itself_round_a_circle():
    cycles = import_cycles(ROOT)
    assert not cycles, "import cycles (lazy imports included):\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_a_lazy_import_cycle_is_found(tmp_path):
    (tmp_path / "runtime").mkdir()
    (tmp_path / "runtime" / "__init__.py").write_text("")
    (tmp_path / "runtime" / "a.py").write_text("from . import b\n")
    (tmp_path / "runtime" / "b.py").write_text("def f():\n    from .a import g  # noqa\n")
    (tmp_path / "runtime" / "c.py").write_text("from tadp.runtime.a import x  # noqa\n")
    assert import_cycles(tmp_path) == [["tadp.runtime.a", "tadp.runtime.b"]]
