"""CVAEConfig (autorl.latent._config): defaults, validation naming the field, serialisation."""

from __future__ import annotations

import dataclasses

import pytest

from autorl.errors import ConfigError, SpecError
from autorl.latent import DEFAULT_MAX_STEPS, CVAEConfig


def test_defaults_are_d3rlpy_plas_imitator_defaults() -> None:
    cfg = CVAEConfig()
    assert (cfg.learning_rate, cfg.optimizer, cfg.beta, cfg.batch_size) == (1e-4, "adam", 0.5, 100)
    assert (cfg.hidden_units, cfg.activation) == ((256, 256), "relu")
    assert (cfg.delta, cfg.window, cfg.patience) == (0.06, 10_000, 2)
    assert cfg.mode == "adaptive" and cfg.step_limit == DEFAULT_MAX_STEPS


def test_config_is_frozen_and_keyword_only() -> None:
    cfg = CVAEConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.delta = 0.1  # type: ignore[misc]
    with pytest.raises(TypeError):
        CVAEConfig(1e-4)  # type: ignore[misc]
    assert hash(cfg) == hash(CVAEConfig())


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"learning_rate": 0.0}, "learning_rate"),
        ({"optimizer": "adagrad"}, "optimizer"),
        ({"optimizer_kwargs": {"momentum": 0.9}}, "optimizer_kwargs"),
        ({"beta": -1.0}, "beta"),
        ({"batch_size": 0}, "batch_size"),
        ({"hidden_units": ()}, "hidden_units"),
        ({"hidden_units": (256, 0)}, "hidden_units"),
        ({"activation": "sigmoid"}, "activation"),
        ({"delta": 1.5}, "delta"),
        ({"window": 0}, "window"),
        ({"patience": 0}, "patience"),
        ({"max_steps": 0}, "max_steps"),
        ({"fixed_steps": -3}, "fixed_steps"),
        ({"fixed_steps": 10, "max_steps": 20}, "fixed_steps"),
        ({"seed": -1}, "seed"),
        ({"device": ""}, "device"),
    ],
)
def test_invalid_fields_are_named(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(ConfigError, match=rf"^CVAEConfig\.{field}: ") as info:
        CVAEConfig(**kwargs)  # type: ignore[arg-type]
    assert info.value.field == field


def test_dict_roundtrip_and_unknown_keys() -> None:
    cfg = CVAEConfig(
        learning_rate=3e-4,
        optimizer="adam_w",
        optimizer_kwargs={"weight_decay": 1e-3, "betas": [0.8, 0.9]},
        beta=0.25,
        batch_size=64,
        hidden_units=(64, 32),
        activation="tanh",
        delta=0.03,
        window=5_000,
        patience=3,
        max_steps=40_000,
        seed=7,
    )
    d = cfg.to_dict()
    assert d["schema"] == 1
    assert CVAEConfig.from_dict(d) == cfg
    with pytest.raises(SpecError, match=r"^CVAEConfig\.windw: unknown"):
        CVAEConfig.from_dict({**d, "windw": 3})
    with pytest.raises(SpecError, match=r"^CVAEConfig\.schema:"):
        CVAEConfig.from_dict({**d, "schema": 99})
