"""The content-addressed CVAE key (autorl.latent._key): what changes it, what does not, validation."""

from __future__ import annotations

import pytest

from autorl.data import OfflineDataset, make_synthetic_dataset
from autorl.errors import RegistryError
from autorl.latent import DEFAULT_MAX_STEPS, CVAEConfig, cvae_key, key_document, validate_key


@pytest.fixture
def ds() -> OfflineDataset:
    return make_synthetic_dataset(n_episodes=3, seed=0)


def test_key_is_deterministic_and_hex(ds: OfflineDataset) -> None:
    k = cvae_key(CVAEConfig(), ds)
    assert k == cvae_key(CVAEConfig(), make_synthetic_dataset(n_episodes=3, seed=0))
    assert validate_key(k) == k
    assert k == cvae_key(CVAEConfig(), ds.fingerprint(), task="FetchReachDense")


@pytest.mark.parametrize(
    "change",
    [
        {"learning_rate": 2e-4},
        {"optimizer": "sgd"},
        {"optimizer_kwargs": {"weight_decay": 0.1}},
        {"beta": 1.0},
        {"batch_size": 50},
        {"hidden_units": (128, 128)},
        {"activation": "gelu"},
        {"delta": 0.03},
        {"window": 5_000},
        {"patience": 1},
        {"max_steps": 20_000},
        {"fixed_steps": 1_000},
        {"seed": 1},
    ],
)
def test_every_weight_changing_field_changes_the_key(ds: OfflineDataset, change: dict[str, object]) -> None:
    assert cvae_key(CVAEConfig(**change), ds) != cvae_key(CVAEConfig(), ds)  # type: ignore[arg-type]


def test_key_ignores_device_and_plateau_settings_in_fixed_mode(ds: OfflineDataset) -> None:
    assert cvae_key(CVAEConfig(device="cuda:0"), ds) == cvae_key(CVAEConfig(), ds)
    a = CVAEConfig(fixed_steps=100, delta=0.03, window=5, patience=1)
    b = CVAEConfig(fixed_steps=100, delta=0.10, window=15, patience=3)
    assert cvae_key(a, ds) == cvae_key(b, ds)
    # an explicit default cap and no cap are the same run
    assert cvae_key(CVAEConfig(max_steps=DEFAULT_MAX_STEPS), ds) == cvae_key(CVAEConfig(), ds)


def test_key_depends_on_the_data_and_source_key(ds: OfflineDataset) -> None:
    other = make_synthetic_dataset(n_episodes=3, seed=1)
    assert cvae_key(CVAEConfig(), other) != cvae_key(CVAEConfig(), ds)
    subset = cvae_key(CVAEConfig(), ds, source_key="a" * 64)
    assert subset != cvae_key(CVAEConfig(), ds)
    doc = key_document(CVAEConfig(), ds, source_key="a" * 64)
    assert doc["source"] == "a" * 64 and doc["task"] == "FetchReachDense" and doc["schema"] == 1
    assert doc["architecture"] == {
        "observation_size": 16,
        "action_size": 4,
        "latent_size": 8,
        "hidden_units": [256, 256],
        "activation": "relu",
    }


@pytest.mark.parametrize(
    "bad",
    ["", "../../etc/passwd", "A" * 64, "g" * 64, "a" * 63, "a" * 65, "../" + "a" * 61, "a" * 32 + "/" + "a" * 31, 7],
)
def test_invalid_keys_are_rejected(bad: object) -> None:
    with pytest.raises(RegistryError, match="invalid CVAE key"):
        validate_key(bad)


def test_source_key_is_validated(ds: OfflineDataset) -> None:
    with pytest.raises(RegistryError, match="invalid source key"):
        cvae_key(CVAEConfig(), "../x/y", task="FetchReachDense")
    with pytest.raises(RegistryError, match="task= is required"):
        cvae_key(CVAEConfig(), "abc")
