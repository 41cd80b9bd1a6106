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
    "testing",  # throw-away servers for tests and benchmarks (like optuna.testing): used by no stage
]
"""Lowest first; a module may import only from its own stage or stages before it."""

BOTTOM = {
    "_fs": set(),
    "_redact": {"sqlalchemy"},
    "_quiet": {"farama_notifications", "gym_notices"},
    "errors": set(),
    "_validate": {"numpy"},  # its docstring: "imports only autorl.errors and numpy"
    "_db": {"sqlalchemy", "optuna"},
    "_optuna_compat": {"sqlalchemy", "optuna", "grpc", "google"},  # grpcio/protobuf: the storage proxy (autorl[grpc])
}
"""The bottom of the house and the third-party packages each may import (besides the stdlib)."""

OPTUNA_PRIVATE_ATTRS = {"_storage", "_study_id", "_trial_id", "_backend", "_base_path", "_VersionManager"}
"""Private Optuna attributes that only :mod:`autorl._optuna_compat` (a package) may touch."""

ROOT = Path(autorl.__file__).parent


def _stage(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "autorl" or len(parts) < 2:
        return None
    return parts[1]


def _imports(path: Path) -> set[str]:
    """Every module ``path`` (under ``autorl/``) imports, absolute: relative imports are resolved, and
    ``from autorl import data`` counts as importing ``autorl.data`` (:func:`_imports_under`)."""
    return _imports_under(path, ROOT)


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
        paths = sorted((ROOT / name).rglob("*.py")) if (ROOT / name).is_dir() else [ROOT / f"{name}.py"]
        for module in (m for path in paths for m in _imports(path)):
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
        if rel.startswith("_optuna_compat/"):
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


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _circles(root: Path) -> list[list[str]]:
    """Import circles among the modules of the package at ``root``: strongly connected sets of
    modules that import each other, directly or not (function-level imports count, as a reader
    of one module must read the other). ``from pkg.mod import name`` is an edge to ``pkg.mod.name``
    when that is a module, else to ``pkg.mod``."""
    files = {_module_name(p, root): p for p in root.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        targets = set()
        for module in _imports_under(path, root):
            while module and module not in files:
                module = module.rpartition(".")[0]
            if module and module != name:
                targets.add(module)
        graph[name] = targets
    # Tarjan's strongly connected components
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
            scc = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                scc.append(w)
                if w == v:
                    break
            if len(scc) > 1:
                out.append(sorted(scc))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def _imports_under(path: Path, root: Path) -> set[str]:
    """Every module ``path`` imports, for a package anywhere (``root``): relative imports resolved, and
    each imported name counted as a module too (``from pkg import mod`` imports ``pkg.mod``)."""
    tree = ast.parse(path.read_text())
    package = _module_name(path, root).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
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
            out.update(f"{module}.{alias.name}" for alias in node.names)
    return out


def test_no_import_circles_inside_the_package() -> None:
    """Every package has a bottom: no modules that import each other (``python -m tests.test_layout`` lists them)."""
    assert _circles(ROOT) == []


def test_the_circle_check_finds_a_planted_circle(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "_a.py").write_text("from pkg.sub._b import helper\n")
    (pkg / "sub" / "_b.py").write_text("def helper():\n    from pkg.sub import _c\n")  # function-level counts
    (pkg / "sub" / "_c.py").write_text("from . import _a\n")  # relative imports count
    (pkg / "_d.py").write_text("from pkg.sub._a import x\n")  # imports into the circle: not part of it
    assert _circles(pkg) == [["pkg.sub._a", "pkg.sub._b", "pkg.sub._c"]]


def _private_overrides(root: Path, *, allowed: str) -> list[str]:
    """Classes outside the ``allowed`` folder of ``root`` that subclass an Optuna class and define an
    underscore method: an override of Optuna's private API, or a private name a later Optuna may
    take and so silently override (dunders aside)."""
    offenders = []
    for path in root.rglob("*.py"):
        rel = path.relative_to(root).as_posix()
        if rel.startswith(f"{allowed}/"):
            continue
        tree = ast.parse(path.read_text())
        optuna_names = {"optuna"}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "optuna":
                optuna_names.update(alias.asname or alias.name for alias in node.names)
            elif isinstance(node, ast.Import):
                optuna_names.update(
                    (a.asname or a.name).split(".")[0] for a in node.names if a.name.startswith("optuna")
                )
        for node in ast.walk(tree):
            if not isinstance(node, ast.ClassDef):
                continue
            bases = [ast.unparse(b).split(".")[0] for b in node.bases]
            if not any(b in optuna_names for b in bases):
                continue
            for item in node.body:
                dunder = item.name.startswith("__") and item.name.endswith("__") if hasattr(item, "name") else True
                if (
                    isinstance(item, (ast.FunctionDef, ast.AsyncFunctionDef))
                    and item.name.startswith("_")
                    and not dunder
                ):
                    offenders.append(f"{rel}:{item.lineno} {node.name}.{item.name}")
    return sorted(offenders)


def test_only_the_compat_package_overrides_optuna_private_methods() -> None:
    assert _private_overrides(ROOT, allowed="_optuna_compat") == []
    # the storage that does override them is inside it
    assert len(_private_overrides(ROOT, allowed="no-such-folder")) >= 5


def test_the_override_check_finds_a_planted_override(tmp_path: Path) -> None:
    (tmp_path / "_x.py").write_text(
        "import optuna\nfrom optuna.storages import RDBStorage as R\n"
        "class A(optuna.storages.RDBStorage):\n    def _get_trials(self): ...\n    def __init__(self): ...\n"
        "class B(R):\n    def _create_new_trial(self): ...\n    def public(self): ...\n"
        "class C:\n    def _private(self): ...\n"
    )
    assert _private_overrides(tmp_path, allowed="_optuna_compat") == [
        "_x.py:4 A._get_trials",
        "_x.py:7 B._create_new_trial",
    ]


if __name__ == "__main__":  # the import circles of autorl/, one per line (exit 1 when there are any)
    found = _circles(ROOT)
    for circle in found:
        print("circle: " + " -> ".join(circle))
    print(f"{len(found)} import circles among the modules of {ROOT}")
    raise SystemExit(1 if found else 0)


STUDY_LAYERS = [
    ("spec", {"_spec", "_space", "_optuna", "_identity", "_trials", "_checks", "_ledger", "_workers"}),
    ("outputs", {"outputs"}),
    ("runner", {"_objective", "_batched", "_reaper", "_runner"}),
]
"""``study/`` in three layers, lowest first: what a study *is* (its spec, search space, Optuna components,
identity, the runs its trials make, pre-start checks, its tables), what it *leaves behind* (kept
policies, held-out tests, export, retraining, notes), and *running* it."""


def _study_layer(module: str) -> int | None:
    parts = module.split(".")
    if parts[:2] != ["autorl", "study"] or len(parts) < 3:
        return None
    return next(i for i, (_, members) in enumerate(STUDY_LAYERS) if parts[2] in members)


def test_study_is_three_layers_and_the_outputs_are_reached_through_their_package() -> None:
    study = ROOT / "study"
    tops = {p.relative_to(study).parts[0].removesuffix(".py") for p in study.rglob("*.py")} - {"__init__"}
    assert sorted(tops - set().union(*(m for _, m in STUDY_LAYERS))) == [], "add the new module to STUDY_LAYERS"
    upward, private = [], []
    for path in study.rglob("*.py"):
        rel = path.relative_to(ROOT).as_posix()
        if path == study / "__init__.py":
            continue
        own = _study_layer("autorl." + ".".join(path.relative_to(ROOT).with_suffix("").parts))
        assert own is not None
        for module in _imports(path):
            other = _study_layer(module)
            if other is not None and other > own:
                upward.append(f"{rel} ({STUDY_LAYERS[own][0]}) imports {module} ({STUDY_LAYERS[other][0]})")
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith("study/outputs/"):
            continue
        private += [f"{rel} imports {m}" for m in _imports(path) if m.startswith("autorl.study.outputs._")]
    assert upward == []
    assert private == []


def test_trimmed_study_names_still_work_with_a_deprecation_warning() -> None:
    import warnings

    import autorl.study as study
    from autorl.study.outputs import keep_policy

    for name in study._DEPRECATED:
        assert name not in study.__all__
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        assert study.keep_policy is keep_policy
    assert [str(w.message).split(";")[0] for w in seen] == [
        "autorl.study.keep_policy is deprecated and leaves the public API in the next release"
    ]
    assert all(w.category is DeprecationWarning for w in seen)


def test_the_cli_and_benchmarks_import_public_names_of_the_stages() -> None:
    """Stage-private modules (``autorl.<stage>._x``, ``autorl.study.outputs._x``) are the stages' own;
    the house's bottom modules (``autorl._fs``, ``_redact``, ``_quiet``, ``_db``, ``_optuna_compat``) serve everyone."""
    bench = ROOT.parent / "benchmarks"
    offenders = []
    for path in [*(ROOT / "cli").rglob("*.py"), *bench.glob("*.py")]:
        for module in _imports(path) if path.is_relative_to(ROOT) else _imports_under(path, bench):
            parts = module.split(".")
            if (
                parts[0] == "autorl"
                and len(parts) > 2
                and parts[1] != "cli"
                and any(p.startswith("_") for p in parts[2:])
            ):
                offenders.append(f"{path.relative_to(ROOT.parent)} imports {module}")
    assert offenders == []
