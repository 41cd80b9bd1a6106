"""Stable-Baselines3 glue of the ``ddpg-her`` family: envs, models and the success-rate evaluation.

This module owns every SB3 object: the vectorised training envs, a new DDPG + HER model with
its Ornstein-Uhlenbeck noise, a model resumed from a checkpoint and its replay buffer, a
trained policy loaded for acting (cached per process), and :func:`evaluate_success`, the
success rate that decides the expert. Envs come from :func:`autorl.data._envs.make_env`.

SB3 model zips hold cloudpickled objects and replay buffers are pickles: loading either runs
code, so an agents folder is trusted input (README, "Behaviours"). The manifest can only
point at files inside its run directory (:mod:`~autorl.data._ddpg_her._manifest`).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from autorl.data._behaviour import ObsDict
from autorl.data._ddpg_her._config import DDPGHERConfig
from autorl.data._ddpg_her._manifest import MANIFEST_NAME, _inside
from autorl.data._tasks import FetchTask, resolve_fetch_task
from autorl.errors import DatasetError, TrainingError

__all__ = ["evaluate_success"]


def _make_train_env(env_id: str) -> Any:
    """Factory for ``make_vec_env``: a module-level function so subprocess envs can pickle it."""
    from autorl._quiet import quiet
    from autorl.data._envs import make_env

    quiet()  # a SubprocVecEnv worker imports gymnasium-robotics afresh

    return make_env(env_id)


def _make_vec_env(task: FetchTask, config: DDPGHERConfig, seed: int) -> Any:
    import functools

    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    return make_vec_env(
        functools.partial(_make_train_env, task.env_id),
        n_envs=config.n_envs,
        seed=seed,
        vec_env_cls=DummyVecEnv if config.vec_env == "dummy" else SubprocVecEnv,
    )


def _build_model(task: FetchTask, config: DDPGHERConfig, env: Any) -> Any:
    from stable_baselines3 import DDPG, HerReplayBuffer

    return DDPG(
        "MultiInputPolicy",
        env,
        learning_rate=config.learning_rate,
        buffer_size=config.buffer_size,
        learning_starts=config.learning_starts,
        batch_size=config.batch_size,
        tau=config.tau,
        gamma=config.gamma,
        action_noise=_make_noise(task, config),
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={
            "goal_selection_strategy": config.goal_selection_strategy,
            "n_sampled_goal": config.n_sampled_goal,
        },
        seed=config.seed,
        device="cpu",
        verbose=0,
    )


def _make_noise(task: FetchTask, config: DDPGHERConfig) -> Any:
    from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise, VectorizedActionNoise

    n = task.action_size
    return VectorizedActionNoise(
        OrnsteinUhlenbeckActionNoise(mean=np.zeros(n), sigma=config.noise_sigma * np.ones(n), theta=config.noise_theta),
        n_envs=config.n_envs,
    )


def _resume_model(task: FetchTask, config: DDPGHERConfig, out_dir: Path, resume: Mapping[str, Any], env: Any) -> Any:
    from stable_baselines3 import DDPG

    ckpt = _inside(out_dir, resume["checkpoint"], what="resume.checkpoint")
    buffer = _inside(out_dir, resume["replay_buffer"], what="resume.replay_buffer")
    for path in (ckpt, buffer):
        if not path.exists():
            raise TrainingError(f"{path}: resume file listed in {out_dir / MANIFEST_NAME} is missing")
    model = DDPG.load(ckpt, env=env, device="cpu")
    with warnings.catch_warnings():
        # SB3 warns that the last episode is truncated: intended, the envs restart anyway
        warnings.filterwarnings("ignore", message="The last trajectory in the replay buffer will be truncated")
        model.load_replay_buffer(buffer)
    model.action_noise = _make_noise(task, config)  # fresh OU state; episodes restart too
    model.set_random_seed(config.seed + int(model.num_timesteps))
    return model


# Models loaded in this process, by (checkpoint path, mtime): rollout workers unpickle the
# behaviours once per chunk of episodes, and should load each model only once.
_MODEL_CACHE: dict[tuple[str, int], Any] = {}


def _load_policy_model(path: Path) -> Any:
    from stable_baselines3 import DDPG
    from stable_baselines3.common.buffers import DictReplayBuffer

    if not path.is_file():
        raise DatasetError(f"{path}: ddpg-her checkpoint not found")
    key = (str(path.resolve()), path.stat().st_mtime_ns)
    model = _MODEL_CACHE.get(key)
    if model is None:
        try:
            # acting needs no replay buffer: a 1-slot plain one avoids HER's "needs an env" check
            model = DDPG.load(
                path,
                device="cpu",
                custom_objects={"replay_buffer_class": DictReplayBuffer, "replay_buffer_kwargs": {}, "buffer_size": 1},
            )
        except Exception as exc:  # SB3 raises assorted errors for a bad zip
            raise DatasetError(f"{path}: not a loadable SB3 DDPG checkpoint ({type(exc).__name__}: {exc})") from exc
        _MODEL_CACHE[key] = model
    return model


def _predict_batch(model: Any, obs: list[ObsDict]) -> npt.NDArray[np.float32]:
    batch = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
    action, _ = model.predict(batch, deterministic=True)
    return np.asarray(action, dtype=np.float32)


def evaluate_success(
    model: Any,
    task: str | FetchTask,
    *,
    n_episodes: int,
    seed: int,
    envs: list[Any] | None = None,
) -> float:
    """Success rate of ``model`` over ``n_episodes`` deterministic episodes (Section 4.2, "> 90%").

    Episode ``i`` resets its env with seed ``seed + i``; an episode succeeds when its last step
    (the step limit; Fetch envs never terminate) reports ``info["is_success"]``. The episodes run
    in lockstep with one batched ``model.predict`` per step.

    Args:
        model: anything with SB3's ``predict(obs_dict_batch, deterministic=True)``.
        task: short name, Gymnasium id or :class:`FetchTask`.
        n_episodes: number of episodes (≥ 1).
        seed: env seed of the first episode.
        envs: ``n_episodes`` envs to reuse (created with :func:`autorl.data._envs.make_env`
            when ``None``).

    Example:
        >>> from stable_baselines3 import DDPG  # doctest: +SKIP
        >>> evaluate_success(DDPG.load("ckpt.zip"), "FetchReachDense", n_episodes=10, seed=0)  # doctest: +SKIP
        0.9
    """
    from autorl.data._envs import make_env

    spec = task if isinstance(task, FetchTask) else resolve_fetch_task(task)
    if n_episodes < 1:
        raise TrainingError(f"n_episodes must be ≥ 1, got {n_episodes}")
    if envs is None:
        envs = [make_env(spec) for _ in range(n_episodes)]
    if len(envs) != n_episodes:
        raise TrainingError(f"evaluate_success got {len(envs)} envs for {n_episodes} episodes")
    obs: list[ObsDict] = [env.reset(seed=seed + i)[0] for i, env in enumerate(envs)]
    active = list(range(n_episodes))
    success = np.zeros(n_episodes, dtype=bool)
    while active:
        actions = _predict_batch(model, [obs[i] for i in active])
        still = []
        for i, action in zip(active, actions, strict=True):
            obs[i], _r, terminated, truncated, info = envs[i].step(action)
            if terminated or truncated:
                success[i] = bool(info.get("is_success", 0.0))
            else:
                still.append(i)
        active = still
    return float(success.mean())
