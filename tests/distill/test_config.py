"""DistillConfig: every field validated with its name in the message; frozen, keyword-only, round-trips."""

from __future__ import annotations

import dataclasses
from typing import Any

import pytest

from autorl.distill import DistillConfig
from autorl.errors import ConfigError


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("alpha", 0.0),
        ("alpha", -0.5),
        ("alpha", 1.5),
        ("alpha", float("nan")),
        ("alpha", True),
        ("alpha", "0.5"),
        ("k", 0),
        ("k", -3),
        ("k", 2.0),
        ("k", True),
        ("w_tq", -1.0),
        ("w_tq", float("inf")),
        ("w_saco", -0.01),
        ("w_saco", float("nan")),
        ("tau", 0.0),
        ("tau", -0.05),
        ("tau", float("inf")),
        ("min_length", 0),
        ("min_length", 1.5),
        ("gamma", 0.0),
        ("gamma", 1.01),
        ("seed", -1),
        ("seed", 2**32),
        ("seed", 1.0),
        ("chunk_size", 0),
        ("n_passes", 0),
    ],
)
def test_each_field_is_validated_by_name(field: str, value: Any) -> None:
    with pytest.raises(ConfigError, match=rf"^DistillConfig\.{field}: must be .*, got ") as info:
        DistillConfig(**{field: value})
    assert (info.value.owner, info.value.field) == ("DistillConfig", field)


def test_edges_that_are_valid() -> None:
    cfg = DistillConfig(alpha=1.0, k=1, w_tq=0.0, w_saco=0.0, tau=1e-12, min_length=1, gamma=1.0, seed=2**32 - 1)
    assert cfg.alpha == 1.0
    assert DistillConfig(alpha=1e-9).alpha == 1e-9
    assert DistillConfig(gamma=1e-6, chunk_size=1, n_passes=3).gamma == 1e-6


def test_ints_given_for_floats_are_stored_as_floats() -> None:
    a, b = DistillConfig(alpha=1, w_tq=2, tau=1), DistillConfig(alpha=1.0, w_tq=2.0, tau=1.0)
    assert a == b
    assert a.to_dict() == b.to_dict()
    assert isinstance(a.alpha, float)


def test_frozen_and_keyword_only() -> None:
    cfg = DistillConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.alpha = 0.3  # type: ignore[misc]
    with pytest.raises(TypeError):
        DistillConfig(0.5)  # type: ignore[misc]


def test_round_trip_and_unknown_keys() -> None:
    cfg = DistillConfig(alpha=0.3, k=17, w_tq=0.5, w_saco=2.0, tau=0.1, min_length=4, gamma=0.99, seed=5)
    assert DistillConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match=r"^DistillConfig\.bogus: unknown field"):
        DistillConfig.from_dict({**cfg.to_dict(), "bogus": 1})
    with pytest.raises(ConfigError, match="schema"):
        DistillConfig.from_dict({**cfg.to_dict(), "schema": 99})


def test_defaults_are_the_papers() -> None:
    cfg = DistillConfig()
    assert (cfg.alpha, cfg.k, cfg.w_tq, cfg.w_saco, cfg.tau, cfg.gamma) == (0.5, 2000, 1.0, 1.0, 0.05, 1.0)
