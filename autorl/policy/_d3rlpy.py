"""The one adapter between autorl's policy stage and d3rlpy 2.8.1's PLAS internals.

Everything that touches ``d3rlpy`` or PLAS's torch modules lives here (DESIGN.md §1: "Only the
``policy`` and ``latent`` stages talk to d3rlpy's torch internals, and each does so from one
adapter module"):

* :func:`to_plas_config` — the single mapping of :class:`~autorl.policy.PolicyConfig` (and a
  CVAE architecture) onto ``d3rlpy.algos.PLASConfig`` (CONVENTIONS.md habit 4);
* :func:`build_decoupled` — Algorithm 2, line 15: a fresh PLAS with ``warmup_steps=0`` whose
  VAE encoder/decoder get the artifact's weights and are frozen;
* :func:`build_coupled` — stock PLAS whose CVAE trains in its own warm-up (the baseline);
* :class:`PLASLearner` — the built algorithm behind a small typed surface (update, predict,
  state for checkpoints, VAE/actor/critic weights for tests);
* :class:`TransitionSampler` — uniform minibatches from D_full (Algorithm 2, line 17).

d3rlpy 2.8.1 quirks handled here, each where it bites:

1. ``VAEDecoder``'s output is *not* squashed (its ``with_squash=True`` default returns the raw
   linear output), so PLAS can emit actions outside the action space. The decoupled PLAS
   clamps the decoder output to ``[-1, 1]`` with a forward hook (Fetch's action space is
   ``Box(-1, 1, (4,))`` for every task); clamping, not ``tanh``, because the CVAE was trained
   by MSE on raw outputs, so in-range decodes stay exactly what it learned. The coupled
   baseline trains stock (no hook); its actions are clipped the same way at evaluation only.
2. PLAS builds its VAE optimiser from ``critic_optim_factory``; and ``modules.unfreeze()``
   (called by ``save_policy``) would switch ``requires_grad`` back on. So for the decoupled
   PLAS the VAE optimiser's parameter groups are emptied (it cannot step the frozen weights
   even if something re-enables their gradients) and its learning rate is 0.
3. ``latent_size = 2 * action_size`` and the latent clip ``2.0`` (``2 * tanh``) are hard-coded;
   :func:`expected_architecture` derives the latent size the same way.
4. ``Checkpointer.load`` calls ``torch.load`` without ``weights_only=True``: with
   ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1`` in the environment that unpickles arbitrary objects.
   :meth:`PLASLearner.load_state` reads checkpoints itself, weights only.
"""

from __future__ import annotations

import io
import math
import os
import pickle
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt

from autorl.errors import NonFiniteLossError, TrainingError
from autorl.latent._artifact import CVAEArchitecture, CVAEArtifact
from autorl.policy._config import CoupledCVAEConfig, PolicyConfig

if TYPE_CHECKING:
    import torch

    from autorl.data import OfflineDataset

__all__ = [
    "ACTION_HIGH",
    "ACTION_LOW",
    "PLASLearner",
    "TransitionSampler",
    "build_coupled",
    "build_decoupled",
    "build_plas",
    "expected_architecture",
    "load_d3",
    "to_plas_config",
]

ACTION_LOW = -1.0
"""Lower bound of every Fetch task's action space."""
ACTION_HIGH = 1.0
"""Upper bound of every Fetch task's action space."""

Mode = Literal["decoupled", "coupled"]
FloatArray = npt.NDArray[np.float32]


def expected_architecture(
    *, observation_size: int, action_size: int, hidden_units: tuple[int, ...] = (256, 256), activation: str = "relu"
) -> CVAEArchitecture:
    """The CVAE architecture d3rlpy's PLAS builds for these sizes (latent = 2 × action size)."""
    return CVAEArchitecture(
        observation_size=observation_size,
        action_size=action_size,
        latent_size=2 * action_size,
        hidden_units=tuple(hidden_units),
        activation=activation,
    )


