"""Policy-stage speed, measured side by side in one run.

    python benchmarks/policy.py [--task FetchReachDense] [--steps 300] [--rounds 3] [--episodes 400]

1. **Gradient steps/s** on one thread: the decoupled PLAS (frozen CVAE, clamped decoder) vs
   stock d3rlpy PLAS after its warm-up, both fed by autorl's sampler (isolates the frozen
   decoder), and stock PLAS fed by d3rlpy's own ``ReplayBuffer`` (the fully stock loop).
   Rounds alternate the variants so that machine load hits all of them alike; the median
   round is printed.
2. **100-episode evaluation** (10 seeds × 10 episodes) of one policy:
   * autorl's :class:`~autorl.policy.PolicyEvaluator` (vector env, one batched policy call per
     step; warm: the evaluator is built once per training run and reused);
   * d3rlpy's ``EnvironmentEvaluator`` over the *same* 100 episodes (an env wrapper replays
     the same reset seeds, flattens the dict observation as concat(observation,
     achieved_goal, desired_goal) and applies the same success rule);
   * bare env stepping of those episodes — same reset seeds, replaying the very actions the
     policy took (recorded in the d3rlpy run), no policy — in one process per core (warm pool).
   Aims: ≥ 2× faster than d3rlpy's evaluator, within 15% of bare stepping. Wall time depends
   on what else runs on the machine; CPU seconds (all processes involved) do not, and show the
   work each variant adds over bare stepping.

The policy is the decoupled PLAS after ``--train-steps`` steps on a scripted dataset (so
episode lengths are realistic); its CVAE is the latent stage's ``fit_cvae``.

3. ``--quality`` (slow, minutes): on the same scripted dataset, the 10 × 10 evaluation reward
   of a uniform random policy, the dataset's mean episode return, the decoupled PLAS
   (CVAE: ``fit_cvae`` for ``--cvae-steps`` on the distilled top-50% D′; policy on D_full for
   ``--policy-steps``) and the coupled baseline at equal policy steps (warm-up = the same
   CVAE steps, on D_full) and at equal total steps (warm-up 50%).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import time
from typing import Any

import numpy as np

from autorl.data import (
    MIN_SUCCESS_STEPS,
    OfflineDataset,
    collect_dataset,
    flatten_observation,
    make_env,
    resolve_task,
    scripted_behaviours,
)
from autorl.policy import (
    CoupledCVAEConfig,
    EvaluationConfig,
    PLASLearner,
    PolicyConfig,
    PolicyEvaluator,
    TransitionSampler,
    build_coupled,
    build_decoupled,
    episode_reset_seed,
)


# -- 1. gradient steps/s ---------------------------------------------------------------------
def _rate(learner: PLASLearner, next_batch: Any, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        learner.update(next_batch())
    return n / (time.perf_counter() - t0)


def bench_updates(ds: OfflineDataset, artifact: Any, *, steps: int, rounds: int) -> None:
    import torch

    torch.set_num_threads(1)
    config = PolicyConfig()
    obs, act = ds.observations.shape[1], ds.actions.shape[1]
    decoupled = build_decoupled(config, artifact, observation_size=obs, action_size=act)
    warm = 20
    stock = build_coupled(
        config, CoupledCVAEConfig(warmup_steps=warm), observation_size=obs, action_size=act, total_steps=10**9
    )
    stock_rb = build_coupled(
        config, CoupledCVAEConfig(warmup_steps=warm), observation_size=obs, action_size=act, total_steps=10**9
    )
    sampler = TransitionSampler(ds, batch_size=config.batch_size, rng=np.random.default_rng(0))

    buffer = ds.to_d3rlpy()  # an MDPDataset is a d3rlpy ReplayBuffer
    for _ in range(warm):  # finish the stock warm-ups, then compare policy steps only
        stock.update(sampler.sample())
        stock_rb.update(buffer.sample_transition_batch(config.batch_size))
    for learner in (decoupled, stock, stock_rb):  # first steps allocate; keep them out of the timing
        _rate(learner, sampler.sample, 10)
    results: dict[str, list[float]] = {"decoupled": [], "stock": [], "stock_rb": []}
    for _ in range(rounds):
        results["decoupled"].append(_rate(decoupled, sampler.sample, steps))
        results["stock"].append(_rate(stock, sampler.sample, steps))
        results["stock_rb"].append(_rate(stock_rb, lambda: buffer.sample_transition_batch(config.batch_size), steps))
    med = {k: statistics.median(v) for k, v in results.items()}
    print(f"[updates] {steps} steps × {rounds} rounds, 1 thread, batch {config.batch_size}, d3rlpy default networks")
    print(f"  decoupled PLAS (frozen CVAE), autorl sampler : {med['decoupled']:7.1f} steps/s  {results['decoupled']}")
    print(f"  stock PLAS after warm-up, autorl sampler     : {med['stock']:7.1f} steps/s  {results['stock']}")
    print(f"  stock PLAS after warm-up, d3rlpy ReplayBuffer: {med['stock_rb']:7.1f} steps/s  {results['stock_rb']}")
    print(
        f"  ratio decoupled/stock (same sampler) = {med['decoupled'] / med['stock']:.2f}; "
        f"decoupled/fully-stock = {med['decoupled'] / med['stock_rb']:.2f}"
    )


# -- 2. evaluation ---------------------------------------------------------------------------
def _d3rlpy_env(task: str, seeds: list[int]) -> Any:
    """A flat-observation env that replays ``seeds`` and ends episodes like the dataset does."""
    import gymnasium as gym

    class Replay(gym.Wrapper):  # type: ignore[misc,type-arg]
        def __init__(self, env: Any) -> None:
            super().__init__(env)
            self._seeds = list(seeds)
            self._t = 0
            self.episodes: list[tuple[int, list[np.ndarray]]] = []
            inner = env.observation_space
            size = sum(inner[k].shape[0] for k in ("observation", "achieved_goal", "desired_goal"))
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (size,), np.float32)

        def reset(self, *, seed: int | None = None, options: Any = None) -> Any:
            self._t = 0
            seed = self._seeds.pop(0)
            self.episodes.append((seed, []))
            obs, info = self.env.reset(seed=seed)
            return flatten_observation(obs), info

        def step(self, action: Any) -> Any:
            action = np.clip(action, -1.0, 1.0).astype(np.float32)
            self.episodes[-1][1].append(action)  # replayed by the bare-stepping baseline
            obs, r, term, trunc, info = self.env.step(action)
            self._t += 1
            if bool(info.get("is_success", 0.0)) and self._t >= MIN_SUCCESS_STEPS:
                term, trunc = True, False
            return flatten_observation(obs), r, term, trunc, info

    return Replay(make_env(task))


_POOL_ENV: dict[str, Any] = {}


def _bare(args: tuple[str, list[tuple[int, list[np.ndarray]]]]) -> int:
    """Replay recorded actions: the episodes' exact physics, no policy, no bookkeeping."""
    task, episodes = args
    env = _POOL_ENV.get(task)
    if env is None:
        env = _POOL_ENV[task] = make_env(task)
    n = 0
    for seed, actions in episodes:
        env.reset(seed=seed)
        for action in actions:
            env.step(action)
            n += 1
    return n


