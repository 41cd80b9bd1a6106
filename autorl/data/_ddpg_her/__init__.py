"""The ``ddpg-her`` behaviour family: SB3 DDPG + HER experts and medium-experts (Section 4.2).

This module owns training the two behaviour policies of the paper's Section 4.2, "Behavior
Policy Training", and wrapping them as picklable :class:`~autorl.data.BehaviourPolicy` objects:

* **expert**: DDPG (``MultiInputPolicy``) + HER trained "until convergence (success rate >
  90%)"; here: until an evaluation's success rate is strictly greater than
  :attr:`DDPGHERConfig.target_success`;
* **medium-expert**: "saved model of 60-70% of the expert training time"; here: the checkpoint
  whose cumulative training wall time, as a fraction of the expert's, lies in [0.6, 0.7] and is
  nearest 0.65 (:func:`select_medium_checkpoint`).

Paper settings, mapped onto Stable-Baselines3 (the paper used SB3 v2.3.2; we run the pinned
2.x): ``DDPG("MultiInputPolicy", ...)`` with library-default networks (actor and critic MLPs
of [400, 300]), learning rate 3e-4,
``HerReplayBuffer(goal_selection_strategy="future", n_sampled_goal=4)``, 4 vectorised envs
(``make_vec_env(..., n_envs=4)``) and Ornstein-Uhlenbeck action noise. The paper gives no OU
scale; we use σ = 0.2 (θ = 0.15, SB3's default), the setting of the DDPG paper (Lillicrap et
al., 2016), also the noise scale of OpenAI's DDPG+HER and of the RL Zoo's old DDPG+HER FetchReach
entry (``noise_std: 0.2``). SB3 adds the noise once per step with ``dt = 1e-2``, so within a
50-step episode it is a slow drift of std ≈ σ·√(t·dt) (≈ 0.14 at the last step). Every other
hyperparameter is SB3's default except one that must change: ``learning_starts`` (SB3: 100)
is 1000, the RL Zoo's value for HER on Fetch, because HER cannot sample before the first
episode ends (4 envs × 50 steps = 200 timesteps) and SB3 raises otherwise.

Definitions that the paper leaves open, made exact here:

* **success rate**: the fraction of :attr:`~DDPGHERConfig.eval_episodes` deterministic episodes
  whose *last* step reports ``info["is_success"]`` (SB3's ``EvalCallback`` rule), on the env
  seeds ``eval_seed, eval_seed + 1, ...`` -- the same goals at every evaluation.
* **training time**: cumulative wall seconds of training sessions (environment steps, gradient
  steps, evaluations, checkpoint writes); time lost after the last resume point of an
  interrupted session is not counted. Wall time on a shared machine is noisy: set
  ``medium_basis="timesteps"`` for a reproducible medium-expert.
* **timestep**: SB3's ``num_timesteps``, i.e. environment steps summed over the 4 envs. It
  advances by ``n_envs`` per vectorised step, so a cadence (``eval_every``, ...) fires at the
  first step at or past each multiple; pick multiples of ``n_envs`` to hit them exactly.

Training and evaluation envs come from :func:`autorl.data._envs.make_env` (the -v3 reset fix),
so the agents see the same dynamics as the rollout.

Measured here (2 shared cores, torch 1 thread, DummyVecEnv): FetchReachDense with the default
config reached 0.95 evaluated success after 9,000 timesteps and 62 s of training (67 s with
start-up); the medium-expert is the 6,500-timestep checkpoint (64% of the time). On 100 fresh
episodes the expert succeeds at the last step in 97% and the medium-expert in 24%.

Layout of ``out_dir`` (everything written atomically; the manifest last)::

    manifest.json                   config, checkpoints (timesteps, wall seconds, eval success),
                                    evaluations, sessions, resume point, expert, medium-expert
    checkpoints/ckpt_0000010000.zip SB3 ``model.save`` at each checkpoint (~4 MB: weights,
                                    target nets, optimiser states; all kept)
    resume/replay_buffer_*.pkl      SB3 ``save_replay_buffer`` at the resume point (one kept;
                                    deleted once the expert is found)

A rerun with the same ``out_dir`` resumes from the resume point (saved every
``resume_every`` timesteps, on Ctrl-C, and at the cap) or, once the expert exists, trains
nothing. Ctrl-C finishes the current step, evaluates and saves, then raises
``KeyboardInterrupt``; a second Ctrl-C aborts at once. A resumed run is not bit-identical to an
uninterrupted one (fresh env episodes and noise, re-seeded with ``seed + timesteps``).

Other settings (``dataset.collect.ddpg_her`` in a spec): the paper's settings stay the default;
four fields take the agents towards OpenAI's DDPG+HER (Andrychowicz et al., 2017; Plappert et al.,
2018) where the paper's do not reach the expert: ``train_reward: sparse`` (the agents learn from
the task's sparse twin, HER's setting; the data is still recorded in the dense task),
``action_noise: normal``, ``net_arch`` and ``normalize_observations`` (``VecNormalize`` statistics
saved beside every checkpoint and applied when it acts), plus the numeric ones (``gamma``,
``tau``, ``learning_rate``, ...). The manifest records the config, so a run directory is only
resumed with the settings it was trained with.

Code layout (one job per module; this package re-exports their public names):

* :mod:`~autorl.data._ddpg_her._config`: :class:`DDPGHERConfig` and the per-task presets;
* :mod:`~autorl.data._ddpg_her._selection`: the medium-expert rule (:func:`select_medium_checkpoint`);
* :mod:`~autorl.data._ddpg_her._manifest`: the run directory's manifest and files, :class:`DDPGHERResult`;
* :mod:`~autorl.data._ddpg_her._sb3`: SB3 envs and models, loading a policy, :func:`evaluate_success`;
* :mod:`~autorl.data._ddpg_her._trainer`: the resumable training run (:func:`train_ddpg_her`);
* :mod:`~autorl.data._ddpg_her._behaviours`: :class:`SB3Behaviour` and :func:`ddpg_her_behaviours`;
* :mod:`~autorl.data._ddpg_her._trim`: a committable copy of a finished run (:func:`trim_agents`).
"""

from __future__ import annotations

from autorl.data._ddpg_her._behaviours import SB3Behaviour, ddpg_her_behaviours
from autorl.data._ddpg_her._config import DDPGHERConfig
from autorl.data._ddpg_her._manifest import MANIFEST_NAME, DDPGHERResult
from autorl.data._ddpg_her._manifest import _new_manifest as _new_manifest
from autorl.data._ddpg_her._sb3 import evaluate_success
from autorl.data._ddpg_her._selection import CheckpointRecord, MediumChoice, select_medium_checkpoint
from autorl.data._ddpg_her._trainer import _sigint_flag as _sigint_flag
from autorl.data._ddpg_her._trainer import _Trainer as _Trainer
from autorl.data._ddpg_her._trainer import train_ddpg_her
from autorl.data._ddpg_her._trim import trim_agents
from autorl.data._tasks import resolve_fetch_task

__all__ = [
    "MANIFEST_NAME",
    "CheckpointRecord",
    "DDPGHERConfig",
    "DDPGHERResult",
    "MediumChoice",
    "SB3Behaviour",
    "ddpg_her_behaviours",
    "evaluate_success",
    "select_medium_checkpoint",
    "train_ddpg_her",
    "trim_agents",
]

resolve_task = resolve_fetch_task
"""The Fetch-only resolver, under the name this package's callers use."""
