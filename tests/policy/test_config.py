"""PolicyConfig / CoupledCVAEConfig / EvaluationConfig: validation names the field; round trips."""

from __future__ import annotations

import dataclasses

import pytest

from autorl.errors import ConfigError, SpecError
from autorl.policy import CoupledCVAEConfig, EvaluationConfig, PolicyConfig


def test_defaults_are_d3rlpys_plas_defaults() -> None:
    from d3rlpy.algos import PLASConfig

    ours, theirs = PolicyConfig(), PLASConfig()
    for name in ("actor_learning_rate", "critic_learning_rate", "batch_size", "gamma", "tau", "n_critics", "lam"):
        assert getattr(ours, name) == getattr(theirs, name), name
    assert CoupledCVAEConfig().learning_rate == theirs.imitator_learning_rate
    assert CoupledCVAEConfig().beta == theirs.beta


def test_optuna_style_kwargs_build_a_config() -> None:
    best_params = {"actor_learning_rate": 3e-4, "batch_size": 256, "lam": 1, "activation": "tanh", "optimizer": "adamw"}
    cfg = PolicyConfig(**best_params)
    assert cfg.lam == 1.0 and isinstance(cfg.lam, float)
    assert cfg.actor_hidden_units == (256, 256)
    assert dataclasses.is_dataclass(cfg)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.gamma = 0.5  # type: ignore[misc]


@pytest.mark.parametrize(
    ("field", "value", "fragment"),
    [
        ("actor_learning_rate", 0.0, "must be a number > 0, got 0.0"),
        ("critic_learning_rate", float("nan"), "must be a number > 0, got nan"),
        ("batch_size", 0, "must be an integer ≥ 1, got 0"),
        ("batch_size", 32.5, "must be an integer ≥ 1, got 32.5"),
        ("batch_size", True, "must be an integer ≥ 1, got True"),
        ("gamma", 1.5, "must be in (0, 1], got 1.5"),
        ("tau", 0.0, "must be in (0, 1], got 0.0"),
        ("n_critics", 0, "must be an integer ≥ 1, got 0"),
        ("lam", -0.1, "must be in [0, 1], got -0.1"),
        ("critic_hidden_layers", 0, "must be an integer ≥ 1, got 0"),
        ("activation", "sigmoid", "must be one of relu, tanh, swish, gelu, got 'sigmoid'"),
        ("optimizer", "sgd", "must be one of adam, adamw, got 'sgd'"),
        ("adam_beta2", 1.0, "must be in [0, 1), got 1.0"),
        ("actor_weight_decay", -1.0, "must be a number ≥ 0, got -1.0"),
        ("clip_grad_norm", 0.0, "must be a number > 0 or None, got 0.0"),
        ("critic_layer_norm", "yes", "must be true or false, got 'yes'"),
        ("gamma", "0.9", "must be in (0, 1], got '0.9'"),
    ],
)
def test_invalid_field_is_named(field: str, value: object, fragment: str) -> None:
    with pytest.raises(ConfigError) as info:
        PolicyConfig(**{field: value})
    assert str(info.value) == f"PolicyConfig.{field}: {fragment}"
    assert (info.value.owner, info.value.field) == ("PolicyConfig", field)


def test_dict_round_trip_and_unknown_keys() -> None:
    cfg = PolicyConfig(gamma=0.95, clip_grad_norm=10, critic_layer_norm=True)
    d = cfg.to_dict()
    assert d["schema"] == 1
    assert PolicyConfig.from_dict(d) == cfg
    with pytest.raises(SpecError, match=r"^PolicyConfig.actor_lr: unknown field"):
        PolicyConfig.from_dict({"actor_lr": 1e-3})
    coupled = CoupledCVAEConfig(warmup_fraction=0.25, hidden_units=(64,), beta=1.0)
    assert CoupledCVAEConfig.from_dict(coupled.to_dict()) == coupled
    ev = EvaluationConfig(n_seeds=3, n_episodes=2, seed=7)
    assert EvaluationConfig.from_dict(ev.to_dict()) == ev
    assert ev.seeds == (7, 8, 9) and ev.n_total == 6


def test_coupled_warmup_resolution_and_validation() -> None:
    assert CoupledCVAEConfig().resolve_warmup(1000) == 500
    assert CoupledCVAEConfig(warmup_fraction=0.3).resolve_warmup(10) == 3
    assert CoupledCVAEConfig(warmup_steps=7).resolve_warmup(5) == 5
    with pytest.raises(SpecError, match=r"^CoupledCVAEConfig.warmup_fraction: "):
        CoupledCVAEConfig(warmup_fraction=1.0)
    with pytest.raises(SpecError, match=r"^CoupledCVAEConfig.hidden_units: "):
        CoupledCVAEConfig(hidden_units=())
    with pytest.raises(SpecError, match=r"^EvaluationConfig.n_seeds: "):
        EvaluationConfig(n_seeds=0)
    with pytest.raises(SpecError, match=r"^EvaluationConfig.vectorization: "):
        EvaluationConfig(vectorization="threads")  # type: ignore[arg-type]
