"""Off-policy evaluation: d3rlpy's Fitted Q Evaluation on held-out episodes (DESIGN.md §9).

Without a simulator a trial's signal is an estimate from data the policy never trained on:
at each evaluation :class:`OfflineEvaluator` fits a fresh ``d3rlpy.ope.FQE`` (Le et al., 2019)
for :attr:`OPEConfig.steps` updates on the held-out split (:func:`autorl.data.split_episodes`)
with the policy's actions as targets, and reports

* **value**: d3rlpy's ``InitialStateValueEstimationEvaluator`` on that FQE, i.e. the mean over
  held-out episodes of Q̂(s₀, π(s₀)) (the estimate of the policy's discounted return);
* **soft-OPC** (Irpan et al., 2019) where the held-out episodes have both successes and
  failures: the mean Q̂(s, a) over the transitions of successful held-out episodes minus the
  mean over all held-out transitions (``None`` otherwise).
  d3rlpy's ``SoftOPCEvaluator`` takes a return threshold instead of success flags, so this is
  computed here from ``FQE.predict_value``.

FQE needs of the evaluated algorithm only its greedy action (``impl.predict_best_action`` on
tensors, ``predict`` on arrays); :class:`_ActAlgo` supplies those from any batched act function,
so a stock PLAS and a member of a batched study are scored the same way. FQE's network
initialisation and sampling run under ``torch.random.fork_rng``, seeded from
:attr:`OPEConfig.seed`, so scoring leaves the training run's random stream untouched.

With a simulator too, the env evaluation runs first and the estimate is attached to its
result (``EvaluationResult.ope``), so both can be compared (``benchmarks/ope.py``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import numpy.typing as npt

from autorl._validate import number
from autorl.data import OfflineDataset
from autorl.policy._evaluate import ActFn, EvaluationResult, MemberActFn, OPEResult, PolicyEvaluator

__all__ = ["OPEConfig", "OPEResult", "OfflineEvaluator", "fqe_score"]


@dataclass(frozen=True, kw_only=True)
class OPEConfig:
    """d3rlpy FQE's settings (its defaults, except ``steps``, which d3rlpy leaves to ``fit``)."""

    steps: int = 2_000
    """FQE updates per evaluation (a fresh FQE each time)."""
    learning_rate: float = 1e-4
    n_critics: int = 1
    batch_size: int = 100
    gamma: float = 0.99
    target_update_interval: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        c = "OPEConfig"
        number(c, "steps", self.steps, integer=True, ge=1)
        number(c, "learning_rate", self.learning_rate, gt=0)
        number(c, "n_critics", self.n_critics, integer=True, ge=1)
        number(c, "batch_size", self.batch_size, integer=True, ge=1)
        number(c, "gamma", self.gamma, gt=0, le=1)
        number(c, "target_update_interval", self.target_update_interval, integer=True, ge=1)
        number(c, "seed", self.seed, integer=True, ge=0)

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class _ActImpl:
    def __init__(self, act: ActFn) -> None:
        self._act = act

    def predict_best_action(self, x: Any) -> Any:
        import torch

        a = self._act(np.asarray(x.detach().cpu().numpy(), dtype=np.float32))
        return torch.as_tensor(np.asarray(a, dtype=np.float32), device=x.device)


class _ActAlgo:
    """What ``d3rlpy.ope.FQE`` uses of the algorithm it evaluates: greedy actions, on arrays and tensors."""

    def __init__(self, act: ActFn) -> None:
        self._act = act
        self.impl = _ActImpl(act)

    def predict(self, x: npt.NDArray[Any]) -> npt.NDArray[np.float32]:
        return np.asarray(self._act(np.asarray(x, dtype=np.float32)), dtype=np.float32)


