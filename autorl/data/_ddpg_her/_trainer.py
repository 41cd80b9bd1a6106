"""The resumable training run of the ``ddpg-her`` family: :func:`train_ddpg_her`.

This module owns one training run end to end: the session bookkeeping (``_Trainer``:
evaluations, checkpoints, resume points, a manifest write after each), Ctrl-C handling,
resuming from the resume point, stopping at the expert or at the cap, and recording the
medium-expert that :func:`~autorl.data._ddpg_her.select_medium_checkpoint` picks.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import signal
import threading
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

from autorl.data._ddpg_her._config import DDPGHERConfig
from autorl.data._ddpg_her._manifest import (
    MANIFEST_NAME,
    DDPGHERResult,
    _check_compatible,
    _inside,
    _new_manifest,
    _now,
    _read_manifest,
    _result_from_manifest,
    _save_model,
    _save_replay_buffer,
    _write_manifest,
)
from autorl.data._ddpg_her._sb3 import (
    _build_model,
    _load_policy_model,
    _make_vec_env,
    _resume_model,
    _save_normalization,
    acting_policy,
    evaluate_success,
    normalization_path,
)
from autorl.data._ddpg_her._selection import CheckpointRecord, select_medium_checkpoint
from autorl.data._tasks import FetchTask, resolve_fetch_task
from autorl.errors import TrainingError

__all__ = ["train_ddpg_her"]

# the family's logger, ``autorl.data._ddpg_her``, as before the split into modules
logger = logging.getLogger(__package__)


@contextlib.contextmanager
def _sigint_flag() -> Iterator[threading.Event]:
    """Turn the first Ctrl-C into a flag (finish the step, save, stop); a second one aborts."""
    flag = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return
    previous = signal.getsignal(signal.SIGINT)

    def handler(signum: int, frame: Any) -> None:
        if flag.is_set():
            raise KeyboardInterrupt
        flag.set()
        logger.warning("Ctrl-C: saving a checkpoint and the replay buffer; press again to abort now")

    signal.signal(signal.SIGINT, handler)
    try:
        yield flag
    finally:
        signal.signal(signal.SIGINT, previous)


def _crossed(t: int, step: int, every: int) -> bool:
    """Whether going from ``t - step`` to ``t`` timesteps passed a multiple of ``every``."""
    return t // every != (t - step) // every


class _Trainer:
    """Bookkeeping of one training session: evaluations, checkpoints, resume points, manifest."""

    def __init__(
        self,
        *,
        task: FetchTask,
        config: DDPGHERConfig,
        out_dir: Path,
        manifest: dict[str, Any],
        base_seconds: float,
        start_timesteps: int,
        interrupted: threading.Event,
    ) -> None:
        from autorl.data._envs import make_env

        if config.eval_every is None or config.checkpoint_every is None or config.resume_every is None:
            raise TrainingError("DDPGHERConfig must be resolved for a task before training")  # pragma: no cover
        self.task = task
        self.config = config
        self.eval_every = config.eval_every
        self.checkpoint_every = config.checkpoint_every
        self.resume_every = config.resume_every
        self.out_dir = out_dir
        self.manifest = manifest
        self.base_seconds = base_seconds
        self.timesteps = start_timesteps
        self.interrupted = interrupted
        self.started = time.perf_counter()
        self.eval_envs = [make_env(task) for _ in range(config.eval_episodes)]
        self.expert: CheckpointRecord | None = None

    def seconds(self) -> float:
        """Cumulative training wall seconds (earlier sessions up to the resume point + this one)."""
        return self.base_seconds + (time.perf_counter() - self.started)

    def evaluate(self, model: Any) -> float:
        t = int(model.num_timesteps)
        evals = self.manifest["evaluations"]
        if evals and evals[-1]["timesteps"] == t:  # already evaluated this very model
            return float(evals[-1]["success"])
        success = evaluate_success(
            acting_policy(model),
            self.task,
            n_episodes=self.config.eval_episodes,
            seed=self.config.eval_seed,
            envs=self.eval_envs,
        )
        evals.append({"timesteps": t, "wall_seconds": round(self.seconds(), 3), "success": success})
        return success

    def checkpoint(
        self, model: Any, success: float | None, kind: Literal["periodic", "expert", "interrupt", "final"]
    ) -> CheckpointRecord:
        t = int(model.num_timesteps)
        rel = f"checkpoints/ckpt_{t:010d}.zip"
        _save_model(model, self.out_dir / rel)
        _save_normalization(model, self.out_dir / rel)
        record = CheckpointRecord(
            file=rel, timesteps=t, wall_seconds=round(self.seconds(), 3), eval_success=success, kind=kind
        )
        ckpts = [c for c in self.manifest["checkpoints"] if c["timesteps"] != t]
        self.manifest["checkpoints"] = [*ckpts, record.to_dict()]
        return record

    def save_resume_point(self, model: Any, record: CheckpointRecord) -> None:
        """Replay buffer + manifest pointing at ``record``; then drop the previous buffer."""
        old = self.manifest.get("resume")
        rel = f"resume/replay_buffer_{record.timesteps:010d}.pkl"
        _save_replay_buffer(model, self.out_dir / rel)
        self.manifest["resume"] = {
            "checkpoint": record.file,
            "replay_buffer": rel,
            "timesteps": record.timesteps,
            "wall_seconds": record.wall_seconds,
        }
        self.write()
        if old and old.get("replay_buffer") != rel:
            with contextlib.suppress(FileNotFoundError):
                _inside(self.out_dir, old["replay_buffer"], what="resume.replay_buffer").unlink()

    def drop_resume_point(self) -> None:
        """The expert exists: the replay buffer (hundreds of MB) is no longer needed."""
        old = self.manifest.get("resume")
        self.manifest["resume"] = None
        self.write()
        if old:
            with contextlib.suppress(FileNotFoundError):
                _inside(self.out_dir, old["replay_buffer"], what="resume.replay_buffer").unlink()

    def write(self) -> None:
        session = self.manifest["sessions"][-1]
        session["seconds"] = round(time.perf_counter() - self.started, 3)
        session["end_timesteps"] = self.timesteps
        _write_manifest(self.out_dir, self.manifest)

    def on_step(self, model: Any, bar: Any) -> bool:
        """Called after every vectorised step; ``False`` stops ``model.learn``."""
        t = self.timesteps = int(model.num_timesteps)
        step = self.config.n_envs
        bar.update(t - bar.n)
        if self.interrupted.is_set():
            return False
        success: float | None = None
        if _crossed(t, step, self.eval_every):
            success = self.evaluate(model)
            bar.set_postfix(success=f"{success:.2f}", refresh=False)
            if success > self.config.target_success:
                self.expert = self.checkpoint(model, success, "expert")
                self.write()
                return False
        if _crossed(t, step, self.checkpoint_every):
            record = self.checkpoint(model, success, "periodic")
            if _crossed(t, step, self.resume_every):  # resume_every is a multiple of checkpoint_every
                self.save_resume_point(model, record)
                return True
            self.write()
        elif success is not None:
            self.write()
        return True


def _make_callback(trainer: _Trainer, bar: Any) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    class _Callback(BaseCallback):  # type: ignore[misc]
        def _on_step(self) -> bool:
            return trainer.on_step(self.model, bar)

    return _Callback()


def _finish(
    task: FetchTask,
    config: DDPGHERConfig,
    out_dir: Path,
    manifest: dict[str, Any],
    expert: CheckpointRecord,
    envs: list[Any] | None = None,
) -> DDPGHERResult:
    """Choose the medium-expert (evaluating it if it fell between evaluations), record both."""
    checkpoints = [CheckpointRecord.from_dict(c) for c in manifest["checkpoints"]]
    choice = select_medium_checkpoint(
        checkpoints, expert, window=config.medium_window, target=config.medium_target, basis=config.medium_basis
    )
    if not choice.in_window:
        lo, hi = config.medium_window
        warnings.warn(
            f"{task.name}: no checkpoint at {lo:.0%}–{hi:.0%} of the expert's training time; "
            f"medium-expert is {choice.checkpoint.file} at {choice.fraction:.0%} "
            "(lower checkpoint_every for a closer one)",
            RuntimeWarning,
            stacklevel=3,
        )
    medium = choice.checkpoint
    if medium.eval_success is None:
        success = evaluate_success(
            _load_policy_model(_inside(out_dir, medium.file, what="medium-expert checkpoint")),
            task,
            n_episodes=config.eval_episodes,
            seed=config.eval_seed,
            envs=envs,
        )
        medium = dataclasses.replace(medium, eval_success=success)
        manifest["checkpoints"] = [
            medium.to_dict() if c["timesteps"] == medium.timesteps else c for c in manifest["checkpoints"]
        ]
    manifest["expert"] = expert.to_dict()
    manifest["medium"] = {**medium.to_dict(), "fraction": choice.fraction, "in_window": choice.in_window}
    return _result_from_manifest(task, out_dir, manifest)


def _cap_outcome(
    task: FetchTask, config: DDPGHERConfig, out_dir: Path, manifest: dict[str, Any], envs: list[Any] | None = None
) -> DDPGHERResult:
    """The cap was reached without the target: raise, or take the last checkpoint (flagged)."""
    assert config.total_timesteps is not None
    checkpoints = [CheckpointRecord.from_dict(c) for c in manifest["checkpoints"]]
    best_success = max((float(e["success"]) for e in manifest["evaluations"]), default=0.0)
    if config.require_target:
        raise TrainingError(
            f"{task.name}: best evaluated success {best_success:.2f} after {config.total_timesteps} timesteps "
            f"(total_timesteps cap) did not exceed target_success={config.target_success}; "
            f"raise total_timesteps and rerun to resume from {out_dir}"
        )
    last = max(checkpoints, key=lambda c: c.timesteps)
    warnings.warn(
        f"{task.name}: target_success={config.target_success} not reached within {config.total_timesteps} "
        f"timesteps (best {best_success:.2f}); using the last checkpoint {last.file} "
        f"(success {last.eval_success}) as the expert",
        RuntimeWarning,
        stacklevel=3,
    )
    result = _finish(task, config, out_dir, manifest, last, envs)
    _write_manifest(out_dir, manifest)
    return result


def train_ddpg_her(
    task: str | FetchTask,
    config: DDPGHERConfig | None = None,
    *,
    out_dir: str | Path,
    progress: bool = True,
    resume: bool = True,
) -> DDPGHERResult:
    """Train the expert and pick the medium-expert for ``task`` (Section 4.2, "Behavior Policy Training").

    Trains SB3 DDPG + HER (see :mod:`autorl.data._ddpg_her` for the exact settings), evaluating every
    ``eval_every`` timesteps and checkpointing every ``checkpoint_every``, until an evaluation's
    success rate exceeds ``target_success`` (that model, saved at once, is the expert) or the
    ``total_timesteps`` cap is reached. Then :func:`select_medium_checkpoint` picks the
    medium-expert. Everything is recorded in ``out_dir/manifest.json``.

    Args:
        task: short name, Gymnasium id or :class:`FetchTask`.
        config: training settings (default :class:`DDPGHERConfig`); ``None`` fields are filled
            per task (:meth:`DDPGHERConfig.resolve`).
        out_dir: training directory; reused and resumed when it holds a run of the same task
            and config (only ``total_timesteps``, ``require_target`` and ``resume_every`` may
            differ).
        progress: show a tqdm bar of timesteps with the latest evaluated success.
        resume: continue the run found in ``out_dir``; ``False`` refuses a non-empty run
            directory instead of overwriting it.

    Returns:
        Paths, timesteps, seconds and success rates of the expert and the medium-expert.

    Raises:
        TrainingError: bad config, a run of another task/config in ``out_dir``, missing or
            corrupt files, or the cap reached without the target while ``require_target``.
        KeyboardInterrupt: after Ctrl-C, once the state is saved (rerun to continue).

    Example:
        >>> res = train_ddpg_her("FetchReachDense", DDPGHERConfig(seed=0), out_dir="agents/reach")  # doctest: +SKIP
        >>> res.expert_success > 0.9, res.medium_in_window  # doctest: +SKIP
        (True, True)
    """
    import torch
    from tqdm.auto import tqdm

    spec = task if isinstance(task, FetchTask) else resolve_fetch_task(task)
    cfg = (config or DDPGHERConfig()).resolve(spec)
    assert cfg.total_timesteps is not None
    out = Path(out_dir)
    manifest = _read_manifest(out)
    if manifest is not None and not resume:
        raise TrainingError(f"{out / MANIFEST_NAME}: a ddpg-her run exists; pass resume=True or use an empty out_dir")
    if manifest is not None:
        _check_compatible(manifest, spec, cfg, out)
        manifest["config"] = cfg.to_dict()
        if manifest["status"] == "expert":
            return _result_from_manifest(spec, out, manifest)
        res = manifest.get("resume")
        if res is not None and res["timesteps"] >= cfg.total_timesteps:
            return _cap_outcome(spec, cfg, out, manifest)
    else:
        manifest = _new_manifest(spec, cfg)
    out.mkdir(parents=True, exist_ok=True)

    prev_threads = torch.get_num_threads()
    torch.set_num_threads(cfg.torch_threads)
    env = None
    bar = None
    try:
        res = manifest.get("resume")
        base_seconds = 0.0
        if res is not None:
            # drop what was saved after the resume point; it is about to be redone
            keep = [c for c in manifest["checkpoints"] if c["timesteps"] <= res["timesteps"]]
            for c in manifest["checkpoints"]:
                if c["timesteps"] > res["timesteps"]:
                    dropped = _inside(out, c["file"], what="checkpoints[].file")
                    for path in (dropped, normalization_path(dropped)):
                        with contextlib.suppress(FileNotFoundError):
                            path.unlink()
            manifest["checkpoints"] = keep
            manifest["evaluations"] = [e for e in manifest["evaluations"] if e["timesteps"] <= res["timesteps"]]
            base_seconds = float(res["wall_seconds"])
            stats = normalization_path(_inside(out, res["checkpoint"], what="resume.checkpoint"))
            env = _make_vec_env(spec, cfg, cfg.seed + int(res["timesteps"]), stats=stats)
            model = _resume_model(spec, cfg, out, res, env)
        else:
            manifest["checkpoints"], manifest["evaluations"] = [], []
            env = _make_vec_env(spec, cfg, cfg.seed)
            model = _build_model(spec, cfg, env)
        start = int(model.num_timesteps)
        manifest["status"] = "training"
        manifest["sessions"].append(
            {"started": _now(), "start_timesteps": start, "end_timesteps": start, "seconds": 0.0}
        )
        bar = tqdm(
            total=cfg.total_timesteps,
            initial=start,
            desc=f"ddpg-her {spec.name}",
            unit="step",
            disable=not progress,
            dynamic_ncols=True,
        )
        with _sigint_flag() as interrupted:
            trainer = _Trainer(
                task=spec,
                config=cfg,
                out_dir=out,
                manifest=manifest,
                base_seconds=base_seconds,
                start_timesteps=start,
                interrupted=interrupted,
            )
            trainer.write()
            if start < cfg.total_timesteps:
                model.learn(
                    total_timesteps=cfg.total_timesteps - start,
                    callback=_make_callback(trainer, bar),
                    reset_num_timesteps=res is None,
                    log_interval=None,
                    progress_bar=False,
                )
            trainer.timesteps = int(model.num_timesteps)
            bar.update(trainer.timesteps - bar.n)
            if trainer.expert is None:
                # interrupted or capped: evaluate and save the final state as a resume point
                success = trainer.evaluate(model)
                bar.set_postfix(success=f"{success:.2f}", refresh=True)
                if success > cfg.target_success:
                    trainer.expert = trainer.checkpoint(model, success, "expert")
                else:
                    record = trainer.checkpoint(model, success, "interrupt" if interrupted.is_set() else "final")
                    manifest["status"] = "interrupted" if interrupted.is_set() else "cap_reached"
                    trainer.save_resume_point(model, record)
                    if interrupted.is_set():
                        logger.warning(
                            "interrupted at %d timesteps; state saved in %s, rerun to resume", record.timesteps, out
                        )
                        raise KeyboardInterrupt
                    return _cap_outcome(spec, cfg, out, manifest, trainer.eval_envs)
            manifest["status"] = "expert"
            result = _finish(spec, cfg, out, manifest, trainer.expert, trainer.eval_envs)
            trainer.drop_resume_point()
            return result
    finally:
        if bar is not None:
            bar.close()
        if env is not None:
            env.close()
        torch.set_num_threads(prev_threads)
