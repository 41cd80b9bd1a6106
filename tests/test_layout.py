"""The layout is the architecture: stage imports flow one way (DESIGN.md §1)."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import autorl

ORDER = [
    "_fs",
    "_redact",
    "_quiet",
    "errors",
    "_validate",
    "_db",
    "_optuna_compat",
    "stats",
    "data",
    "distill",
    "latent",
    "policy",
    "run",
    "study",
    "reproduce",
    "report",
    "cli",
]
"""Lowest first; a module may import only from its own stage or stages before it."""

BOTTOM = {
    "_fs": set(),
    "_redact": {"sqlalchemy"},
    "_quiet": {"farama_notifications", "gym_notices"},
    "errors": set(),
    "_validate": {"numpy"},  # its docstring: "imports only autorl.errors and numpy"
    "_db": {"sqlalchemy", "optuna"},
    "_optuna_compat": {"sqlalchemy", "optuna"},
}
"""The bottom of the house and the third-party packages each may import (besides the stdlib)."""

OPTUNA_PRIVATE_ATTRS = {"_storage", "_study_id", "_trial_id", "_backend", "_base_path", "_VersionManager"}
"""Private Optuna attributes that only :mod:`autorl._optuna_compat` may touch."""

ROOT = Path(autorl.__file__).parent


def _stage(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "autorl" or len(parts) < 2:
        return None
    return parts[1]


def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports, absolute: relative imports are resolved, and
    ``from autorl import data`` counts as importing ``autorl.data``."""
    tree = ast.parse(path.read_text())
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    package = parts[:-1]  # the package a relative import starts from (``autorl/x/__init__.py`` → autorl.x)
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                module = ".".join([*base, *([node.module] if node.module else [])])
            else:
                module = node.module or ""
            out.add(module)
            if module == "autorl" or module.startswith("autorl."):
                out.update(f"{module}.{alias.name}" for alias in node.names)
    return out


def test_no_stage_imports_a_later_stage() -> None:
    # every top-level module and package has its place in ORDER (a new stage's imports are checked too)
    tops = {p.relative_to(ROOT).parts[0].removesuffix(".py") for p in ROOT.rglob("*.py")} - {"__init__", "__main__"}
    assert sorted(tops - set(ORDER)) == [], "add the new stage to ORDER"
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


def test_bottom_modules_import_only_the_stdlib_and_their_packages() -> None:
    offenders = []
    for name, allowed in BOTTOM.items():
        path = ROOT / f"{name}.py"
        for module in _imports(path):
            top = module.split(".")[0]
            if top == "autorl":
                if _stage(module) not in BOTTOM:
                    offenders.append(f"autorl/{name}.py imports {module}")
            elif top not in sys.stdlib_module_names and top not in allowed and top != "__future__":
                offenders.append(f"autorl/{name}.py imports {module}")
    assert offenders == []


def test_only_the_compat_module_touches_optuna_private_names() -> None:
    offenders = []
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT).as_posix()
        if rel == "_optuna_compat.py":
            continue
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("optuna"):
                names = [*node.module.split("."), *(alias.name for alias in node.names)]
                if any(part.startswith("_") for part in names):
                    offenders.append(f"autorl/{rel}:{node.lineno} imports {node.module}")
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.startswith("optuna") and any(p.startswith("_") for p in alias.name.split(".")):
                        offenders.append(f"autorl/{rel}:{node.lineno} imports {alias.name}")
            elif isinstance(node, ast.Attribute) and node.attr in OPTUNA_PRIVATE_ATTRS:
                owner = node.value
                if not (isinstance(owner, ast.Name) and owner.id in ("self", "cls")):
                    offenders.append(f"autorl/{rel}:{node.lineno} uses .{node.attr}")
    assert offenders == []


def test_study_and_reproduce_are_siblings() -> None:
    """Both sit on the run layer; neither drives runs through the other (DESIGN.md §1)."""
    crossing = []
    for own, other in (("study", "reproduce"), ("reproduce", "study")):
        for path in (ROOT / own).rglob("*.py"):
            crossing += [f"{own}/{path.name} imports {m}" for m in _imports(path) if _stage(m) == other]
    assert crossing == []