def fqe_score(act: ActFn, heldout: OfflineDataset, config: OPEConfig, *, replay: Any = None) -> OPEResult:
    """Fit a fresh FQE of ``act`` on ``heldout`` and return its estimates.

    Args:
        act: batched greedy policy (flat states → actions in [-1, 1]).
        heldout: the held-out episodes (never trained on).
        config: FQE settings.
        replay: ``heldout.to_d3rlpy()`` built once by the caller (optional).
    """
    import d3rlpy
    import torch

    from autorl._quiet import quiet

    quiet()
    t0 = time.perf_counter()
    np_state = np.random.get_state()  # noqa: NPY002 - d3rlpy samples minibatches from numpy's global generator
    data = replay if replay is not None else heldout.to_d3rlpy()
    clipped = lambda x: np.clip(np.asarray(act(x), dtype=np.float32), -1.0, 1.0)  # noqa: E731
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            np.random.seed(config.seed)  # noqa: NPY002
            fqe = d3rlpy.ope.FQE(
                algo=_ActAlgo(clipped),  # type: ignore[arg-type]
                config=d3rlpy.ope.FQEConfig(
                    learning_rate=config.learning_rate,
                    batch_size=config.batch_size,
                    gamma=config.gamma,
                    n_critics=config.n_critics,
                    target_update_interval=config.target_update_interval,
                ),
                device="cpu:0",
            )
            # fit()'s loop without its logger and experiment folders: sample, update
            fqe.create_impl((heldout.observations.shape[1],), heldout.actions.shape[1])
            for _ in range(config.steps):
                fqe.update(data.sample_transition_batch(config.batch_size))
            value, soft = _estimates(fqe, data, heldout)
    finally:
        np.random.set_state(np_state)  # noqa: NPY002
    return OPEResult(
        value=value, soft_opc=soft, steps=config.steps, seconds=time.perf_counter() - t0, n_episodes=heldout.n_episodes
    )


def _estimates(fqe: Any, data: Any, heldout: OfflineDataset) -> tuple[float, float | None]:
    from d3rlpy.metrics import InitialStateValueEstimationEvaluator

    value = float(InitialStateValueEstimationEvaluator()(fqe, data))
    soft: float | None = None
    if heldout.has_success:
        success = heldout.episode_success
        if success.any() and not success.all():  # it contrasts successes with the rest
            q = np.asarray(fqe.predict_value(heldout.observations, heldout.actions), dtype=np.float64)
            per_row = np.repeat(success, heldout.episode_lengths)
            soft = float(q[per_row].mean() - q.mean())
    return value, soft


class OfflineEvaluator:
    """Scores policies with FQE on held-out episodes, and in the env too when one is given.

    It has :class:`~autorl.policy.PolicyEvaluator`'s interface (``task``, ``evaluate``,
    ``evaluate_members``, ``close``), so single and batched training use it unchanged. Each
    result carries the estimate in ``EvaluationResult.ope``; without an env its episode arrays
    are empty.
    """

    def __init__(self, heldout: OfflineDataset, config: OPEConfig, *, env: PolicyEvaluator | None = None) -> None:
        self.heldout = heldout
        self.config = config
        self.env = env
        self.task = env.task if env is not None else heldout.task
        self._replay: Any = None
        self.seconds = 0.0
        """FQE seconds spent so far (the ledger's OPE cost)."""

    def _empty(self) -> EvaluationResult:
        return EvaluationResult(
            task=self.task.name,
            seeds=(),
            episode_rewards=np.zeros((0, 0), np.float64),
            episode_lengths=np.zeros((0, 0), np.int64),
            episode_success=np.zeros((0, 0), np.bool_),
        )

    def _score(self, act: ActFn) -> OPEResult:
        if self._replay is None:
            self._replay = self.heldout.to_d3rlpy()
        result = fqe_score(act, self.heldout, self.config, replay=self._replay)
        self.seconds += result.seconds
        return result

    def evaluate(self, policy: ActFn) -> EvaluationResult:
        base = self.env.evaluate(policy) if self.env is not None else self._empty()
        return _with_ope(base, self._score(policy))

    def evaluate_members(self, policy: MemberActFn, n_members: int) -> list[EvaluationResult]:
        if self.env is not None:
            bases = self.env.evaluate_members(policy, n_members)
        else:
            bases = [self._empty() for _ in range(n_members)]
        out = []
        for m, base in enumerate(bases):

            def member(x: npt.NDArray[np.float32], m: int = m) -> npt.NDArray[Any]:
                return policy(x, np.full(len(x), m, dtype=np.int64))

            out.append(_with_ope(base, self._score(member)))
        return out

    def close(self) -> None:
        if self.env is not None:
            self.env.close()

    def __enter__(self) -> OfflineEvaluator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _with_ope(result: EvaluationResult, ope: OPEResult) -> EvaluationResult:
    from dataclasses import replace

    return replace(result, ope=ope)