def _optim_factory(config: PolicyConfig, *, weight_decay: float) -> Any:
    from d3rlpy.optimizers import AdamFactory, AdamWFactory

    cls = AdamWFactory if config.optimizer == "adamw" else AdamFactory
    return cls(
        betas=(config.adam_beta1, config.adam_beta2),
        eps=config.adam_eps,
        weight_decay=weight_decay,
        clip_grad_norm=config.clip_grad_norm,
    )


def to_plas_config(
    config: PolicyConfig,
    *,
    architecture: CVAEArchitecture,
    warmup_steps: int = 0,
    imitator_learning_rate: float = 0.0,
    beta: float = 0.5,
) -> Any:
    """Map a :class:`PolicyConfig` and a CVAE architecture onto ``d3rlpy.algos.PLASConfig``.

    The only place where our field names meet d3rlpy's (CONVENTIONS.md, habit 4); the test
    ``tests/policy/test_d3rlpy.py`` sets every field to a non-default value and checks
    that the built PLAS carries it.

    Args:
        config: actor/critic hyperparameters.
        architecture: the CVAE's shape; its ``hidden_units``/``activation`` become the
            imitator encoder factory so the VAE modules match the artifact's ``state_dict``.
        warmup_steps: PLAS's CVAE warm-up; 0 for the decoupled PLAS (Algorithm 2, line 15:
            the CVAE arrives trained), ``warmup_fraction × steps`` for the coupled baseline.
        imitator_learning_rate: CVAE learning rate; 0 for the decoupled PLAS (frozen).
        beta: KL weight of the CVAE loss (used only during a warm-up).

    Returns:
        A ``d3rlpy.algos.PLASConfig``.
    """
    from d3rlpy.algos import PLASConfig
    from d3rlpy.models.encoders import VectorEncoderFactory
    from d3rlpy.models.q_functions import MeanQFunctionFactory
    from d3rlpy.optimizers import AdamFactory

    return PLASConfig(
        actor_learning_rate=config.actor_learning_rate,
        critic_learning_rate=config.critic_learning_rate,
        imitator_learning_rate=imitator_learning_rate,
        actor_optim_factory=_optim_factory(config, weight_decay=config.actor_weight_decay),
        critic_optim_factory=_optim_factory(config, weight_decay=config.critic_weight_decay),
        # recorded for completeness; d3rlpy 2.8.1 ignores it (quirk 2 in the module docstring)
        imitator_optim_factory=AdamFactory(),
        actor_encoder_factory=VectorEncoderFactory(
            hidden_units=list(config.actor_hidden_units), activation=config.activation
        ),
        critic_encoder_factory=VectorEncoderFactory(
            hidden_units=list(config.critic_hidden_units),
            activation=config.activation,
            use_layer_norm=config.critic_layer_norm,
        ),
        imitator_encoder_factory=VectorEncoderFactory(
            hidden_units=list(architecture.hidden_units), activation=architecture.activation
        ),
        q_func_factory=MeanQFunctionFactory(),
        batch_size=config.batch_size,
        gamma=config.gamma,
        tau=config.tau,
        n_critics=config.n_critics,
        lam=config.lam,
        warmup_steps=warmup_steps,
        beta=beta,
        observation_scaler=None,
        action_scaler=None,
        reward_scaler=None,
        compile_graph=False,
    )


def _clip_decoder_output(_module: Any, _args: Any, output: torch.Tensor) -> torch.Tensor:
    """Forward hook: the decoder's raw output clamped to the action space (quirk 1)."""
    return output.clamp(ACTION_LOW, ACTION_HIGH)


