"""The evaluation protocol: n_seeds × n_episodes episodes in one Gymnasium vector env (Appendix A.3).

Appendix A.3: "each checkpoint was tested over 10 environment seeds, with 10 episodes per seed,
and we report mean ± standard deviation across the 10 seed-wise average episode rewards".
:class:`EvaluationResult` keeps every episode's reward, length and success, the per-seed
means and that statistic (population std, ``ddof=0``, of the per-seed means).

**Episodes follow the dataset's conversion rule** (Section 4.2, :func:`autorl.data.episode_end`,
the one helper data collection also calls): Fetch dense envs never terminate by themselves, so
an episode ends on success (``info["is_success"]`` after at least
:data:`~autorl.data.MIN_SUCCESS_STEPS` steps) or at the task's step limit. An evaluation
return is therefore the same quantity as a dataset episode return (a dense reward summed up
to success or the limit) and the two can be compared. Without the rule a successful policy
would keep collecting ≈0 rewards until step 50 and its returns would not be comparable with
the data's.

**Vectorisation.** All episodes of a call run in one ``gymnasium.vector`` env with one batched
policy call per vector step. Its sub-envs are ``EpisodeBatchEnv`` blocks, each stepping a
block of Fetch envs in one process: ``AsyncVectorEnv`` with one worker per core (default), or
one ``SyncVectorEnv`` sub-env in this process. One fat worker per core instead of one process
per Fetch env keeps the lock-step synchronisation of a vector env to one round trip per core
per step, and lets each worker run its queue of episodes with no wasted steps: an env that ends
an episode resets for the worker's next episode within the same step; with the queue empty it
idles without simulating. Episodes are dealt to workers round-robin (episode ``e`` to worker
``e mod n_workers``); within a worker its envs take episodes from the worker's queue in order.

**Determinism.** Episode ``j`` of env seed ``s`` resets with :func:`episode_reset_seed`
``(s, j)``, so an episode depends only on ``(s, j)`` and the actions the policy returns for it.
For a fixed ``(n_envs, n_workers)`` every policy call sees the same rows in the same places, so
results are bit-for-bit repeatable. Across vectorisations (sync/async, other ``n_envs``) the
episodes are identical for a policy that computes each row on its own (tested); a torch MLP may
differ in the last bits across batch shapes, and so may its episodes.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from autorl.data import Task, flatten_for, make_env, resolve_task, task_episode_end
from autorl.policy._config import EvaluationConfig

__all__ = [
    "EVAL_SEED_TAG",
    "ActFn",
    "EvaluationResult",
    "Evaluator",
    "MemberActFn",
    "OPEResult",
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

MemberActFn = Callable[[npt.NDArray[np.float32], npt.NDArray[np.int64]], npt.NDArray[Any]]
"""Several policies at once: ``(states (n, state_size), member of each row (n,)) → actions (n, action_size)``."""


class Evaluator(Protocol):
    """What training calls to score a policy: :class:`PolicyEvaluator` (the env) or
    :class:`~autorl.policy.OfflineEvaluator` (FQE on held-out episodes, with the env beside it or not)."""

    task: Any

    def evaluate(self, policy: ActFn) -> EvaluationResult: ...

    def evaluate_members(self, policy: MemberActFn, n_members: int) -> list[EvaluationResult]: ...

    def close(self) -> None: ...


def episode_reset_seed(seed: int, episode: int) -> int:
    """The env reset seed of episode ``episode`` of env seed ``seed``."""
    return int(np.random.SeedSequence([seed, episode, EVAL_SEED_TAG]).generate_state(1)[0])


def usable_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def default_n_envs(n_total: int, workers: int | None = None) -> int:
    """Fetch envs in flight for ``n_total`` episodes: 10 per worker, at most ``n_total``.

    Each vector step costs one policy call and one round trip per worker; 10 envs per worker
    make that overhead small against the env steps, while env creation (≈0.13 s per Fetch env)
    stays a second or so per worker. ``benchmarks/policy.py`` times other values.
    """
    workers = usable_cores() if workers is None else workers
    return max(1, min(n_total, 10 * workers))


@dataclass(frozen=True, kw_only=True)
class OPEResult:
    """One FQE estimate of one policy (:mod:`autorl.policy._ope` makes it; an :class:`EvaluationResult` carries it)."""

    value: float
    """Mean Q̂(s₀, π(s₀)) over held-out episodes."""
    soft_opc: float | None
    """Soft-OPC on the held-out transitions (``None``: the data has no success)."""
    steps: int
    seconds: float
    n_episodes: int
    """Held-out episodes it was fitted on."""

    def metrics(self) -> dict[str, float]:
        out = {"ope/fqe_value": self.value, "ope/seconds": self.seconds}
        if self.soft_opc is not None:
            out["ope/soft_opc"] = self.soft_opc
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "value": self.value,
            "soft_opc": self.soft_opc,
            "steps": self.steps,
            "seconds": self.seconds,
            "n_episodes": self.n_episodes,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> OPEResult:
        soft = data.get("soft_opc")
        return cls(
            value=float(data["value"]),
            soft_opc=None if soft is None else float(soft),
            steps=int(data["steps"]),
            seconds=float(data["seconds"]),
            n_episodes=int(data["n_episodes"]),
        )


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
    """Fetch envs stepping at once (rows of each policy call)."""
    n_workers: int = 1
    """Sub-envs (worker processes when async) of the vector env."""
    vectorization: str = "sync"
    """``sync`` or ``async``."""
    ope: OPEResult | None = None
    """The off-policy estimate of the same policy (an :class:`OPEResult`) when the
    run scores with FQE; ``None`` otherwise. With ``evaluation: none`` the episode arrays are empty."""

    @property
    def has_episodes(self) -> bool:
        """Whether the policy ran in the env (``False``: off-policy evaluation only)."""
        return self.episode_rewards.size > 0

    @property
    def n_seeds(self) -> int:
        return len(self.seeds)

    @property
    def n_episodes(self) -> int:
        """Episodes per seed."""
        return int(self.episode_rewards.shape[1]) if self.episode_rewards.ndim == 2 else 0

    @property
    def per_seed(self) -> npt.NDArray[np.float64]:
        """Mean episode reward of each seed."""
        if not self.has_episodes:
            return np.zeros(0, dtype=np.float64)
        return np.asarray(self.episode_rewards.mean(axis=1), dtype=np.float64)

    @property
    def reward_mean(self) -> float:
        """Mean of the per-seed means (Appendix A.3); NaN without env episodes."""
        return float(self.per_seed.mean()) if self.has_episodes else float("nan")

    @property
    def reward_std(self) -> float:
        """Standard deviation (``ddof=0``) of the per-seed means (Appendix A.3)."""
        return float(self.per_seed.std()) if self.has_episodes else float("nan")

    @property
    def success_rate(self) -> float:
        return float(self.episode_success.mean()) if self.has_episodes else float("nan")

    @property
    def length_mean(self) -> float:
        return float(self.episode_lengths.mean()) if self.has_episodes else float("nan")

    @property
    def env_steps(self) -> int:
        return int(self.episode_lengths.sum())

    def metrics(self) -> dict[str, float]:
        """Namespaced scalars (``eval/…``, ``ope/…``) for ledgers, loggers and reports."""
        out: dict[str, float] = {}
        if self.has_episodes:
            out.update(
                {
                    "eval/reward_mean": self.reward_mean,
                    "eval/reward_std": self.reward_std,
                    "eval/success_rate": self.success_rate,
                    "eval/length_mean": self.length_mean,
                    "eval/seconds": self.seconds,
                }
            )
        if self.ope is not None:
            out.update(self.ope.metrics())
        return out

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
            "n_workers": self.n_workers,
            "vectorization": self.vectorization,
            "ope": None if self.ope is None else self.ope.to_dict(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EvaluationResult:
        ope = data.get("ope")
        return cls(
            ope=None if ope is None else OPEResult.from_dict(ope),
            task=str(data["task"]),
            seeds=tuple(int(s) for s in data["seeds"]),
            episode_rewards=_rows(data["episode_rewards"], np.float64, len(data["seeds"])),
            episode_lengths=_rows(data["episode_lengths"], np.int64, len(data["seeds"])),
            episode_success=_rows(data["episode_success"], np.bool_, len(data["seeds"])),
            seconds=float(data.get("seconds", 0.0)),
            n_envs=int(data.get("n_envs", 1)),
            n_workers=int(data.get("n_workers", 1)),
            vectorization=str(data.get("vectorization", "sync")),
        )


def _rows(values: Any, dtype: Any, n_seeds: int) -> npt.NDArray[Any]:
    """A per-seed array back from JSON; ``(0, 0)`` when the evaluation ran no env episodes."""
    arr = np.asarray(values, dtype=dtype)
    return arr.reshape(0, 0) if n_seeds == 0 else arr.reshape(n_seeds, -1)


def _episode_batch_env_class() -> type:
    import gymnasium as gym

    class EpisodeBatchEnv(gym.Env):  # type: ignore[misc,type-arg]
        """A block of Fetch envs in one process, running this worker's queue of episodes.

        Observations are the flat states of the block, ``(n_envs, state_size)``; actions
        ``(n_envs, action_size)``. ``reset(options={"episodes": [(index, reset_seed), ...]})``
        takes this worker's share (every ``n_workers``-th pair from ``worker``) and starts one
        episode per env. ``step`` steps every busy env; an env whose episode ends
        (:func:`~autorl.data.episode_end`, exactly as in data collection) records it and
        resets for the next queued episode at once; with the queue empty the env idles. The
        vector env never sees an episode end (``terminated``/``truncated`` stay false, so no
        autoreset); ``info["idle"]`` turns true once every env is idle, ``info["episode"]``
        holds each env's current episode index (−1: idle), and :meth:`episode_results`
        returns ``{index: (return, length, success)}``.
        """

        def __init__(self, task: str, n_envs: int, worker: int, n_workers: int) -> None:
            spec = self._task = resolve_task(task)
            self._envs = [make_env(spec) for _ in range(n_envs)]
            self._worker, self._n_workers = worker, n_workers
            self._max_steps = spec.max_episode_steps
            size, act = spec.state_size, spec.action_size
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (n_envs, size), np.float32)
            self.action_space = gym.spaces.Box(-1.0, 1.0, (n_envs, act), np.float32)
            self._obs = np.zeros((n_envs, size), np.float32)
            self._episode = np.full(n_envs, -1, np.int64)
            self._t = np.zeros(n_envs, np.int64)
            self._return = np.zeros(n_envs, np.float64)
            self._queue: list[tuple[int, int]] = []
            self._results: dict[int, tuple[float, int, bool]] = {}

        def _start(self, i: int) -> None:
            if not self._queue:
                self._episode[i] = -1
                return
            index, seed = self._queue.pop()
            obs, _ = self._envs[i].reset(seed=seed)
            self._obs[i] = flatten_for(self._task, obs)
            self._episode[i], self._t[i], self._return[i] = index, 0, 0.0

        def reset(
            self, *, seed: int | None = None, options: dict[str, Any] | None = None
        ) -> tuple[npt.NDArray[np.float32], dict[str, Any]]:
            episodes = (options or {}).get("episodes", [])
            self._queue = [tuple(e) for e in episodes[self._worker :: self._n_workers]][::-1]  # type: ignore[misc]
            self._results = {}
            for i in range(len(self._envs)):
                self._start(i)
            return self._obs.copy(), {"idle": bool((self._episode < 0).all()), "episode": self._episode.copy()}

        def step(
            self, action: npt.NDArray[np.float32]
        ) -> tuple[npt.NDArray[np.float32], float, bool, bool, dict[str, Any]]:
            for i in np.flatnonzero(self._episode >= 0):
                obs, reward, terminated, truncated, info = self._envs[i].step(action[i])
                self._t[i] += 1
                self._return[i] += float(reward)
                self._obs[i] = flatten_for(self._task, obs)
                end = task_episode_end(
                    self._task, info, steps=int(self._t[i]), terminated=terminated, truncated=truncated
                )
                if end.done:
                    # Fetch: success ends the episode (terminal); elsewhere the env's own is_success, if any
                    success = end.terminal if self._task.episode_rule == "success" else bool(info.get("is_success", 0))
                    self._results[int(self._episode[i])] = (float(self._return[i]), int(self._t[i]), success)
                    self._start(int(i))
            info = {"idle": bool((self._episode < 0).all()), "episode": self._episode.copy()}
            return self._obs.copy(), 0.0, False, False, info

        def episode_results(self) -> dict[int, tuple[float, int, bool]]:
            return dict(self._results)

        def close(self) -> None:
            for env in self._envs:
                env.close()

    return EpisodeBatchEnv


class _BatchFactory:
    """Picklable ``env_fn`` for worker ``worker`` (AsyncVectorEnv may pickle it)."""

    def __init__(self, task: str, n_envs: int, worker: int, n_workers: int) -> None:
        self.args = (task, n_envs, worker, n_workers)

    def __call__(self) -> Any:
        from autorl._quiet import quiet

        quiet()  # an AsyncVectorEnv worker under spawn/forkserver imports gymnasium-robotics afresh
        return _episode_batch_env_class()(*self.args)


class PolicyEvaluator:
    """Evaluates policies on one task with a vector env that lives across calls.

    Creating the envs costs ≈0.13 s each (spread over the workers), so a training run builds
    one evaluator and reuses it for every periodic evaluation (and a study worker may reuse it
    across trials). Use as a context manager or call :meth:`close`.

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
        task: str | Task,
        config: EvaluationConfig | None = None,
        *,
        context: str | None = None,
        members: int = 1,
    ) -> None:
        """Args:
        task: short name, Gymnasium id, or :class:`~autorl.data.FetchTask`.
        config: seeds, episodes and vectorisation (default: 10 × 10, auto).
        context: multiprocessing start method of the async workers; default ``fork`` where
            the platform has it. Workers only run the MuJoCo env loop (no torch, no database
            handles), and ``fork`` starts one in ≈0.1 s of CPU, whereas ``forkserver`` and
            ``spawn`` re-import the parent's ``__main__`` in every worker (measured ≈1.9 s of
            CPU per worker when ``__main__`` imports torch and d3rlpy). Pass ``"forkserver"``
            for a parent whose threads could hold locks a forked worker needs.
        members: policies evaluated together by :meth:`evaluate_members` (sizes the envs for
            ``members × n_total`` episodes).
        """
        self.task = resolve_task(task)
        self.config = config or EvaluationConfig()
        total = self.config.n_total * max(1, int(members))
        mode = self.config.vectorization
        cores = usable_cores()
        if mode == "auto":
            mode = "async" if cores > 1 and (self.config.n_workers or cores) > 1 and total > 1 else "sync"
        self.vectorization = mode
        workers = 1 if mode == "sync" else min(self.config.n_workers or cores, total)
        n = min(self.config.n_envs or default_n_envs(total, workers), total)
        self.n_workers = max(1, min(workers, n))
        self.envs_per_worker = -(-n // self.n_workers)
        self.n_envs = self.envs_per_worker * self.n_workers
        if context is None and "fork" in mp.get_all_start_methods():
            context = "fork"
        self._context = context
        self._venv: Any = None

    def _ensure_env(self) -> Any:
        if self._venv is None:
            import gymnasium as gym

            fns = [
                _BatchFactory(self.task.name, self.envs_per_worker, w, self.n_workers) for w in range(self.n_workers)
            ]
            if self.vectorization == "async":
                with warnings.catch_warnings():
                    # Python ≥ 3.12 warns on fork() in a multi-threaded process (torch's pool);
                    # the workers never touch torch (see ``context`` in __init__)
                    warnings.filterwarnings("ignore", message=r".*fork\(\).*", category=DeprecationWarning)
                    self._venv = gym.vector.AsyncVectorEnv(fns, shared_memory=True, copy=False, context=self._context)
            else:
                self._venv = gym.vector.SyncVectorEnv(fns, copy=False)
        return self._venv

    def evaluate(self, policy: ActFn) -> EvaluationResult:
        """Run every episode of the protocol with ``policy`` (one batched call per vector step).

        Actions are clipped to the action space ``[-1, 1]`` before stepping (the same for the
        decoupled and the coupled PLAS, and what the Fetch env itself does).
        """
        return self.evaluate_members(lambda obs, _members: policy(obs), 1)[0]

    def evaluate_members(self, policy: MemberActFn, n_members: int) -> list[EvaluationResult]:
        """The protocol for ``n_members`` policies at once, in the one vector env (DESIGN.md §7).

        Member ``m``'s episodes are episode indices ``m·n_total … (m + 1)·n_total − 1``, each
        with the same reset seed as the single-policy protocol, so member ``m``'s result equals
        evaluating it alone on the same seeds. ``policy(states, members)`` gets every env's
        state and the member each row belongs to (−1 for an idle env) and returns one action
        per row: one batched forward per vector step for all members.
        """
        if not isinstance(n_members, int) or n_members < 1:
            raise ValueError(f"n_members must be an integer ≥ 1, got {n_members!r}")
        start = time.perf_counter()
        cfg = self.config
        total = cfg.n_total
        venv = self._ensure_env()
        episodes = [
            (e, episode_reset_seed(cfg.seeds[(e % total) // cfg.n_episodes], e % cfg.n_episodes))
            for e in range(n_members * total)
        ]
        obs, info = venv.reset(options={"episodes": episodes})
        idle = np.asarray(info["idle"], dtype=np.bool_)
        rows = (self.n_envs, self.task.action_size)
        block = (self.n_workers, self.envs_per_worker, self.task.action_size)
        while not idle.all():
            current = np.asarray(info["episode"], dtype=np.int64).reshape(self.n_envs)
            members = np.where(current >= 0, current // total, -1)
            actions = np.asarray(policy(obs.reshape(self.n_envs, -1), members), dtype=np.float32)
            if actions.shape != rows:
                raise ValueError(f"policy returned actions of shape {actions.shape}, expected {rows}")
            obs, _, _, _, info = venv.step(np.clip(actions, -1.0, 1.0).reshape(block))
            idle = np.asarray(info["idle"], dtype=np.bool_)
        results: dict[int, tuple[float, int, bool]] = {}
        for part in venv.call("episode_results"):
            results.update(part)
        seconds = time.perf_counter() - start
        shape = (cfg.n_seeds, cfg.n_episodes)
        out = []
        for m in range(n_members):
            ids = range(m * total, (m + 1) * total)
            out.append(
                EvaluationResult(
                    task=self.task.name,
                    seeds=cfg.seeds,
                    episode_rewards=np.array([results[e][0] for e in ids], dtype=np.float64).reshape(shape),
                    episode_lengths=np.array([results[e][1] for e in ids], dtype=np.int64).reshape(shape),
                    episode_success=np.array([results[e][2] for e in ids], dtype=np.bool_).reshape(shape),
                    seconds=seconds / n_members,
                    n_envs=self.n_envs,
                    n_workers=self.n_workers,
                    vectorization=self.vectorization,
                )
            )
        return out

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
    task: str | Task,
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