def _cpu_seconds(pids: list[int]) -> float:
    """utime + stime of processes (Linux /proc): load-independent work done."""
    import os

    total = 0
    for pid in pids:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        total += int(fields[11]) + int(fields[12])
    return total / os.sysconf("SC_CLK_TCK")


def bench_evaluation(task: str, learner: PLASLearner, *, n_envs: list[int]) -> None:
    import d3rlpy

    from autorl.policy import default_n_envs, usable_cores

    cores = usable_cores()
    default = default_n_envs(100, cores)
    print(f"[evaluation] {task}, 10 seeds × 10 episodes, {cores} cores; wall s (and CPU s of all processes)")
    variants = [(f"async n_envs={n}", EvaluationConfig(n_envs=n, vectorization="async")) for n in n_envs]
    variants.append((f"sync  n_envs={default}", EvaluationConfig(n_envs=default, vectorization="sync")))
    timings: dict[str, tuple[float, float]] = {}
    result = None
    for label, cfg in variants:
        ev = PolicyEvaluator(task, cfg)
        t0 = time.perf_counter()
        first = ev.evaluate(learner.predict)
        cold = time.perf_counter() - t0
        pids = [p.pid for p in getattr(ev._venv, "processes", [])]
        best: tuple[float, float] | None = None
        for _ in range(2):
            c0, p0, t0 = _cpu_seconds(pids), time.process_time(), time.perf_counter()
            result = ev.evaluate(learner.predict)
            wall = time.perf_counter() - t0
            cpu = _cpu_seconds(pids) - c0 + time.process_time() - p0
            best = (wall, cpu) if best is None or wall < best[0] else best
        ev.close()
        assert best is not None and result is not None
        assert np.array_equal(first.episode_lengths, result.episode_lengths)
        timings[label] = best
        print(
            f"  autorl {label:16s} ({result.n_workers} workers): {best[0]:6.2f}s ({best[1]:5.2f} CPU s); "
            f"first call {cold:.2f}s incl. env creation; reward {result.reward_mean:.3f} ± {result.reward_std:.3f}, "
            f"{result.env_steps} env steps"
        )
    assert result is not None
    cfg = EvaluationConfig()
    seeds = [episode_reset_seed(s, j) for s in cfg.seeds for j in range(cfg.n_episodes)]

    env = _d3rlpy_env(task, seeds)
    evaluator = d3rlpy.metrics.EnvironmentEvaluator(env, n_trials=len(seeds))
    p0, t0 = time.process_time(), time.perf_counter()
    d3_mean = evaluator(learner.algo, dataset=None)
    d3, d3_cpu = time.perf_counter() - t0, time.process_time() - p0
    print(f"  d3rlpy EnvironmentEvaluator, same 100 episodes: {d3:6.2f}s ({d3_cpu:5.2f} CPU s); reward {d3_mean:.3f}")

    replay = env.episodes
    d3_steps = sum(len(a) for _, a in replay)
    print(f"    (d3rlpy ran {d3_steps} env steps; autorl {result.env_steps})")
    chunks = [(task, replay[k::cores]) for k in range(cores)]
    with mp.get_context("fork").Pool(cores) as pool:
        pool.map(_bare, [(task, [(0, [np.zeros(4, np.float32)] * 5)])] * cores)  # start workers, build envs
        pids = [p.pid for p in pool._pool]  # type: ignore[attr-defined]
        c0, t0 = _cpu_seconds(pids), time.perf_counter()
        n_steps = sum(pool.map(_bare, chunks))
        bare, bare_cpu = time.perf_counter() - t0, _cpu_seconds(pids) - c0
    print(f"  bare env stepping, {cores} processes, no policy : {bare:6.2f}s ({bare_cpu:5.2f} CPU s; {n_steps} steps)")
    for label, (wall, cpu) in timings.items():
        mark = "   <- default" if label == f"async n_envs={default}" else ""
        print(
            f"  {label:16s}: d3rlpy/autorl = {d3 / wall:5.2f}×   autorl/bare = {wall / bare:5.2f} wall, "
            f"{cpu / bare_cpu:5.2f} CPU{mark}"
        )