@dataclass(eq=False)
class PLASLearner:
    """A built d3rlpy PLAS with the operations the training loop, evaluation and tests need."""

    algo: Any
    """The ``d3rlpy.algos.PLAS`` (its impl is built)."""
    mode: Mode
    architecture: CVAEArchitecture
    warmup_steps: int

    # -- training ------------------------------------------------------------------------
    @property
    def grad_step(self) -> int:
        return int(self.algo.grad_step)

    def update(self, batch: Any) -> dict[str, float]:
        """One gradient step (Algorithm 2, lines 18–21); raises on a NaN/inf loss.

        Returns:
            The step's losses as ``loss/critic``, ``loss/actor`` or (warm-up) ``loss/vae``.
        """
        raw = self.algo.update(batch)
        out: dict[str, float] = {}
        for name, value in raw.items():
            v = float(value)
            key = "loss/" + name.removesuffix("_loss")
            if not math.isfinite(v):
                raise NonFiniteLossError(
                    f"{key} became {v} at gradient step {self.grad_step} ({self.mode} PLAS); "
                    "lower the learning rates, set clip_grad_norm, or check the dataset's rewards"
                )
            out[key] = v
        return out

    # -- acting ----------------------------------------------------------------------------
    def predict(self, observations: FloatArray) -> FloatArray:
        """Greedy actions for a batch of flat states, clipped to the action space.

        ``D_ψ*(2·tanh(π_φ(s)), s)`` (Algorithm 2, lines 18–19) in one batched forward pass.
        """
        actions = np.asarray(self.algo.predict(np.asarray(observations, dtype=np.float32)), dtype=np.float32)
        clipped: FloatArray = np.clip(actions, ACTION_LOW, ACTION_HIGH)
        return clipped

    # -- weights ---------------------------------------------------------------------------
    @property
    def _modules(self) -> Any:
        return self.algo.impl.modules

    def vae_state(self) -> dict[str, dict[str, torch.Tensor]]:
        """Copies of the VAE encoder and decoder ``state_dict``s."""
        m = self._modules
        return {
            "encoder": {k: v.detach().clone() for k, v in m.vae_encoder.state_dict().items()},
            "decoder": {k: v.detach().clone() for k, v in m.vae_decoder.state_dict().items()},
        }

    def actor_critic_state(self) -> dict[str, dict[str, torch.Tensor]]:
        """Copies of the actor's and critics' ``state_dict``s."""
        m = self._modules
        return {
            "policy": {k: v.detach().clone() for k, v in m.policy.state_dict().items()},
            "q_funcs": {k: v.detach().clone() for k, v in m.q_funcs.state_dict().items()},
        }

    def vae_parameters_trainable(self) -> bool:
        """Whether any VAE parameter has ``requires_grad`` or is held by the VAE optimiser."""
        m = self._modules
        params = [*m.vae_encoder.parameters(), *m.vae_decoder.parameters()]
        held = sum(len(g["params"]) for g in m.vae_optim.optim.param_groups)
        return held > 0 or any(p.requires_grad for p in params)

    def save_state(self) -> bytes:
        """All modules and optimiser states (d3rlpy's checkpointer format) as bytes."""
        buf = io.BytesIO()
        self.algo.impl.save_model(buf)
        return buf.getvalue()

    def load_state(self, data: bytes, *, source: str = "<bytes>") -> None:
        """Inverse of :meth:`save_state` (the learner must be built with the same shapes).

        Quirk 4: d3rlpy's ``Checkpointer.load`` calls ``torch.load`` without ``weights_only``,
        which ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1`` turns into a full unpickle (code execution
        from a crafted ``model.pt``). So the bytes are read here with ``weights_only=True``
        (which that variable cannot override) and each module's and optimiser's
        ``state_dict`` is loaded under its field name, exactly as ``Checkpointer.load`` does.

        Raises:
            TrainingError: the bytes are not a weights-only torch file, or are not a dict
                of state dicts (messages start with ``source``).
            KeyError, RuntimeError, ValueError: a state dict does not fit this learner.
        """
        from d3rlpy.torch_utility import map_location

        from autorl.latent._payload import load_weights_only

        impl = self.algo.impl
        state = load_weights_only(
            data, source=source, what="checkpoint", error=TrainingError, map_location=map_location(impl.device)
        )
        targets = impl.modules.create_checkpointer(impl.device).modules
        if not isinstance(state, dict):
            raise TrainingError(f"{source}: not a d3rlpy checkpoint (a {type(state).__name__}, not a dict)")
        missing = sorted(set(targets) - set(state))
        if missing:
            raise KeyError(f"missing state for {', '.join(missing)}")
        for name, target in targets.items():
            target.load_state_dict(state[name])
        if self.mode == "decoupled":
            _freeze_vae(self.algo)

    def set_grad_step(self, step: int) -> None:
        self.algo.set_grad_step(step)

    def save_d3(self, path: str | os.PathLike[str]) -> None:
        """Write d3rlpy's own ``.d3`` file (config + weights), which ``d3rlpy.load_learnable`` reads.

        Stock PLAS builds its VAE optimiser over the VAE's parameters; the decoupled PLAS emptied
        it (quirk 2), and a stock loader refuses an optimiser state whose group sizes differ. So
        for the write the group holds the VAE parameters again (learning rate 0, no state: the
        loaded PLAS cannot move its VAE either); the frozen state is restored afterwards.
        """
        m = self._modules
        groups = m.vae_optim.optim.param_groups
        saved = [(g["params"], g["lr"]) for g in groups]
        if self.mode == "decoupled" and groups:
            groups[0]["params"] = [*m.vae_encoder.parameters(), *m.vae_decoder.parameters()]
            groups[0]["lr"] = 0.0
        try:
            self.algo.save(str(path))
        finally:
            for g, (params, lr) in zip(groups, saved, strict=True):
                g["params"], g["lr"] = params, lr


