"""Stable-Baselines3 glue of the ``ddpg-her`` family: envs, models and the success-rate evaluation.

This module owns every SB3 object: the vectorised training envs (``VecNormalize``-wrapped when
the config normalises observations), a new DDPG + HER model with its exploration noise (and the
two settings SB3's DDPG has no argument for, ``random_eps`` and ``action_l2``), a model resumed
from a checkpoint and its replay buffer, a trained policy loaded for acting (with its saved
observation statistics; cached per process), and :func:`evaluate_success`, the success rate
that decides the expert. Envs come from :func:`autorl.data._envs.make_env`.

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


NORMALIZE_CLIP = 5.0
"""Normalised observations are clipped to ± this (OpenAI DDPG+HER's ``norm_clip``)."""


def normalization_path(checkpoint: str | Path) -> Path:
    """Where a checkpoint's observation statistics live: ``ckpt_X.zip`` → ``ckpt_X.vecnormalize.pkl``."""
    path = Path(checkpoint)
    return path.with_name(path.stem + ".vecnormalize.pkl")


def _make_train_env(env_id: str, reward_type: str | None = None) -> Any:
    """Factory for ``make_vec_env``: a module-level function so subprocess envs can pickle it."""
    from autorl._quiet import quiet
    from autorl.data._envs import make_env

    quiet()  # a SubprocVecEnv worker imports gymnasium-robotics afresh

    return make_env(env_id) if reward_type is None else make_env(env_id, reward_type=reward_type)


def _make_vec_env(task: FetchTask, config: DDPGHERConfig, seed: int, *, stats: Path | None = None) -> Any:
    """The training envs (``VecNormalize``-wrapped, from ``stats`` when resuming, if the config normalises)."""
    import functools

    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

    reward_type = "sparse" if config.train_reward == "sparse" else None
    venv = make_vec_env(
        functools.partial(_make_train_env, task.env_id, reward_type),
        n_envs=config.n_envs,
        seed=seed,
        vec_env_cls=DummyVecEnv if config.vec_env == "dummy" else SubprocVecEnv,
    )
    if not config.normalize_observations:
        return venv
    if stats is not None:
        if not stats.is_file():
            raise TrainingError(f"{stats}: observation statistics of the resume checkpoint are missing")
        return VecNormalize.load(str(stats), venv)
    return VecNormalize(venv, norm_obs=True, norm_reward=False, clip_obs=NORMALIZE_CLIP)


def _ddpg_class() -> Any:
    """SB3's DDPG, plus OpenAI's ε-random exploration (:attr:`DDPGHERConfig.random_eps`)."""
    global _DDPG
    if _DDPG is None:
        from stable_baselines3 import DDPG

        class RandomEpsDDPG(DDPG):  # type: ignore[misc]
            """``DDPG`` whose exploration acts uniformly at random with probability ``random_eps``."""

            random_eps = 0.0

            def _sample_action(
                self, learning_starts: int, action_noise: Any = None, n_envs: int = 1
            ) -> tuple[np.ndarray, np.ndarray]:
                action, buffer_action = super()._sample_action(learning_starts, action_noise, n_envs)
                if self.random_eps > 0 and self.num_timesteps >= learning_starts:
                    # the action space's RNG: SB3 seeds it (set_random_seed), as it does the warm-up actions
                    pick = self.action_space.np_random.random(n_envs) < self.random_eps
                    if pick.any():
                        random = np.array([self.action_space.sample() for _ in range(int(pick.sum()))])
                        buffer_action[pick] = self.policy.scale_action(random)
                        action[pick] = random
                return action, buffer_action

        _DDPG = RandomEpsDDPG
    return _DDPG


_DDPG: Any = None


def _configure(model: Any, config: DDPGHERConfig) -> Any:
    """Apply the settings SB3's DDPG has no argument for: ``random_eps`` and ``action_l2``."""
    model.random_eps = config.random_eps
    if config.action_l2 > 0:
        # TD3/DDPG's actor loss is -critic.q1_forward(s, actor(s)).mean() (its only caller), so
        # penalising there gives the actor loss -Q + λ·mean(a²), OpenAI's ``action_l2`` term
        critic = model.critic
        q1 = critic.q1_forward
        weight = config.action_l2

        def penalised_q1(obs: Any, actions: Any) -> Any:
            return q1(obs, actions) - weight * (actions**2).mean(dim=1, keepdim=True)

        critic.q1_forward = penalised_q1
    return model


def _build_model(task: FetchTask, config: DDPGHERConfig, env: Any) -> Any:
    from stable_baselines3 import HerReplayBuffer

    model = _ddpg_class()(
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
        policy_kwargs=None if config.net_arch is None else {"net_arch": list(config.net_arch)},
        seed=config.seed,
        device="cpu",
        verbose=0,
    )
    return _configure(model, config)


def _make_noise(task: FetchTask, config: DDPGHERConfig) -> Any:
    from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise, VectorizedActionNoise

    n = task.action_size
    mean, sigma = np.zeros(n), config.noise_sigma * np.ones(n)
    if config.action_noise == "normal":
        noise: Any = NormalActionNoise(mean=mean, sigma=sigma)
    else:
        noise = OrnsteinUhlenbeckActionNoise(mean=mean, sigma=sigma, theta=config.noise_theta)
    return VectorizedActionNoise(noise, n_envs=config.n_envs)


def _resume_model(task: FetchTask, config: DDPGHERConfig, out_dir: Path, resume: Mapping[str, Any], env: Any) -> Any:
    ckpt = _inside(out_dir, resume["checkpoint"], what="resume.checkpoint")
    buffer = _inside(out_dir, resume["replay_buffer"], what="resume.replay_buffer")
    for path in (ckpt, buffer):
        if not path.exists():
            raise TrainingError(f"{path}: resume file listed in {out_dir / MANIFEST_NAME} is missing")
    model = _configure(_ddpg_class().load(ckpt, env=env, device="cpu"), config)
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


class NormalizedPolicy:
    """A model that acts on normalised observations, given raw ones: ``predict`` normalises with
    ``VecNormalize``'s statistics first (what SB3's own ``VecNormalize`` does inside a vec env)."""

    def __init__(self, model: Any, normalizer: Any) -> None:
        self.model = model
        self.normalizer = normalizer

    @property
    def num_timesteps(self) -> int:
        return int(self.model.num_timesteps)

    def predict(self, obs: Any, deterministic: bool = True) -> tuple[Any, Any]:
        return self.model.predict(self.normalizer.normalize_obs(obs), deterministic=deterministic)  # type: ignore[no-any-return]


def acting_policy(model: Any) -> Any:
    """``model`` itself, or wrapped to normalise observations when it trains on a ``VecNormalize``."""
    normalizer = model.get_vec_normalize_env()
    return model if normalizer is None else NormalizedPolicy(model, normalizer)


def _save_normalization(model: Any, checkpoint: Path) -> None:
    """Save the training envs' observation statistics next to ``checkpoint`` (if they normalise)."""
    from autorl._fs import atomic_path

    normalizer = model.get_vec_normalize_env()
    if normalizer is None:
        return
    with atomic_path(normalization_path(checkpoint)) as tmp:
        normalizer.save(str(tmp))


def _load_normalizer(path: Path) -> Any:
    """A checkpoint's saved ``VecNormalize`` statistics, detached from any env (acting only)."""
    import pickle

    with path.open("rb") as fh:
        normalizer = pickle.load(fh)  # trusted input, as the checkpoint itself (module docstring)
    normalizer.venv = None
    normalizer.training = False
    return normalizer


def _load_acting_model(path: Path) -> Any:
    """The SB3 DDPG of checkpoint ``path``, loaded for acting (no replay buffer, no env)."""
    from stable_baselines3 import DDPG
    from stable_baselines3.common.buffers import DictReplayBuffer

    try:
        # acting needs no replay buffer: a 1-slot plain one avoids HER's "needs an env" check
        return DDPG.load(
            path,
            device="cpu",
            custom_objects={"replay_buffer_class": DictReplayBuffer, "replay_buffer_kwargs": {}, "buffer_size": 1},
        )
    except Exception as exc:  # SB3 raises assorted errors for a bad zip
        raise DatasetError(f"{path}: not a loadable SB3 DDPG checkpoint ({type(exc).__name__}: {exc})") from exc


def _load_policy_model(path: Path) -> Any:
    if not path.is_file():
        raise DatasetError(f"{path}: ddpg-her checkpoint not found")
    key = (str(path.resolve()), path.stat().st_mtime_ns)
    model = _MODEL_CACHE.get(key)
    if model is None:
        model = _load_acting_model(path)
        stats = normalization_path(path)
        if stats.is_file():  # trained on normalised observations
            try:
                model = NormalizedPolicy(model, _load_normalizer(stats))
            except Exception as exc:
                raise DatasetError(
                    f"{stats}: not loadable VecNormalize statistics ({type(exc).__name__}: {exc})"
                ) from exc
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
