"""A trimmed copy of a finished ``ddpg-her`` run directory: what a collection needs, small enough to commit.

A run directory keeps every checkpoint (~4 MB each: weights, target nets, optimiser states), a
replay buffer and the learning curve. A collection reads two files of it: the expert and the
medium-expert. :func:`trim_agents` writes a new directory holding only those two, each with its
optimiser states reset (the networks, target nets included, are the same tensors, so the copy
acts exactly as the original), the manifest's record of them and the whole learning curve.

The copy is a finished run: :func:`~autorl.data._ddpg_her.train_ddpg_her` (and so ``autorl
collect`` and a study's ``dataset.collect``) reuses it and trains nothing, so a fresh checkout
collects the dataset without the agents' training. It cannot be resumed to train further (its
replay buffer and optimiser moments are gone); train from scratch in another directory for that.
"""

from __future__ import annotations

import copy
import shutil
import tempfile
from pathlib import Path

from autorl.data._ddpg_her._manifest import (
    MANIFEST_NAME,
    DDPGHERResult,
    _inside,
    _now,
    _read_manifest,
    _result_from_manifest,
    _save_model,
    _write_manifest,
)
from autorl.data._ddpg_her._sb3 import _load_acting_model, normalization_path
from autorl.data._tasks import resolve_fetch_task
from autorl.errors import TrainingError

__all__ = ["trim_agents"]


def trim_agents(run_dir: str | Path, out_dir: str | Path) -> DDPGHERResult:
    """Write the expert and medium-expert of the finished run ``run_dir`` into ``out_dir``, trimmed.

    Args:
        run_dir: a directory :func:`~autorl.data._ddpg_her.train_ddpg_her` finished (an expert found).
        out_dir: where the copy goes: a new or empty directory.

    Returns:
        The copy's result (the same timesteps, seconds and success rates as ``run_dir``'s).

    Raises:
        TrainingError: ``run_dir`` has no manifest or no expert, or ``out_dir`` is not empty.
        Nothing is left at ``out_dir`` on an error: the copy is written beside it and renamed
        into place once whole.
    """
    src, dst = Path(run_dir), Path(out_dir)
    manifest = _read_manifest(src)
    if manifest is None:
        raise TrainingError(f"{src / MANIFEST_NAME}: no ddpg-her manifest; give a directory that training wrote")
    if manifest["status"] != "expert":
        raise TrainingError(
            f"{src / MANIFEST_NAME}: status {manifest['status']!r}; only a run that found its expert can be trimmed"
        )
    if dst.exists() and (not dst.is_dir() or any(dst.iterdir())):
        raise TrainingError(f"{dst}: exists and is not an empty directory; give a new one")
    task = resolve_fetch_task(manifest["task"])
    kept = {manifest["expert"]["file"], manifest["medium"]["file"]}
    trimmed = copy.deepcopy(manifest)
    trimmed["checkpoints"] = [rec for rec in manifest["checkpoints"] if rec["file"] in kept]
    trimmed["resume"] = None
    trimmed["trimmed"] = {
        "from": str(src),
        "at": _now(),
        "note": "expert and medium-expert only, optimiser states reset: acts as the original, cannot resume",
    }
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dst.name}.", dir=dst.parent))  # renamed into place once whole
    tmp.chmod(0o755)  # mkdtemp's 0700 is for secrets; this is a folder to share and commit
    try:
        for rel in sorted(kept):
            source = _inside(src, rel, what="checkpoint")
            if not source.is_file():
                raise TrainingError(f"{source}: checkpoint listed in {src / MANIFEST_NAME} is missing")
            model = _load_acting_model(source)
            for optimizer in (model.actor.optimizer, model.critic.optimizer):
                optimizer.state.clear()  # Adam's moments: what resuming needs, not acting
            target = tmp / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            _save_model(model, target)
            if normalization_path(source).is_file():
                shutil.copyfile(normalization_path(source), normalization_path(target))
        _write_manifest(tmp, trimmed)
        if dst.exists():
            dst.rmdir()  # empty (checked above)
        tmp.rename(dst)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return _result_from_manifest(task, dst, trimmed)