def _freeze_vae(algo: Any) -> None:
    """Algorithm 2, line 15: ∇_ψ J = 0 — no gradients, no optimiser can step the VAE."""
    m = algo.impl.modules
    m.vae_encoder.requires_grad_(False)
    m.vae_decoder.requires_grad_(False)
    for group in m.vae_optim.optim.param_groups:
        group["params"] = []
        group["lr"] = 0.0
    m.vae_optim.optim.state.clear()


def build_plas(
    config: PolicyConfig,
    *,
    mode: Mode,
    architecture: CVAEArchitecture,
    warmup_steps: int = 0,
    imitator_learning_rate: float = 0.0,
    beta: float = 0.5,
    seed: int = 0,
    device: str = "cpu:0",
) -> PLASLearner:
    """Create a PLAS for ``architecture``'s shapes, initialised from ``seed``.

    For ``mode="decoupled"`` the VAE is frozen and its decoder clamped (no weights loaded:
    :func:`build_decoupled` does that; a checkpoint loader calls this and then
    :meth:`PLASLearner.load_state`).
    """
    import torch

    plas_config = to_plas_config(
        config,
        architecture=architecture,
        warmup_steps=warmup_steps,
        imitator_learning_rate=imitator_learning_rate,
        beta=beta,
    )
    algo = plas_config.create(device=device)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        algo.create_impl((architecture.observation_size,), architecture.action_size)
    if mode == "decoupled":
        _freeze_vae(algo)
        algo.impl.modules.vae_decoder.register_forward_hook(_clip_decoder_output)
    return PLASLearner(algo=algo, mode=mode, architecture=architecture, warmup_steps=warmup_steps)


def build_decoupled(
    config: PolicyConfig,
    artifact: CVAEArtifact,
    *,
    observation_size: int,
    action_size: int,
    expected: CVAEArchitecture | None = None,
    seed: int = 0,
    device: str = "cpu:0",
) -> PLASLearner:
    """Algorithm 2, line 15: load the frozen ψ* into a fresh PLAS, initialise φ and θ.

    Args:
        config: actor/critic hyperparameters.
        artifact: the pre-trained CVAE (Stage 1).
        observation_size: width of the dataset's flat state.
        action_size: width of the dataset's action.
        expected: the architecture the caller expects (e.g. from a study spec); by default the
            one d3rlpy builds for these sizes with the artifact's hidden layers/activation.
        seed: initialisation seed of actor and critics.
        device: torch device.

    Raises:
        TrainingError: the artifact's architecture differs from ``expected`` (the message lists
            every differing field) or its weights do not fit that architecture.
    """
    arch = artifact.architecture
    if expected is None:
        expected = expected_architecture(
            observation_size=observation_size,
            action_size=action_size,
            hidden_units=arch.hidden_units,
            activation=arch.activation,
        )
    diff = expected.differences(arch)
    if diff:
        raise TrainingError(
            f"CVAE artifact {artifact.key[:12]} does not fit this policy (expected != artifact): " + "; ".join(diff)
        )
    learner = build_plas(config, mode="decoupled", architecture=arch, seed=seed, device=device)
    m = learner.algo.impl.modules
    for name, module, state in (
        ("encoder", m.vae_encoder, artifact.encoder_state),
        ("decoder", m.vae_decoder, artifact.decoder_state),
    ):
        try:
            module.load_state_dict(_as_tensors(state), strict=True)
        except (RuntimeError, KeyError, TypeError) as exc:
            first = str(exc).strip().splitlines()
            raise TrainingError(
                f"CVAE artifact {artifact.key[:12]}: {name} weights do not fit its declared architecture "
                f"{arch.to_dict()}: {' '.join(x.strip() for x in first[:3])}"
            ) from None
    return learner


