"""The evaluation protocol: n_seeds × n_episodes episodes in one Gymnasium vector env (Appendix A.3).

Appendix A.3: "each checkpoint was tested over 10 environment seeds, with 10 episodes per seed,
and we report mean ± standard deviation across the 10 seed-wise average episode rewards".
:class:`EvaluationResult` keeps every episode's reward, length and success, the per-seed
means and that statistic (population std, ``ddof=0``, of the per-seed means).

**Episodes follow the dataset's conversion rule** (Section 4.2, :mod:`autorl.data._rollout`):
Fetch dense envs never terminate by themselves, so an episode ends on success
(``info["is_success"]`` after at least :data:`~autorl.data.MIN_SUCCESS_STEPS` steps) or at the
task's step limit. An evaluation return is therefore the same quantity as a dataset episode
return (a dense reward summed up to success or the limit) and the two can be compared. Without
the rule a successful policy would keep collecting ≈0 rewards until step 50 and its returns
would not be comparable with the data's.

**Vectorisation.** All episodes of a call run in one ``gymnasium.vector`` env of ``n_envs``
sub-envs (``AsyncVectorEnv``: one worker process per sub-env, or ``SyncVectorEnv``), with one
batched policy call per vector step. Episodes are assigned to sub-envs statically (episode
``e`` to sub-env ``e mod n_envs``); each sub-env is wrapped in :class:`_ScheduledEpisodes`,
which resets each of its episodes with that episode's own seed and, once its episodes are done,
idles without simulating, so a finished sub-env costs no physics while the others finish.

**Determinism.** Episode ``j`` of env seed ``s`` resets with :func:`episode_reset_seed`
``(s, j)``, so an episode depends only on ``(s, j)`` and the policy, never on which sub-env or
process ran it; for a fixed ``n_envs`` the policy's input batches are identical from run to run,
so results are bit-for-bit repeatable (sync and async give the same numbers).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from autorl.data import MIN_SUCCESS_STEPS, FetchTask, flatten_observation, make_env, resolve_task
from autorl.policy._config import EvaluationConfig

__all__ = [
    "EVAL_SEED_TAG",
    "ActFn",
    "EvaluationResult",
    "PolicyEvaluator",
    "default_n_envs",
    "episode_reset_seed",
    "evaluate_policy",
    "usable_cores",
]

EVAL_SEED_TAG = 0xE7A1
"""Mixed into every evaluation reset seed, so evaluation starts differ from collection starts."""

ActFn = Callable[[npt.NDArray[np.float32]], npt.NDArray[Any]]
"""A batched policy: flat states ``(n, state_size)`` → actions ``(n, action_size)``."""


def episode_reset_seed(seed: int, episode: int) -> int:
    """The env reset seed of episode ``episode`` of env seed ``seed``."""
    return int(np.random.SeedSequence([seed, episode, EVAL_SEED_TAG]).generate_state(1)[0])


def usable_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def default_n_envs(n_total: int, cores: int | None = None) -> int:
    """Sub-envs for ``n_total`` episodes: 5 per core (measured best on 2 cores), at most ``n_total``.

    More sub-envs than cores keeps every core busy while some sub-envs wait for their next
    action, and makes the batched policy call cover more episodes; ``benchmarks/policy.py``
    measured 10 sub-envs on 2 cores within a few percent of bare env stepping.
    """
    cores = usable_cores() if cores is None else cores
    return max(1, min(n_total, 5 * cores))


@dataclass(frozen=True, kw_only=True, eq=False)
class EvaluationResult:
    """Every episode of one evaluation, and the paper's statistic over them.

    Arrays are ``(n_seeds, n_episodes)``, row ``i`` belonging to ``seeds[i]``.
    """

    task: str
    """Short task name."""
    seeds: tuple[int, ...]
    """Environment seeds, one row each."""
    episode_rewards: npt.NDArray[np.float64]
    """Undiscounted return of each episode (what the Wilcoxon pruner compares)."""
    episode_lengths: npt.NDArray[np.int64]
    """Steps of each episode (≤ the task's step limit)."""
    episode_success: npt.NDArray[np.bool_]
    """Whether each episode ended on success."""
    seconds: float = 0.0
    """Wall-clock seconds of the evaluation."""
    n_envs: int = 1
    """Sub-envs of the vector env."""
    vectorization: str = "sync"
    """``sync`` or ``async``."""

    @property
    def n_seeds(self) -> int:
        return len(self.seeds)

    @property
    def n_episodes(self) -> int:
        """Episodes per seed."""
        return int(self.episode_rewards.shape[1])

    @property
    def per_seed(self) -> npt.NDArray[np.float64]:
        """Mean episode reward of each seed."""
        return np.asarray(self.episode_rewards.mean(axis=1), dtype=np.float64)

    @property
    def reward_mean(self) -> float:
        """Mean of the per-seed means (Appendix A.3)."""
        return float(self.per_seed.mean())

    @property
    def reward_std(self) -> float:
        """Standard deviation (``ddof=0``) of the per-seed means (Appendix A.3)."""
        return float(self.per_seed.std())

    @property
    def success_rate(self) -> float:
        return float(self.episode_success.mean())

    @property
    def length_mean(self) -> float:
        return float(self.episode_lengths.mean())

    @property
    def env_steps(self) -> int:
        return int(self.episode_lengths.sum())

    def metrics(self) -> dict[str, float]:
        """Namespaced scalars (``eval/…``) for ledgers, loggers and reports."""
        return {
            "eval/reward_mean": self.reward_mean,
            "eval/reward_std": self.reward_std,
            "eval/success_rate": self.success_rate,
            "eval/length_mean": self.length_mean,
            "eval/seconds": self.seconds,
        }

    def to_dict(self) -> dict[str, Any]:
        """JSON-able: the summary keys plus every episode (inverse: :meth:`from_dict`)."""
        return {
            "task": self.task,
            "reward_mean": self.reward_mean,
            "reward_std": self.reward_std,
            "success_rate": self.success_rate,
            "length_mean": self.length_mean,
            "per_seed": [float(x) for x in self.per_seed],
            "n_seeds": self.n_seeds,
            "n_episodes": self.n_episodes,
            "seeds": list(self.seeds),
            "episode_rewards": self.episode_rewards.tolist(),
            "episode_lengths": self.episode_lengths.tolist(),
            "episode_success": self.episode_success.tolist(),
            "env_steps": self.env_steps,
            "seconds": self.seconds,
            "n_envs": self.n_envs,
            "vectorization": self.vectorization,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EvaluationResult:
        return cls(
            task=str(data["task"]),
            seeds=tuple(int(s) for s in data["seeds"]),
            episode_rewards=np.asarray(data["episode_rewards"], dtype=np.float64),
            episode_lengths=np.asarray(data["episode_lengths"], dtype=np.int64),
            episode_success=np.asarray(data["episode_success"], dtype=np.bool_),
            seconds=float(data.get("seconds", 0.0)),
            n_envs=int(data.get("n_envs", 1)),
            vectorization=str(data.get("vectorization", "sync")),
        )


def _scheduled_wrapper_class() -> type:
    import gymnasium as gym

    class ScheduledEpisodes(gym.Wrapper):  # type: ignore[misc,type-arg]
        """Runs this sub-env's share of the episodes, each from its own reset seed.

        ``reset(options={"schedule": rows})`` takes row ``index`` of ``rows`` (a list of reset
        seeds) and starts its first episode; the vector env's autoreset (a plain ``reset()``)
        starts the next one; with the row used up the sub-env idles (returns its last
        observation, reward 0, never ends) without stepping the simulator. Success after
        ``MIN_SUCCESS_STEPS`` steps terminates an episode, exactly as in data collection.
        """

        def __init__(self, env: Any, index: int) -> None:
            super().__init__(env)
            self._index = index
            self._queue: list[int] = []
            self._idle = True
            self._t = 0
            self._last_obs: Any = None

        def reset(
            self, *, seed: int | None = None, options: dict[str, Any] | None = None
        ) -> tuple[Any, dict[str, Any]]:
            if options is not None and "schedule" in options:
                self._queue = list(options["schedule"][self._index])
            if not self._queue:
                self._idle = True
                if self._last_obs is None:
                    self._last_obs, _ = self.env.reset(seed=0)
                return self._last_obs, {}
            self._idle = False
            self._t = 0
            obs, info = self.env.reset(seed=self._queue.pop(0))
            self._last_obs = obs
            return obs, info

        def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
            if self._idle:
                return self._last_obs, 0.0, False, False, {}
            obs, reward, terminated, truncated, info = self.env.step(action)
            self._t += 1
            if bool(info.get("is_success", 0.0)) and self._t >= MIN_SUCCESS_STEPS:
                terminated, truncated = True, False
            self._last_obs = obs
            return obs, float(reward), bool(terminated), bool(truncated), {}

    return ScheduledEpisodes


class _EnvFactory:
    """Picklable ``env_fn`` for sub-env ``index`` (AsyncVectorEnv may pickle it)."""

    def __init__(self, task: str, index: int) -> None:
        self.task = task
        self.index = index

    def __call__(self) -> Any:
        wrapper = _scheduled_wrapper_class()
        return wrapper(make_env(self.task), self.index)


class PolicyEvaluator:
    """Evaluates policies on one task with a vector env that lives across calls.

    Creating worker processes costs about a second, so a training run builds one evaluator
    and reuses it for every periodic evaluation. Use as a context manager or call
    :meth:`close`.

    Example:
        >>> import numpy as np
        >>> from autorl.policy import EvaluationConfig, PolicyEvaluator
        >>> with PolicyEvaluator("FetchReachDense", EvaluationConfig(n_seeds=2, n_episodes=1)) as ev:
        ...     result = ev.evaluate(lambda x: np.zeros((len(x), 4), np.float32))
        >>> result.episode_rewards.shape
        (2, 1)
    """

    def __init__(
        self,
        task: str | FetchTask,
        config: EvaluationConfig | None = None,
        *,
        context: str | None = "forkserver",
    ) -> None:
        """Args:
        task: short name, Gymnasium id, or :class:`~autorl.data.FetchTask`.
        config: seeds, episodes and vectorisation (default: 10 × 10, auto).
        context: multiprocessing start method of async workers (``forkserver`` keeps workers
            free of the parent's threads, sockets and torch state).
        """
        self.task = task if isinstance(task, FetchTask) else resolve_task(task)
        self.config = config or EvaluationConfig()
        n = self.config.n_envs or default_n_envs(self.config.n_total)
        self.n_envs = max(1, min(n, self.config.n_total))
        mode = self.config.vectorization
        if mode == "auto":
            mode = "async" if self.n_envs > 1 and usable_cores() > 1 else "sync"
        self.vectorization = mode
        self._context = context
        self._venv: Any = None

    def _ensure_env(self) -> Any:
        if self._venv is None:
            import gymnasium as gym

            fns = [_EnvFactory(self.task.name, k) for k in range(self.n_envs)]
            if self.vectorization == "async":
                self._venv = gym.vector.AsyncVectorEnv(fns, shared_memory=True, copy=False, context=self._context)
            else:
                self._venv = gym.vector.SyncVectorEnv(fns, copy=False)
        return self._venv

    def schedule(self) -> list[list[int]]:
        """Episode indices (``seed_index * n_episodes + j``) of each sub-env, in run order."""
        return [list(range(k, self.config.n_total, self.n_envs)) for k in range(self.n_envs)]

    def evaluate(self, policy: ActFn) -> EvaluationResult:
        """Run every episode of the protocol with ``policy`` (one batched call per vector step).

        Actions are clipped to the action space ``[-1, 1]`` before stepping (the same for the
        decoupled and the coupled PLAS, and what the Fetch env itself does).
        """
        start = time.perf_counter()
        cfg = self.config
        venv = self._ensure_env()
        rows = self.schedule()
        seeds = cfg.seeds
        reset_seeds = [
            [episode_reset_seed(seeds[e // cfg.n_episodes], e % cfg.n_episodes) for e in row] for row in rows
        ]
        rewards = np.zeros(cfg.n_total, dtype=np.float64)
        lengths = np.zeros(cfg.n_total, dtype=np.int64)
        success = np.zeros(cfg.n_total, dtype=np.bool_)

        n = self.n_envs
        counts = np.array([len(r) for r in rows], dtype=np.int64)
        pos = np.zeros(n, dtype=np.int64)
        running = counts > 0
        acc = np.zeros(n, dtype=np.float64)
        steps = np.zeros(n, dtype=np.int64)
        # a sub-env that just ended an episode spends the next vector step on its autoreset
        pending = np.zeros(n, dtype=np.bool_)
        obs, _ = venv.reset(options={"schedule": reset_seeds})
        action_size = self.task.action_size
        while running.any():
            actions = np.asarray(policy(flatten_observation(obs)), dtype=np.float32)
            if actions.shape != (n, action_size):
                raise ValueError(f"policy returned actions of shape {actions.shape}, expected {(n, action_size)}")
            obs, reward, terminated, truncated, _ = venv.step(np.clip(actions, -1.0, 1.0))
            active = running & ~pending
            acc[active] += reward[active]
            steps[active] += 1
            done = active & (np.asarray(terminated) | np.asarray(truncated))
            for k in np.flatnonzero(done):
                e = rows[k][pos[k]]
                rewards[e], lengths[e], success[e] = acc[k], steps[k], bool(terminated[k])
                pos[k] += 1
                acc[k] = 0.0
                steps[k] = 0
                if pos[k] == counts[k]:
                    running[k] = False
            pending = done & running
        shape = (cfg.n_seeds, cfg.n_episodes)
        return EvaluationResult(
            task=self.task.name,
            seeds=seeds,
            episode_rewards=rewards.reshape(shape),
            episode_lengths=lengths.reshape(shape),
            episode_success=success.reshape(shape),
            seconds=time.perf_counter() - start,
            n_envs=n,
            vectorization=self.vectorization,
        )

    def close(self) -> None:
        if self._venv is not None:
            self._venv.close()
            self._venv = None

    def __enter__(self) -> PolicyEvaluator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def evaluate_policy(
    policy: ActFn,
    *,
    task: str | FetchTask,
    config: EvaluationConfig | None = None,
) -> EvaluationResult:
    """One-shot :class:`PolicyEvaluator` run: build the vector env, evaluate, close it.

    Example:
        >>> import numpy as np
        >>> from autorl.policy import EvaluationConfig, evaluate_policy
        >>> r = evaluate_policy(lambda x: np.zeros((len(x), 4), np.float32), task="FetchReachDense",
        ...                     config=EvaluationConfig(n_seeds=2, n_episodes=1, vectorization="sync"))
        >>> sorted(r.to_dict())[:3]
        ['env_steps', 'episode_lengths', 'episode_rewards']
    """
    with PolicyEvaluator(task, config) as ev:
        return ev.evaluate(policy)
