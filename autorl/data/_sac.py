"""The ``sac`` behaviour family: an SB3 SAC agent and its checkpoints, for non-Fetch tasks.

D4RL's MuJoCo protocol in small: train Soft Actor-Critic (SB3's defaults: MLPs [256, 256],
lr 3e-4, batch 256, auto entropy) on the task, keep a checkpoint every
:attr:`SACConfig.checkpoint_every` timesteps with its evaluated return, and roll out two
behaviours: **expert** = the checkpoint with the best evaluated return (SB3's ``EvalCallback``
keeps that "best model" too: SAC's returns swing by 2× between neighbouring checkpoints on
Hopper), **medium** = the checkpoint nearest :attr:`SACConfig.medium_fraction` of the timesteps. Both act deterministically plus Gaussian
noise (σ = :attr:`SACConfig.action_noise`) drawn from the rollout's per-episode generator, so a
dataset is a pure function of its seed.

Training resumes (and a larger ``total_timesteps`` continues the same run): ``out_dir`` holds ``manifest.json`` (config, checkpoints with their
timesteps, wall seconds and evaluated returns), ``checkpoints/sac_<timesteps>.zip`` and the
replay buffer at the last checkpoint (``resume/replay_buffer.pkl``). A rerun continues from the
last checkpoint, or trains nothing once ``total_timesteps`` is reached. Interrupting loses at
most the steps since the last checkpoint. SB3 zips and replay buffers are pickles: a models
folder is trusted input.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from autorl._fs import atomic_path, atomic_write_text
from autorl._validate import number
from autorl.data._tasks import GymTask, Task, resolve_task
from autorl.errors import DatasetError

__all__ = ["SACBehaviour", "SACConfig", "sac_behaviours", "train_sac"]

MANIFEST = "manifest.json"


@dataclass(frozen=True, kw_only=True)
class SACConfig:
    """How the SAC behaviour agent trains (SB3 defaults unless named here)."""

    total_timesteps: int = 100_000
    checkpoint_every: int = 10_000
    learning_starts: int = 5_000
    eval_episodes: int = 5
    medium_fraction: float = 0.3
    """The medium behaviour is the checkpoint nearest this fraction of ``total_timesteps``."""
    action_noise: float = 0.1
    """σ of the Gaussian noise added to the deterministic action when collecting."""
    seed: int = 0
    torch_threads: int = 1

    @classmethod
    def for_dir(cls, out_dir: str | Path, *, total_timesteps: int | None = None) -> SACConfig:
        """The settings an agents folder was trained with (defaults for a new folder), with ``total_timesteps``."""
        manifest = _manifest(Path(out_dir))
        base = cls(**manifest["config"]) if manifest is not None else cls()
        return base if total_timesteps is None else replace(base, total_timesteps=total_timesteps)

    def __post_init__(self) -> None:
        c = "SACConfig"
        for name in ("total_timesteps", "checkpoint_every", "eval_episodes", "torch_threads"):
            number(c, name, getattr(self, name), integer=True, ge=1)
        number(c, "learning_starts", self.learning_starts, integer=True, ge=0)
        number(c, "seed", self.seed, integer=True, ge=0)
        number(c, "medium_fraction", self.medium_fraction, gt=0, le=1)
        number(c, "action_noise", self.action_noise, ge=0)


def _manifest(out_dir: Path) -> dict[str, Any] | None:
    p = out_dir / MANIFEST
    if not p.is_file():
        return None
    try:
        data: dict[str, Any] = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{p}: unreadable SAC manifest ({exc}); delete the folder to retrain") from None
    return data


_NOT_TRAINING = ("total_timesteps", "medium_fraction", "action_noise")
"""Settings that do not change the training run itself (a rerun may raise total_timesteps to train on)."""


def _training(config: Any) -> dict[str, Any]:
    return {k: v for k, v in dict(config or {}).items() if k not in _NOT_TRAINING}


def _evaluate_return(model: Any, task: Task, *, episodes: int, seed: int) -> float:
    from autorl.data._envs import make_env

    env = make_env(task)
    total = 0.0
    try:
        for i in range(episodes):
            obs, _ = env.reset(seed=seed + i)
            done = False
            while not done:
                action, _ = model.predict(obs, deterministic=True)
                obs, reward, terminated, truncated, _ = env.step(action)
                total += float(reward)
                done = bool(terminated or truncated)
    finally:
        env.close()
    return total / episodes


def train_sac(
    task: str | Task, config: SACConfig | None = None, *, out_dir: str | Path, progress: bool = True
) -> dict[str, Any]:
    """Train (or resume, or reuse) the SAC agent in ``out_dir``; returns the manifest.

    Raises:
        DatasetError: the task is a Fetch task (use ``ddpg-her``) or the folder belongs to
            another task or config.
    """
    import torch
    from stable_baselines3 import SAC

    from autorl.data._envs import make_env

    spec = resolve_task(task)
    if not isinstance(spec, GymTask):
        raise DatasetError(f"behaviour sac is for non-Fetch tasks; {spec.name} uses scripted or ddpg-her")
    cfg = config or SACConfig()
    out = Path(out_dir)
    manifest = _manifest(out)
    if manifest is not None and (
        manifest.get("task") != spec.name or _training(manifest.get("config")) != _training(asdict(cfg))
    ):
        raise DatasetError(
            f"{out / MANIFEST}: trained for {manifest.get('task')} with other settings; "
            "use another --models-dir or delete this one"
        )
    manifest = manifest or {"task": spec.name, "checkpoints": [], "seconds": 0.0}
    manifest["config"] = asdict(cfg)  # a larger total_timesteps continues the same run
    done = manifest["checkpoints"][-1]["timesteps"] if manifest["checkpoints"] else 0
    if done >= cfg.total_timesteps:
        return manifest
    torch.set_num_threads(cfg.torch_threads)
    env = make_env(spec)
    buffer = out / "resume" / "replay_buffer.pkl"
    if done:
        model = SAC.load(out / manifest["checkpoints"][-1]["path"], env=env, device="cpu")
        model.load_replay_buffer(buffer)
        model.set_random_seed(cfg.seed + done)
    else:
        model = SAC("MlpPolicy", env, learning_starts=cfg.learning_starts, seed=cfg.seed, device="cpu", verbose=0)
    from tqdm.auto import tqdm

    bar = tqdm(total=cfg.total_timesteps, initial=done, desc=f"sac {spec.name}", unit="step", disable=not progress)
    try:
        while done < cfg.total_timesteps:
            chunk = min(cfg.checkpoint_every, cfg.total_timesteps - done)
            t0 = time.perf_counter()
            model.learn(chunk, reset_num_timesteps=False, progress_bar=False)
            done = int(model.num_timesteps)
            rel = f"checkpoints/sac_{done:010d}.zip"
            (out / "checkpoints").mkdir(parents=True, exist_ok=True)
            with atomic_path(out / rel) as tmp, open(tmp, "wb") as f:  # a file object: SB3 adds no suffix
                model.save(f)
            buffer.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(buffer) as tmp, open(tmp, "wb") as f:
                model.save_replay_buffer(f)
            seconds = time.perf_counter() - t0
            ret = _evaluate_return(model, spec, episodes=cfg.eval_episodes, seed=10_000)
            manifest["seconds"] = float(manifest["seconds"]) + seconds
            manifest["checkpoints"].append(
                {"timesteps": done, "path": rel, "eval_return": ret, "train_seconds": manifest["seconds"]}
            )
            atomic_write_text(out / MANIFEST, json.dumps(manifest, indent=2) + "\n")
            bar.update(chunk)
            bar.set_postfix(ret=f"{ret:.0f}")
    finally:
        bar.close()
        env.close()
    return manifest


_MODELS: dict[str, Any] = {}


class SACBehaviour:
    """A SAC checkpoint as a picklable behaviour: deterministic action + N(0, σ²) noise, clipped to [-1, 1]."""

    def __init__(self, *, name: str, checkpoint: str | Path, noise: float, torch_threads: int = 1) -> None:
        self.name = name
        self.checkpoint = str(checkpoint)
        self.noise = float(noise)
        self.torch_threads = torch_threads

    def __repr__(self) -> str:
        return f"SACBehaviour(name={self.name!r}, checkpoint={self.checkpoint!r}, noise={self.noise})"

    def _model(self) -> Any:
        model = _MODELS.get(self.checkpoint)
        if model is None:
            import torch
            from stable_baselines3 import SAC

            torch.set_num_threads(self.torch_threads)
            try:
                model = _MODELS[self.checkpoint] = SAC.load(self.checkpoint, device="cpu", buffer_size=1)
            except Exception as exc:
                raise DatasetError(f"{self.checkpoint}: not a loadable SB3 SAC checkpoint ({exc})") from exc
        return model

    def act(self, obs: Any, rng: np.random.Generator) -> npt.NDArray[np.float32]:
        action, _ = self._model().predict(obs, deterministic=True)
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        return np.clip(a + rng.normal(0.0, self.noise, a.shape), -1.0, 1.0).astype(np.float32)


def sac_behaviours(
    task: str | Task, config: SACConfig | None = None, *, out_dir: str | Path, progress: bool = True
) -> tuple[tuple[SACBehaviour, SACBehaviour], dict[str, Any]]:
    """(expert, medium) for the rollout, training first unless ``out_dir`` has them; and provenance."""
    cfg = config or SACConfig()
    manifest = train_sac(task, cfg, out_dir=out_dir, progress=progress)
    ckpts = manifest["checkpoints"]
    expert = max(ckpts, key=lambda c: (c["eval_return"], c["timesteps"]))  # SB3 EvalCallback's best model
    target = cfg.medium_fraction * cfg.total_timesteps
    medium = min(ckpts, key=lambda c: (abs(c["timesteps"] - target), c["timesteps"]))
    out = Path(out_dir)
    pair = (
        SACBehaviour(name="expert", checkpoint=out / expert["path"], noise=cfg.action_noise),
        SACBehaviour(name="medium", checkpoint=out / medium["path"], noise=cfg.action_noise),
    )
    provenance = {
        "agents_dir": str(out_dir),
        "sac": {
            "expert": {k: expert[k] for k in ("timesteps", "eval_return", "train_seconds")},
            "medium": {k: medium[k] for k in ("timesteps", "eval_return", "train_seconds")},
            "action_noise": cfg.action_noise,
        },
    }
    return pair, provenance