class _PlainUnpickler(pickle.Unpickler):
    """Unpickles plain containers only: any class or function reference is refused."""

    def find_class(self, module: str, name: str) -> Any:
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}")


def load_d3(path: str | os.PathLike[str], *, device: str = "cpu:0") -> PLASLearner:
    """Rebuild a :class:`PLASLearner` from d3rlpy's ``.d3`` file (:meth:`PLASLearner.save_d3`).

    ``d3rlpy.load_learnable`` reads the same file but with a bare ``pickle.load`` and d3rlpy's
    own ``torch.load`` (quirk 4): a crafted ``.d3`` would run code. Here the outer pickle may
    hold only plain data (d3rlpy writes a dict of the config JSON, the version and the
    ``save_model`` bytes: no class references), the config is d3rlpy's JSON, and the weights are
    read weights-only (:meth:`PLASLearner.load_state`). A decoupled PLAS (no warm-up, imitator
    learning rate 0, as :func:`to_plas_config` builds it) gets its VAE frozen and its decoder
    clamped to the action space again (quirk 1), so it acts exactly as the learner that was saved.

    Raises:
        TrainingError: missing or unreadable file, not a PLAS, or weights that do not fit it
            (messages start with the path).
    """
    import torch
    from d3rlpy.algos import PLASConfig
    from d3rlpy.base import LearnableConfigWithShape
    from d3rlpy.models.encoders import VectorEncoderFactory

    source = str(path)
    try:
        with open(path, "rb") as fh:
            obj = _PlainUnpickler(fh).load()
    except FileNotFoundError:
        raise TrainingError(f"{source}: no such .d3 file") from None
    except (pickle.UnpicklingError, EOFError, OSError, ValueError, TypeError, AttributeError, IndexError) as exc:
        raise TrainingError(f"{source}: not a d3rlpy .d3 file of plain data ({exc})") from None
    if not isinstance(obj, dict) or not isinstance(obj.get("config"), str) or not isinstance(obj.get("torch"), bytes):
        raise TrainingError(f"{source}: not a d3rlpy .d3 file (expected a dict with 'config' and 'torch')")
    try:
        shaped = LearnableConfigWithShape.deserialize(obj["config"])
    except Exception as exc:  # dataclasses-json raises many types on a bad document
        raise TrainingError(f"{source}: unreadable d3rlpy config ({type(exc).__name__}: {exc})") from None
    plas = shaped.config
    if not isinstance(plas, PLASConfig):
        raise TrainingError(f"{source}: holds a {type(plas).__name__}, not a PLAS")
    factory = plas.imitator_encoder_factory
    if not isinstance(factory, VectorEncoderFactory) or len(shaped.observation_shape) != 1:
        raise TrainingError(f"{source}: not a PLAS on flat states (vector encoders) as autorl builds it")
    action_size = int(shaped.action_size)
    architecture = expected_architecture(
        observation_size=int(shaped.observation_shape[0]),
        action_size=action_size,
        hidden_units=tuple(int(u) for u in factory.hidden_units),
        activation=str(factory.activation),
    )
    mode: Mode = "decoupled" if plas.warmup_steps == 0 and plas.imitator_learning_rate == 0.0 else "coupled"
    algo = plas.create(device=device)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)  # every weight is overwritten below
        algo.create_impl((architecture.observation_size,), action_size)
    learner = PLASLearner(algo=algo, mode=mode, architecture=architecture, warmup_steps=int(plas.warmup_steps))
    try:
        learner.load_state(obj["torch"], source=f"{source}: weights")
    except (RuntimeError, KeyError, ValueError) as exc:
        reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise TrainingError(f"{source}: weights do not fit its config ({reason})") from None
    if mode == "decoupled":  # load_state froze the VAE; the clamp is a hook, not a weight
        algo.impl.modules.vae_decoder.register_forward_hook(_clip_decoder_output)
    return learner


