"""The layout is the architecture: stage imports flow one way (DESIGN.md §1)."""

from __future__ import annotations

import ast
from pathlib import Path

import autorl

ORDER = ["_fs", "errors", "stats", "data", "distill", "latent", "policy", "study", "report", "cli"]
"""Lowest first; a module may import only from its own stage or stages before it."""

ROOT = Path(autorl.__file__).parent


def _stage(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "autorl" or len(parts) < 2:
        return None
    return parts[1]


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


def test_no_stage_imports_a_later_stage() -> None:
    back_edges = []
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT)
        own = rel.parts[0].removesuffix(".py")
        if own not in ORDER:
            continue
        for module in _imports(path):
            other = _stage(module)
            if other is None or other == own or other not in ORDER:
                continue
            if ORDER.index(other) > ORDER.index(own):
                back_edges.append(f"autorl/{rel} imports {module}")
    assert back_edges == []


def test_nothing_imports_the_cli() -> None:
    offenders = [
        str(p.relative_to(ROOT))
        for p in ROOT.rglob("*.py")
        if p.relative_to(ROOT).parts[0] != "cli" and any(m.startswith("autorl.cli") for m in _imports(p))
    ]
    assert offenders == []