# -- 3. quality ------------------------------------------------------------------------------
def bench_quality(ds: OfflineDataset, *, cvae_steps: int, policy_steps: int, eval_every: int) -> None:
    from autorl.data import summarize_dataset
    from autorl.distill import DistillConfig, distill_dataset
    from autorl.latent import CVAEConfig, fit_cvae
    from autorl.policy import evaluate_policy, train_policy

    task = ds.metadata.task
    summary = summarize_dataset(ds)
    cfg = EvaluationConfig(n_seeds=10, n_episodes=10)

    def random_policy(x: np.ndarray) -> np.ndarray:
        return rng.uniform(-1.0, 1.0, size=(len(x), 4)).astype(np.float32)

    rng = np.random.default_rng(0)
    rand = evaluate_policy(random_policy, task=task, config=cfg)
    subset = distill_dataset(ds, DistillConfig(alpha=0.5, k=min(2000, ds.n_transitions // 10)), progress=False)
    t0 = time.perf_counter()
    artifact = fit_cvae(subset.dataset, CVAEConfig(fixed_steps=cvae_steps), progress=False)
    cvae_seconds = time.perf_counter() - t0
    print(
        f"[quality] {task}: {ds.n_episodes} scripted episodes (success {summary.success_rate:.2f}); "
        f"D′ = top {subset.n_selected} episodes; CVAE {cvae_steps} steps on D′ in {cvae_seconds:.0f}s"
    )

    def line(name: str, mean: float, std: float | None, success: float | None, extra: str = "") -> None:
        pm = f" ± {std:6.3f}" if std is not None else " " * 9
        sr = f"  success {success:4.2f}" if success is not None else ""
        print(f"  {name:48s} {mean:8.3f}{pm}{sr}{extra}")

    line("random policy (uniform actions)", rand.reward_mean, rand.reward_std, rand.success_rate)
    line("dataset mean episode return", summary.return_mean, None, summary.success_rate)
    with PolicyEvaluator(task, cfg) as ev:
        runs = [
            (f"decoupled PLAS, {policy_steps} policy steps", artifact, policy_steps),
            (
                f"coupled PLAS, {cvae_steps} warm-up + {policy_steps} policy steps",
                CoupledCVAEConfig(warmup_steps=cvae_steps),
                cvae_steps + policy_steps,
            ),
            (
                f"coupled PLAS, {policy_steps} steps (50% warm-up)",
                CoupledCVAEConfig(),
                policy_steps,
            ),
        ]
        for name, latent, steps in runs:
            r = train_policy(ds, latent=latent, steps=steps, eval_every=eval_every, evaluator=ev, seed=0)
            assert r.final_eval is not None
            history = ", ".join(f"{e.policy_step}:{e.result.reward_mean:.2f}" for e in r.evaluations)
            line(
                name,
                r.final_eval.reward_mean,
                r.final_eval.reward_std,
                r.final_eval.success_rate,
                f"  ({r.policy_seconds + r.warmup_seconds:.0f}s train; history {history})",
            )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--task", default="FetchReachDense")
    p.add_argument("--episodes", type=int, default=400, help="scripted dataset size")
    p.add_argument("--cvae-steps", type=int, default=2000)
    p.add_argument("--train-steps", type=int, default=1000, help="policy steps before the evaluation benchmark")
    p.add_argument("--steps", type=int, default=300, help="timed gradient steps per variant per round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--n-envs", default="2,10,20,50", help="async env counts to time (comma-separated)")
    p.add_argument("--quality", action="store_true", help="also run the (slow) reward comparison")
    p.add_argument("--no-speed", action="store_true", help="skip sections 1 and 2")
    p.add_argument("--no-updates", action="store_true", help="skip section 1")
    p.add_argument("--policy-steps", type=int, default=3000, help="quality: policy steps")
    p.add_argument("--eval-every", type=int, default=1000, help="quality: evaluation interval")
    a = p.parse_args()

    import torch

    from autorl.latent import CVAEConfig, fit_cvae

    torch.set_num_threads(1)
    task = resolve_task(a.task).name
    t0 = time.perf_counter()
    ds = collect_dataset(
        task=task,
        behaviours=scripted_behaviours(task),
        n_episodes=a.episodes,
        behaviour_policy="scripted",
        progress=False,
    )
    print(f"setup: {ds.n_episodes} scripted episodes, {ds.n_transitions} transitions")
    if not a.no_speed:
        artifact = fit_cvae(ds, CVAEConfig(fixed_steps=a.cvae_steps), progress=False)
        print(f"setup: CVAE {a.cvae_steps} steps; {time.perf_counter() - t0:.1f}s")
        if not a.no_updates:
            bench_updates(ds, artifact, steps=a.steps, rounds=a.rounds)
        obs, act = ds.observations.shape[1], ds.actions.shape[1]
        learner = build_decoupled(PolicyConfig(), artifact, observation_size=obs, action_size=act)
        sampler = TransitionSampler(ds, batch_size=100, rng=np.random.default_rng(1))
        for _ in range(a.train_steps):
            learner.update(sampler.sample())
        bench_evaluation(task, learner, n_envs=[int(x) for x in a.n_envs.split(",")])
    if a.quality:
        bench_quality(ds, cvae_steps=a.cvae_steps, policy_steps=a.policy_steps, eval_every=a.eval_every)


if __name__ == "__main__":
    main()