def _as_tensors(state: Mapping[str, Any]) -> dict[str, Any]:
    import torch

    return {k: v if isinstance(v, torch.Tensor) else torch.as_tensor(v) for k, v in state.items()}


def build_coupled(
    config: PolicyConfig,
    coupled: CoupledCVAEConfig,
    *,
    observation_size: int,
    action_size: int,
    total_steps: int,
    seed: int = 0,
    device: str = "cpu:0",
) -> PLASLearner:
    """The stock PLAS baseline: the CVAE trains in the first ``warmup`` of ``total_steps`` steps."""
    arch = expected_architecture(
        observation_size=observation_size,
        action_size=action_size,
        hidden_units=coupled.hidden_units,
        activation=coupled.activation,
    )
    return build_plas(
        config,
        mode="coupled",
        architecture=arch,
        warmup_steps=coupled.resolve_warmup(total_steps),
        imitator_learning_rate=coupled.learning_rate,
        beta=coupled.beta,
        seed=seed,
        device=device,
    )


class TransitionSampler:
    """Uniform minibatches of transitions from an :class:`~autorl.data.OfflineDataset`.

    Vectorised (one ``rng.integers`` call and fancy indexing per batch) instead of d3rlpy's
    per-transition Python loop, and deterministic given ``rng``. Both PLAS variants use it, so
    their comparison is fair. Differences from d3rlpy's ``ReplayBuffer`` on the same data: the
    last transition of a timed-out episode is kept, bootstrapping from the stored final state
    (``autorl/final_observations``; d3rlpy's flat format cannot hold it and drops that
    transition); a terminal transition's next state is its true final state instead of zeros
    (it is masked by ``terminal`` in the target either way).
    """

    def __init__(self, dataset: OfflineDataset, *, batch_size: int, rng: np.random.Generator) -> None:
        obs = np.ascontiguousarray(dataset.observations, dtype=np.float32)
        n = obs.shape[0]
        ends = dataset.episode_ends
        last = np.zeros(n, dtype=bool)
        last[ends - 1] = True
        next_obs = np.empty_like(obs)
        next_obs[:-1] = obs[1:]
        next_obs[ends - 1] = dataset.final_observations
        actions = np.ascontiguousarray(dataset.actions, dtype=np.float32)
        next_actions = np.zeros_like(actions)
        next_actions[:-1] = actions[1:]
        next_actions[last] = 0.0
        self._obs = obs
        self._actions = actions
        self._rewards = np.asarray(dataset.rewards, dtype=np.float32).reshape(-1, 1)
        self._next_obs = next_obs
        self._next_actions = next_actions
        self._terminals = np.asarray(dataset.terminals, dtype=np.float32).reshape(-1, 1)
        self._intervals = np.ones((n, 1), dtype=np.float32)
        self._n = n
        self._batch_size = batch_size
        self._rng = rng

    def sample(self) -> Any:
        """A ``d3rlpy.dataset.TransitionMiniBatch`` of ``batch_size`` uniform transitions."""
        from d3rlpy.dataset import TransitionMiniBatch

        idx = self._rng.integers(0, self._n, size=self._batch_size)
        return TransitionMiniBatch(
            observations=self._obs[idx],
            actions=self._actions[idx],
            rewards=self._rewards[idx],
            next_observations=self._next_obs[idx],
            next_actions=self._next_actions[idx],
            terminals=self._terminals[idx],
            intervals=self._intervals[idx],
            transitions=[],
        )
