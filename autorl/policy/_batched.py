"""K PLAS members trained as one vectorised model on frozen decoders (DESIGN.md §7).

Once the CVAE is frozen, K policy/critic trials differ only in their actor and critic weights
and hyperparameters, so they can train as one model. :class:`BatchedPLAS` keeps every member's
actor, critics (``n_critics`` each) and their targets as rows of flat parameter buffers with a
leading member axis (``(K, P)`` for the actor, ``(K, n_critics, P)`` for the critics); each
layer is a view into its buffer and every linear layer is one batched matmul (``baddbmm``) over
all members (and critics). The frozen decoders are stacked the same way (members may share
one artifact or use different ones of the same architecture, e.g. trials that searched δ or
α), so the decoder runs once, as one batched matmul per layer, on all K × B latent actions.
Each member has its own torch Adam/AdamW over its dense row of the buffers (its learning
rate, betas, eps, weight decay and step count; gradient-norm clipping per member as d3rlpy's
``OptimizerWrapper`` does), fused into one kernel per row where the device has it.

**The update is d3rlpy 2.8.1 PLAS's** (``d3rlpy/algos/qlearning/torch/plas_impl.py`` and
``ddpg_impl.py``), step for step, per member k:

1. critic: ``a' = D(s', 2·tanh(π'_k(s')))``, target ``q' = λ_k·min_i Q'_ki(s', a') +
   (1 − λ_k)·max_i Q'_ki(s', a')``, ``y = r + γ_k·q'·(1 − terminal)``, loss
   ``Σ_i mean_b (Q_ki(s, a) − y)²`` (d3rlpy sums the critics' mean squared errors), one Adam step
   (after clipping the critics' joint gradient norm, as ``OptimizerWrapper`` does);
2. actor: ``a = D(s, 2·tanh(π_k(s)))``, loss ``−mean_b Q_k0(s, a)`` (the first critic only,
   ``compute_expected_q(…, "none")[0]``), one Adam step on the actor alone;
3. targets: ``π' ← (1 − τ_k)·π' + τ_k·π``, then the critics' targets the same way.

D is the member's artifact's decoder (d3rlpy's ``VAEDecoder``: ``_encoder`` MLP over
``concat(s, z)`` then ``_fc``, unsquashed), frozen and clamped to the action space (quirk 1 of
:mod:`autorl.policy._d3rlpy`); its gradient reaches the actor through its input only.

**Members are independent.** Each draws its minibatch indices from its own
``numpy.random.Generator`` exactly as :class:`~autorl.policy._d3rlpy.TransitionSampler` does
(``rng.integers(0, n, size=B)``), its weights start from the d3rlpy PLAS that its seed builds,
and no op mixes members, so member k's trajectory does not depend on who else is in the batch
(tested: member i of K = 4 equals a K = 1 run with its hyperparameters and stream; K = 1 equals
d3rlpy's decoupled PLAS from the same weights on the same minibatches). Members must agree on
the architecture and batch size (:func:`batch_group`); a study groups trials by it.

**Precision.** ``precision="bf16"`` runs the forward and backward passes in bfloat16
(AMX tiles or AVX-512-BF16 on a CPU, tensor cores on a GPU) on bf16 copies of the weights, refreshed from
the fp32 masters once per use (one cast per buffer, not per layer as ``torch.autocast`` would);
gradients land in fp32 buffers, the optimisers, their state and the losses are fp32.
Equivalence is defined in fp32. ``precision="auto"`` takes bf16 only where the hardware runs it
natively (:func:`~autorl.policy._precision.resolve_precision`): on a CPU with neither AMX nor AVX-512-BF16 it is slower
than fp32.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from autorl.errors import TrainingError
from autorl.policy._config import PolicyConfig
from autorl.policy._precision import Precision, PrecisionChoice, resolve_precision
from autorl.policy._stacked import (
    StackedLinear,
    flat_views,
    layout_size,
    mlp_layout,
    stacked_mlp,
    torch_cat,
    write_state,
)

if TYPE_CHECKING:
    import torch

    from autorl.data import OfflineDataset
    from autorl.latent import CVAEArchitecture, CVAEArtifact
    from autorl.policy._d3rlpy import PLASLearner

__all__ = [
    "GROUP_FIELDS",
    "BatchedPLAS",
    "MemberLosses",
    "Precision",
    "PrecisionChoice",
    "batch_group",
    "resolve_precision",
]

GROUP_FIELDS = (
    "batch_size",
    "n_critics",
    "actor_hidden_size",
    "actor_hidden_layers",
    "critic_hidden_size",
    "critic_hidden_layers",
    "activation",
    "critic_layer_norm",
    "optimizer",
)
""":class:`PolicyConfig` fields K members must share (shapes, batch size, optimiser family)."""


_ACTIVATIONS = ("relu", "tanh", "swish", "gelu", "none")
"""Activations the stacked MLPs implement (d3rlpy's ``create_activation`` names but ``geglu``)."""


def batch_group(config: PolicyConfig) -> tuple[Any, ...]:
    """The key trials are grouped by: members of one batch must have equal keys."""
    return tuple(getattr(config, f) for f in GROUP_FIELDS)


@dataclass(frozen=True, kw_only=True)
class MemberLosses:
    """One update's losses, one entry per slot (NaN for empty slots)."""

    critic: npt.NDArray[np.float64]
    actor: npt.NDArray[np.float64]


class BatchedPLAS:
    """K decoupled PLAS members on one frozen decoder, trained by one vectorised update.

    Args:
        dataset: D_full (the policy always trains on it, Section 4.3).
        architecture: the CVAE architecture every member's artifact has (the decoders are
            stacked, so their shapes must agree).
        group: a :class:`PolicyConfig` with the shared fields (:data:`GROUP_FIELDS`).
        slots: K, the number of members trained at once.
        device: torch device.
        precision: ``fp32``, ``bf16`` (bf16 compute copies, fp32 master weights) or ``auto``
            (:func:`resolve_precision`); :attr:`precision` holds the one in use.

    Members are placed with :meth:`set_member` and removed with :meth:`clear_member`. An update
    computes the slots up to the last occupied one (:attr:`extent`): an empty slot below it costs
    compute but is never stepped, the slots past it cost nothing.
    """

    def __init__(
        self,
        dataset: OfflineDataset,
        *,
        architecture: CVAEArchitecture,
        group: PolicyConfig,
        slots: int,
        device: str = "cpu",
        precision: PrecisionChoice = "fp32",
    ) -> None:
        import torch

        if not isinstance(slots, int) or slots < 1:
            raise TrainingError(f"slots must be an integer ≥ 1, got {slots!r}")
        self.group = group
        self.slots = slots
        self.device = torch.device(device)
        self.precision: Precision = resolve_precision(precision, device)
        self.observation_size, self.action_size = int(dataset.observations.shape[1]), int(dataset.actions.shape[1])
        if (architecture.observation_size, architecture.action_size) != (self.observation_size, self.action_size):
            raise TrainingError(
                f"CVAE architecture {architecture.to_dict()} does not fit the dataset "
                f"(state {self.observation_size}, action {self.action_size})"
            )
        if architecture.activation not in _ACTIVATIONS:
            raise TrainingError(
                f"batched training supports decoder activations {', '.join(_ACTIVATIONS)}, not {architecture.activation!r}"
            )
        self.architecture = architecture
        obs = np.ascontiguousarray(dataset.observations, dtype=np.float32)
        n = obs.shape[0]
        ends = dataset.episode_ends
        next_obs = np.empty_like(obs)
        next_obs[:-1] = obs[1:]
        next_obs[ends - 1] = dataset.final_observations  # as TransitionSampler: true final states

        def t(a: Any) -> torch.Tensor:
            return torch.as_tensor(np.ascontiguousarray(a, dtype=np.float32), device=self.device)

        self._obs, self._next_obs = t(obs), t(next_obs)
        self._actions = t(dataset.actions)
        self._rewards = t(np.asarray(dataset.rewards).reshape(-1, 1))
        self._terminals = t(np.asarray(dataset.terminals).reshape(-1, 1))
        self._n = n
        self.latent_size = architecture.latent_size
        g = group
        # PLAS's actor outputs the latent (2 × action size), squashed to [-2, 2] by 2·tanh
        self.actor_layout = mlp_layout(
            self.observation_size, g.actor_hidden_units, self.latent_size, encoder="_encoder", layer_norm=False
        )
        self.critic_layout = mlp_layout(
            self.observation_size + self.action_size,
            g.critic_hidden_units,
            1,
            encoder="_encoder",
            layer_norm=g.critic_layer_norm,
        )
        self.decoder_layout = mlp_layout(
            self.observation_size + self.latent_size,
            architecture.hidden_units,
            self.action_size,
            encoder="_encoder",
            layer_norm=False,
        )
        k, c = slots, g.n_critics

        def zeros(*shape: int) -> torch.Tensor:
            return torch.zeros(shape, device=self.device)

        self.decoder = zeros(k, layout_size(self.decoder_layout))  # frozen: no gradient, no optimiser
        self.actor = zeros(k, layout_size(self.actor_layout))
        self.critic = zeros(k, c, layout_size(self.critic_layout))
        self.targ_actor = torch.zeros_like(self.actor)
        self.targ_critic = torch.zeros_like(self.critic)
        self._actor_grad = torch.zeros_like(self.actor)
        self._critic_grad = torch.zeros_like(self.critic)
        # compute weights, one tensor per layer parameter: in fp32 views into the master buffers
        # (no copies); in bf16 contiguous bf16 copies, refreshed from the masters once per use
        # (one multi-tensor cast per network, not one per layer and forward pass as autocast does,
        # and contiguous so that oneDNN's bf16 batched matmul needs no further copies)
        self._dtype = torch.bfloat16 if self.precision == "bf16" else torch.float32
        self._m_decoder = flat_views(self.decoder, self.decoder_layout)
        self._m_actor = flat_views(self.actor, self.actor_layout)
        self._m_critic = flat_views(self.critic.view(k * c, -1), self.critic_layout)
        self._m_first_critic = flat_views(self.critic[:, 0], self.critic_layout)
        self._m_targ_actor = flat_views(self.targ_actor, self.actor_layout)
        self._m_targ_critic = flat_views(self.targ_critic.view(k * c, -1), self.critic_layout)
        self._decoder_views = self._compute_copy(self._m_decoder)
        self._actor_views = self._compute_copy(self._m_actor)
        self._critic_views = self._compute_copy(self._m_critic)
        self._first_critic_views = self._compute_copy(self._m_first_critic)
        self._targ_actor_views = self._compute_copy(self._m_targ_actor)
        self._targ_critic_views = self._compute_copy(self._m_targ_critic)
        # autograd leaves are made per update over the occupied rows (fp32: views of the masters;
        # bf16: of the bf16 copies)
        self._actor_grad_views = flat_views(self._actor_grad, self.actor_layout)
        self._critic_grad_views = flat_views(self._critic_grad.view(k * c, -1), self.critic_layout)
        # one torch optimiser per member and network over that member's dense row of the buffer:
        # torch's own (fused where available) Adam/AdamW, with the member's hyperparameters
        self._optims: list[tuple[Any, Any] | None] = [None] * k
        # per-member hyperparameters of the update itself (K,), broadcast over trailing dims
        self._h: dict[str, torch.Tensor] = {
            name: zeros(k) for name in ("gamma", "tau", "lam", "actor_clip", "critic_clip")
        }
        self._adamw = g.optimizer == "adamw"
        self.active = np.zeros(k, dtype=bool)
        self.configs: list[PolicyConfig | None] = [None] * k
        self.artifacts: list[CVAEArtifact | None] = [None] * k
        self.seeds: list[int | None] = [None] * k
        self._rngs: list[np.random.Generator | None] = [None] * k
        self.policy_steps = np.zeros(k, dtype=np.int64)

    # -- members -------------------------------------------------------------------------------
    def set_member(
        self,
        slot: int,
        *,
        config: PolicyConfig,
        artifact: CVAEArtifact,
        seed: int,
        state: dict[str, dict[str, Any]] | None = None,
    ) -> None:
        """Place a fresh member in ``slot``: its weights, zero optimiser state, its own sampler.

        Args:
            slot: 0 … K − 1.
            config: its hyperparameters (must share :data:`GROUP_FIELDS` with the batch).
            artifact: its frozen CVAE (of the batch's architecture).
            seed: seeds its batch sampling (``np.random.default_rng(seed)``, as
                :func:`~autorl.policy.train_policy`) and, without ``state``, its initial weights
                (those of the d3rlpy PLAS ``seed`` builds).
            state: initial ``policy``/``q_funcs`` (and optionally ``targ_policy``/``targ_q_funcs``)
                ``state_dict``s in d3rlpy's key layout, instead of building them from ``seed``.
        """
        if batch_group(config) != batch_group(self.group):
            diff = [f for f in GROUP_FIELDS if getattr(config, f) != getattr(self.group, f)]
            raise TrainingError(f"member config differs from the batch in {', '.join(diff)} (see GROUP_FIELDS)")
        diff = self.architecture.differences(artifact.architecture)
        if diff:
            raise TrainingError(f"CVAE artifact {artifact.key[:12]} does not fit this batch: " + "; ".join(diff))
        self.artifacts[slot] = artifact
        import torch

        with torch.no_grad():
            write_state(self.decoder[slot], self.decoder_layout, artifact.decoder_state, "")
            self._refresh(self._decoder_views, self._m_decoder)
        if state is None:
            state = self._initial_state(config, seed)
        self.load_member_state(slot, state)
        clip = math.inf if config.clip_grad_norm is None else config.clip_grad_norm
        for name, value in (("gamma", config.gamma), ("tau", config.tau), ("lam", config.lam)):
            self._h[name][slot] = float(value)
        self._h["actor_clip"][slot] = self._h["critic_clip"][slot] = float(clip)
        self._optims[slot] = (
            self._optimizer(self.actor[slot], self._actor_grad[slot], config.actor_learning_rate, config, actor=True),
            self._optimizer(
                self.critic[slot], self._critic_grad[slot], config.critic_learning_rate, config, actor=False
            ),
        )
        self.active[slot] = True
        self.configs[slot] = config
        self.seeds[slot] = seed
        self._rngs[slot] = np.random.default_rng(seed)
        self.policy_steps[slot] = 0

    def _optimizer(self, row: torch.Tensor, grad: torch.Tensor, lr: float, config: PolicyConfig, *, actor: bool) -> Any:
        import torch

        row.grad = grad  # the member's dense row of the gradient buffer
        cls = torch.optim.AdamW if self._adamw else torch.optim.Adam
        kwargs: dict[str, Any] = {
            "lr": lr,
            "betas": (config.adam_beta1, config.adam_beta2),
            "eps": config.adam_eps,
            "weight_decay": config.actor_weight_decay if actor else config.critic_weight_decay,
        }
        try:
            return cls([row], fused=True, **kwargs)
        except (RuntimeError, TypeError):  # a device without a fused kernel
            return cls([row], **kwargs)

    def clear_member(self, slot: int) -> None:
        """Empty ``slot`` (its member is done, pruned or failed)."""
        self.active[slot] = False
        self._optims[slot] = None
        self.configs[slot] = None
        self._rngs[slot] = None

    def free_slots(self) -> list[int]:
        return [int(i) for i in np.flatnonzero(~self.active)]

    def _initial_state(self, config: PolicyConfig, seed: int) -> dict[str, dict[str, Any]]:
        """The actor/critic weights d3rlpy's PLAS initialises from ``seed`` (so a member equals that run)."""
        from autorl.policy._d3rlpy import build_plas

        learner = build_plas(
            config, mode="decoupled", architecture=self.architecture, seed=seed, device=str(self.device)
        )
        m = learner.algo.impl.modules
        return {
            "policy": m.policy.state_dict(),
            "q_funcs": m.q_funcs.state_dict(),
            "targ_policy": m.targ_policy.state_dict(),
            "targ_q_funcs": m.targ_q_funcs.state_dict(),
        }

    def _learner(self, config: PolicyConfig, seed: int, artifact: CVAEArtifact) -> PLASLearner:
        from autorl.policy._d3rlpy import build_decoupled

        return build_decoupled(
            config,
            artifact,
            observation_size=self.observation_size,
            action_size=self.action_size,
            seed=seed,
            device=str(self.device),
        )

    def export_member(self, slot: int) -> PLASLearner:
        """``slot``'s member as a stock decoupled d3rlpy PLAS (its weights, its config and step count).

        Nothing downstream knows it was batched: :func:`~autorl.policy.train_policy`'s checkpoint
        writer, ``algo.save`` (a ``.d3`` file for ``d3rlpy.load_learnable``) and the evaluator take
        it as they take any :class:`~autorl.policy.PLASLearner`. Optimiser states start afresh.
        """
        config, seed, artifact = self.configs[slot], self.seeds[slot], self.artifacts[slot]
        if config is None or seed is None or artifact is None:
            raise TrainingError(f"slot {slot} holds no member")
        learner = self._learner(config, seed, artifact)
        m = learner.algo.impl.modules
        state = self.member_state(slot)
        for name in ("policy", "targ_policy", "q_funcs", "targ_q_funcs"):
            getattr(m, name).load_state_dict(state[name], strict=True)
        learner.set_grad_step(int(self.policy_steps[slot]))
        return learner

    def load_member_state(self, slot: int, state: dict[str, dict[str, Any]]) -> None:
        """Write d3rlpy-layout ``state_dict``s into ``slot``'s rows of the buffers."""
        import torch

        policy, q_funcs = state["policy"], state["q_funcs"]
        targ_policy = state.get("targ_policy", policy)
        targ_q_funcs = state.get("targ_q_funcs", q_funcs)
        with torch.no_grad():
            write_state(self.actor[slot], self.actor_layout, policy, "")
            write_state(self.targ_actor[slot], self.actor_layout, targ_policy, "")
            for c in range(self.group.n_critics):
                write_state(self.critic[slot, c], self.critic_layout, q_funcs, f"{c}.")
                write_state(self.targ_critic[slot, c], self.critic_layout, targ_q_funcs, f"{c}.")

    def _compute_copy(self, masters: list[torch.Tensor]) -> list[torch.Tensor]:
        import torch

        if self._dtype == torch.float32:
            return masters
        return [torch.empty(m.shape, dtype=self._dtype, device=m.device) for m in masters]

    @staticmethod
    def _leaves(views: list[torch.Tensor]) -> list[torch.Tensor]:
        return [v.detach().requires_grad_(True) for v in views]

    def member_state(self, slot: int) -> dict[str, dict[str, torch.Tensor]]:
        """``slot``'s weights as d3rlpy ``state_dict``s (``policy``, ``q_funcs`` and their targets)."""

        def read(row: torch.Tensor, layout: Sequence[StackedLinear], prefix: str) -> dict[str, torch.Tensor]:
            out: dict[str, torch.Tensor] = {}
            for layer in layout:
                w = row[layer.offset : layer.bias_offset].reshape(layer.fan_in, layer.fan_out).t()
                out[f"{prefix}{layer.key}.weight"] = w.detach().clone().contiguous()
                out[f"{prefix}{layer.key}.bias"] = row[layer.bias_offset : layer.norm_offset].detach().clone()
                if layer.norm_key:
                    n = layer.norm_offset
                    out[f"{prefix}{layer.norm_key}.weight"] = row[n : n + layer.fan_out].detach().clone()
                    out[f"{prefix}{layer.norm_key}.bias"] = row[n + layer.fan_out : layer.end].detach().clone()
            return out

        c = self.group.n_critics
        q: dict[str, torch.Tensor] = {}
        tq: dict[str, torch.Tensor] = {}
        for i in range(c):
            q.update(read(self.critic[slot, i], self.critic_layout, f"{i}."))
            tq.update(read(self.targ_critic[slot, i], self.critic_layout, f"{i}."))
        return {
            "policy": read(self.actor[slot], self.actor_layout, ""),
            "targ_policy": read(self.targ_actor[slot], self.actor_layout, ""),
            "q_funcs": q,
            "targ_q_funcs": tq,
        }

    # -- forward passes ------------------------------------------------------------------------
    def _latent(self, actor: Sequence[torch.Tensor], states: torch.Tensor) -> torch.Tensor:
        """``2·tanh(π(s))`` for every member: states (K, B, obs) → latents (K, B, latent)."""
        return 2.0 * stacked_mlp(actor, self.actor_layout, states, self.group.activation).tanh()

    def _decode(self, states: torch.Tensor, latents: torch.Tensor, decoder: Sequence[torch.Tensor]) -> torch.Tensor:
        """Every member's frozen decoder on its B rows, one batched matmul per layer, clamped (quirk 1)."""
        x = torch_cat(states, latents)
        out = stacked_mlp(decoder, self.decoder_layout, x, self.architecture.activation)
        return out.clamp(-1.0, 1.0)

    def _q(self, critic: Sequence[torch.Tensor], c: int, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Q values of ``c`` critics of every member: (K, c, B, 1); ``critic`` holds K·c stacked MLPs."""
        k = states.shape[0]
        x = torch_cat(states, actions)  # (K, B, obs + act)
        b = x.shape[1]
        x = x.unsqueeze(1).expand(k, c, b, x.shape[-1]).reshape(k * c, b, -1)
        return stacked_mlp(critic, self.critic_layout, x, self.group.activation).reshape(k, c, b, 1)

    @staticmethod
    def _refresh(compute: list[torch.Tensor], masters: list[torch.Tensor]) -> None:
        """Cast the fp32 masters into their compute copies (a no-op in fp32: they are the same tensors)."""
        import torch

        if compute is not masters and compute[0].data_ptr() != masters[0].data_ptr():
            with torch.no_grad():
                torch._foreach_copy_(compute, masters)

    # -- training --------------------------------------------------------------------------------
    def sample_indices(self) -> npt.NDArray[np.int64]:
        """Each active member's minibatch indices from its own generator (empty slots: 0)."""
        b = self.group.batch_size
        idx = np.zeros((self.slots, b), dtype=np.int64)
        for k, rng in enumerate(self._rngs):
            if rng is not None:
                idx[k] = rng.integers(0, self._n, size=b)
        return idx

    def update(self, indices: npt.NDArray[np.int64] | None = None) -> MemberLosses:
        """One PLAS gradient step for every active member (critic, actor, targets).

        Args:
            indices: (K, B) transition indices (default: :meth:`sample_indices`).
        """
        import torch

        n = self.extent
        losses = MemberLosses(critic=np.full(self.slots, np.nan), actor=np.full(self.slots, np.nan))
        if n == 0:
            return losses
        rows = self.sample_indices() if indices is None else np.asarray(indices)
        idx = torch.as_tensor(rows[:n], device=self.device)
        s, a = self._obs[idx], self._actions[idx]
        r, term, s2 = self._rewards[idx], self._terminals[idx], self._next_obs[idx]
        h = {name: v[:n] for name, v in self._h.items()}

        def col(v: torch.Tensor) -> torch.Tensor:
            return v.view(-1, 1, 1)

        c = self.group.n_critics
        dt = self._dtype
        s_c, s2_c, a_c = s.to(dt), s2.to(dt), a.to(dt)
        # the first n members' rows of every buffer (views), compute copies refreshed from the masters
        targ_actor = self._rows(self._targ_actor_views, self._m_targ_actor, n)
        targ_critic = self._rows(self._targ_critic_views, self._m_targ_critic, n * c)
        actor = self._leaves(self._rows(self._actor_views, self._m_actor, n))
        critic = self._leaves(self._rows(self._critic_views, self._m_critic, n * c))
        decoder = [v[:n] for v in self._decoder_views]

        # 1. critic (compute_target under no_grad, then the summed MSE of every critic, in fp32)
        with torch.no_grad():
            a2 = self._decode(s2_c, self._latent(targ_actor, s2_c), decoder)
            q2 = self._q(targ_critic, c, s2_c, a2).float()  # (n, C, B, 1)
            lam = col(h["lam"])
            target = lam * q2.min(dim=1).values + (1.0 - lam) * q2.max(dim=1).values
            y = r + col(h["gamma"]) * target * (1.0 - term)
        q = self._q(critic, c, s_c, a_c).float()
        critic_loss = ((q - y.unsqueeze(1)) ** 2).mean(dim=(2, 3)).sum(dim=1)  # (n,)
        grads = torch.autograd.grad(critic_loss.sum(), critic)
        torch._foreach_copy_([g[: n * c] for g in self._critic_grad_views], list(grads))  # into the fp32 buffer
        self._step(1, self._critic_grad[:n], h["critic_clip"])

        # 2. actor (through the frozen decoder and the updated first critic)
        first_critic = self._rows(self._first_critic_views, self._m_first_critic, n)
        acts = self._decode(s_c, self._latent(actor, s_c), decoder)
        q1 = self._q(first_critic, 1, s_c, acts).float()  # (n, 1, B, 1)
        actor_loss = -q1.mean(dim=(1, 2, 3))
        grads = torch.autograd.grad(actor_loss.sum(), actor)
        torch._foreach_copy_([g[:n] for g in self._actor_grad_views], list(grads))
        self._step(0, self._actor_grad[:n], h["actor_clip"])

        # 3. soft target updates, actor's first (d3rlpy's soft_sync), empty slots untouched
        with torch.no_grad():
            tau = h["tau"] * torch.as_tensor(self.active[:n], device=self.device, dtype=torch.float32)
            self.targ_actor[:n].lerp_(self.actor[:n], tau.view(-1, 1))
            self.targ_critic[:n].lerp_(self.critic[:n], tau.view(-1, 1, 1))
        self.policy_steps[self.active] += 1
        live = self.active[:n]
        losses.critic[:n][live] = critic_loss.detach().double().cpu().numpy()[live]
        losses.actor[:n][live] = actor_loss.detach().double().cpu().numpy()[live]
        return losses

    @property
    def extent(self) -> int:
        """Slots an update computes: up to the last occupied one (members fill the lowest free slots,
        so a batch that is not full, such as a study's first trial alone, costs what its members do)."""
        occupied = np.flatnonzero(self.active)
        return int(occupied[-1]) + 1 if occupied.size else 0

    def _rows(self, compute: list[torch.Tensor], masters: list[torch.Tensor], n: int) -> list[torch.Tensor]:
        """The first ``n`` rows of each layer's compute tensor, refreshed from the masters (bf16)."""
        rows = [v[:n] for v in compute]
        self._refresh(rows, [m[:n] for m in masters])
        return rows

    def _step(self, which: int, grad: torch.Tensor, clip: torch.Tensor) -> None:
        """Clip each member's gradient norm (``OptimizerWrapper.step``), then its optimiser steps.

        ``grad`` and ``clip`` hold the first ``extent`` members' rows."""
        import torch

        if bool(torch.isfinite(clip).any()):
            with torch.no_grad():
                norms = grad.reshape(grad.shape[0], -1).norm(dim=1)
                coef = torch.where(torch.isfinite(clip), (clip / (norms + 1e-6)).clamp(max=1.0), torch.ones_like(clip))
                grad.mul_(coef.view((-1,) + (1,) * (grad.dim() - 1)))
        for k in np.flatnonzero(self.active):
            optims = self._optims[k]
            assert optims is not None
            optims[which].step()

    def update_flops(self) -> int:
        """Matrix-multiply FLOPs of one member's :meth:`update` (2 per multiply-add; elementwise ops,
        Adam and the soft updates, each O(parameters), are left out).

        Per linear layer and row, a forward pass costs ``2·fan_in·fan_out``; a weight gradient or an
        input gradient the same again. With ``A``, ``D`` and ``Q`` the forward costs of the actor, the
        decoder and one critic on B rows, and ``a₁``, ``q₁`` those of their first layers (whose input,
        the data, needs no gradient): the critic step is ``A + D + C·Q`` for the target, ``C·Q``
        forward and ``C·Q + C·(Q − q₁)`` backward; the actor step ``A + D + Q`` forward and
        ``Q + D + A + (A − a₁)`` backward (input gradients through the first critic and the frozen
        decoder, weight and input gradients of the actor). In all ``4A − a₁ + 3D + (4C + 2)·Q − C·q₁``.
        """
        b, c = self.group.batch_size, self.group.n_critics

        def fwd(layout: Sequence[StackedLinear]) -> tuple[int, int]:
            cost = [2 * b * layer.fan_in * layer.fan_out for layer in layout]
            return sum(cost), cost[0]

        (a, a1), (d, _), (q, q1) = fwd(self.actor_layout), fwd(self.decoder_layout), fwd(self.critic_layout)
        return 4 * a - a1 + 3 * d + (4 * c + 2) * q - c * q1

    # -- acting -----------------------------------------------------------------------------------
    def predict(self, states: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """Greedy actions of every member for every row: (n, obs) → (K, n, act), clipped to [−1, 1]
        (computed for the occupied :attr:`extent`; slots past it get zeros)."""
        import torch

        k = max(self.extent, 1)
        actor = self._rows(self._actor_views, self._m_actor, k)
        actions = np.zeros((self.slots, len(states), self.action_size), dtype=np.float32)
        with torch.no_grad():
            x = torch.as_tensor(np.asarray(states, dtype=np.float32), device=self.device).to(self._dtype)
            xs = x.unsqueeze(0).expand(k, *x.shape)
            out = self._decode(xs, self._latent(actor, xs), [v[:k] for v in self._decoder_views])
        actions[:k] = np.clip(out.float().cpu().numpy(), -1.0, 1.0)
        return actions
