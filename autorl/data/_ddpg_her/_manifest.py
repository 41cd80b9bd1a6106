"""The run directory of :func:`~autorl.data._ddpg_her.train_ddpg_her`: manifest, saved files, result.

This module owns what lives in ``out_dir``: the manifest (its schema, creating and reading it,
checking that a rerun is compatible with it, writing it atomically), the atomic saves of
models and replay buffers, and :class:`DDPGHERResult`, the summary a finished manifest yields.

Every path a manifest names (checkpoints, the resume point's model and replay buffer, the
expert and the medium-expert) must stay inside ``out_dir`` once resolved: no absolute paths,
no ``..``, no symlink that leads out. :func:`_read_manifest` refuses a manifest that names
any other file, so nothing outside the run directory is ever loaded (SB3 files are
cloudpickle: loading one runs code) or deleted (a rerun removes stale checkpoints and buffers).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from autorl._fs import atomic_path, atomic_write_text
from autorl.data._ddpg_her._config import DDPGHERConfig
from autorl.data._tasks import FetchTask
from autorl.errors import TrainingError

__all__ = ["MANIFEST_NAME", "MANIFEST_SCHEMA", "DDPGHERResult"]

MANIFEST_NAME = "manifest.json"
"""File name of the training manifest inside ``out_dir``."""
MANIFEST_SCHEMA = 1
_MANIFEST_KIND = "autorl.ddpg_her"

# Fields a rerun may change without invalidating the run in out_dir: raising the cap continues
# training; the rest only change when state is written or whether the cap is an error.
_RESUMABLE_FIELDS = frozenset({"total_timesteps", "require_target", "resume_every"})


@dataclass(frozen=True, kw_only=True)
class DDPGHERResult:
    """What :func:`train_ddpg_her` produced (also recorded in ``out_dir/manifest.json``)."""

    task: str
    """Short task name."""
    out_dir: Path
    """The training directory."""
    reached_target: bool
    """Whether the expert's evaluated success exceeded ``target_success``."""
    expert_checkpoint: Path
    """SB3 zip of the expert."""
    expert_timesteps: int
    """Timesteps trained when the expert was saved."""
    expert_seconds: float
    """Cumulative training wall seconds when the expert was saved."""
    expert_success: float
    """Evaluated success rate of the expert."""
    medium_checkpoint: Path
    """SB3 zip of the medium-expert."""
    medium_timesteps: int
    """Timesteps trained when the medium-expert was saved."""
    medium_seconds: float
    """Cumulative training wall seconds when the medium-expert was saved."""
    medium_success: float
    """Evaluated success rate of the medium-expert."""
    medium_fraction: float
    """Medium-expert training time / expert training time (on ``medium_basis``)."""
    medium_in_window: bool
    """Whether ``medium_fraction`` lies in ``medium_window``."""
    trained_timesteps: int
    """Timesteps trained in total (equal to ``expert_timesteps`` when the target was reached)."""
    trained_seconds: float
    """Cumulative training wall seconds in total."""

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        for key in ("out_dir", "expert_checkpoint", "medium_checkpoint"):
            data[key] = str(data[key])
        return data


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in ("autorl", "stable_baselines3", "torch", "gymnasium", "gymnasium_robotics", "mujoco"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:  # pragma: no cover - every dependency is installed
            out[pkg] = "unknown"
    return out


def _inside(out_dir: Path, rel: Any, *, what: str) -> Path:
    """``out_dir / rel``, refused (:class:`TrainingError`) unless it resolves inside ``out_dir``."""
    manifest = out_dir / MANIFEST_NAME
    if not isinstance(rel, str) or not rel.strip():
        raise TrainingError(f"{manifest}: {what} must be a path relative to the run directory, got {rel!r}")
    candidate = Path(rel)
    root = out_dir.resolve()
    if candidate.is_absolute() or ".." in candidate.parts or not (out_dir / candidate).resolve().is_relative_to(root):
        raise TrainingError(
            f"{manifest}: {what} {rel!r} is outside the run directory {out_dir}; "
            "a manifest may only name files inside it"
        )
    return out_dir / candidate


def _check_manifest_paths(out_dir: Path, data: Mapping[str, Any]) -> None:
    """Every file a manifest names stays inside ``out_dir`` (see the module docstring)."""
    manifest = out_dir / MANIFEST_NAME
    checkpoints = data.get("checkpoints", [])
    if not isinstance(checkpoints, list):
        raise TrainingError(f"{manifest}: checkpoints must be a list, got {type(checkpoints).__name__}")
    named: list[tuple[str, Any]] = []
    for i, rec in enumerate(checkpoints):
        named.append((f"checkpoints[{i}].file", rec.get("file") if isinstance(rec, Mapping) else rec))
    for section, fields in (("resume", ("checkpoint", "replay_buffer")), ("expert", ("file",)), ("medium", ("file",))):
        rec = data.get(section)
        if rec is None:
            continue
        if not isinstance(rec, Mapping):
            raise TrainingError(f"{manifest}: {section} must be an object or null, got {type(rec).__name__}")
        named += [(f"{section}.{name}", rec.get(name)) for name in fields]
    for what, rel in named:
        _inside(out_dir, rel, what=what)


def _read_manifest(out_dir: Path) -> dict[str, Any] | None:
    path = out_dir / MANIFEST_NAME
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise TrainingError(f"{path}: not a readable ddpg-her manifest ({exc})") from exc
    if not isinstance(data, dict) or data.get("kind") != _MANIFEST_KIND:
        raise TrainingError(
            f"{path}: not a ddpg-her manifest (kind {data.get('kind') if isinstance(data, dict) else None!r})"
        )
    if data.get("schema") != MANIFEST_SCHEMA:
        raise TrainingError(
            f"{path}: manifest schema {data.get('schema')} is not supported (expected {MANIFEST_SCHEMA})"
        )
    _check_manifest_paths(out_dir, data)
    return data


def _write_manifest(out_dir: Path, manifest: Mapping[str, Any]) -> None:
    atomic_write_text(out_dir / MANIFEST_NAME, json.dumps(manifest, indent=2, allow_nan=False) + "\n")


def _save_model(model: Any, target: Path) -> None:
    with atomic_path(target) as tmp, open(tmp, "wb") as fh:
        model.save(fh)


def _save_replay_buffer(model: Any, target: Path) -> None:
    with atomic_path(target) as tmp, open(tmp, "wb") as fh:
        model.save_replay_buffer(fh)


def _check_compatible(manifest: Mapping[str, Any], task: FetchTask, config: DDPGHERConfig, out_dir: Path) -> None:
    path = out_dir / MANIFEST_NAME
    if manifest.get("task") != task.name:
        raise TrainingError(
            f"{path}: trained for task {manifest.get('task')!r}, not {task.name!r}; use another out_dir"
        )
    stored = DDPGHERConfig.from_dict(manifest["config"]).to_dict()
    wanted = config.to_dict()
    for key in sorted(wanted):
        if key not in _RESUMABLE_FIELDS and stored.get(key) != wanted[key]:
            raise TrainingError(
                f"{path}: config field {key} is {stored.get(key)!r} there, {wanted[key]!r} now; "
                "use another out_dir or the same config"
            )


def _new_manifest(task: FetchTask, config: DDPGHERConfig) -> dict[str, Any]:
    return {
        "kind": _MANIFEST_KIND,
        "schema": MANIFEST_SCHEMA,
        "task": task.name,
        "env_id": task.env_id,
        "config": config.to_dict(),
        "versions": _versions(),
        "created": _now(),
        "status": "training",
        "checkpoints": [],
        "evaluations": [],
        "sessions": [],
        "resume": None,
        "expert": None,
        "medium": None,
    }


def _result_from_manifest(task: FetchTask, out_dir: Path, manifest: Mapping[str, Any]) -> DDPGHERResult:
    expert, medium = manifest["expert"], manifest["medium"]
    expert_path = _inside(out_dir, expert["file"], what="expert.file")
    medium_path = _inside(out_dir, medium["file"], what="medium.file")
    for path in (expert_path, medium_path):
        if not path.exists():
            raise TrainingError(f"{path}: checkpoint listed in {out_dir / MANIFEST_NAME} is missing")
    last = manifest["checkpoints"][-1]
    return DDPGHERResult(
        task=task.name,
        out_dir=out_dir,
        reached_target=manifest["status"] == "expert",
        expert_checkpoint=expert_path,
        expert_timesteps=int(expert["timesteps"]),
        expert_seconds=float(expert["wall_seconds"]),
        expert_success=float(expert["eval_success"]),
        medium_checkpoint=medium_path,
        medium_timesteps=int(medium["timesteps"]),
        medium_seconds=float(medium["wall_seconds"]),
        medium_success=float(medium["eval_success"]),
        medium_fraction=float(medium["fraction"]),
        medium_in_window=bool(medium["in_window"]),
        trained_timesteps=int(last["timesteps"]),
        trained_seconds=float(last["wall_seconds"]),
    )
