"""``LossCurve`` (autorl.latent._artifact): one rule for the steps of a CVAE's loss curve, and the run files' layout."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import pytest

from autorl.latent import CVAEArchitecture, CVAEArtifact, LossCurve, loss_curve_from_history
from autorl.latent._train import HISTORY_POINTS, _block_means

POINTS = 400  # what `autorl reproduce` keeps per run file


def _old_curve(history: Mapping[str, Any], points: int = POINTS) -> dict[str, Any]:
    """Verbatim copy of ``autorl.study._reproduce._curve`` before ``LossCurve`` existed."""
    every = int(history.get("every", 1)) or 1
    recon = [float(v) for v in history.get("recon", [])]
    if len(recon) > points:
        group = math.ceil(len(recon) / points)
        recon = [float(np.mean(recon[i : i + group])) for i in range(0, len(recon), group)]
        every *= group
    return {"every": every, "recon": recon}


def _history(n_updates: int, seed: int = 0) -> tuple[np.ndarray[Any, Any], dict[str, Any]]:
    """Raw per-update losses (float32, as ``fit_cvae`` keeps them) and their stored history."""
    rng = np.random.default_rng(seed)
    recon = (np.exp(-np.arange(n_updates) / 300.0) + rng.uniform(0, 0.1, n_updates)).astype(np.float32)
    kl = rng.uniform(0, 1, n_updates).astype(np.float32)
    every, recon_blocks = _block_means(recon, HISTORY_POINTS)
    _, kl_blocks = _block_means(kl, HISTORY_POINTS)
    return recon, {"every": every, "recon": recon_blocks, "kl": kl_blocks}


def _artifact(metadata: dict[str, Any]) -> CVAEArtifact:
    arch = CVAEArchitecture(observation_size=3, action_size=2, latent_size=4)
    return CVAEArtifact(key="ab" * 32, architecture=arch, encoder_state={}, decoder_state={}, metadata=metadata)


# -- the run files' layout, byte for byte ---------------------------------------------------
@pytest.mark.parametrize(
    ("every", "length"),
    [
        (1, 0),  # empty
        (1, 37),  # shorter than max_points: kept as is
        (3, 400),  # exactly max_points
        (1, 401),  # one over: blocks of 2, a partial last block of 1
        (5, 800),  # exact multiple of the block (2)
        (2, 1000),  # blocks of 3, partial last block of 1
        (7, 1999),  # blocks of 5, partial last block of 4
        (4, 2000),  # blocks of 5, exact
    ],
)
def test_to_dict_is_the_old_run_file_layout(every: int, length: int) -> None:
    rng = np.random.default_rng(length)
    history = {"every": every, "recon": [float(x) for x in rng.lognormal(size=length)], "kl": [0.5] * length}
    new = loss_curve_from_history(history, max_points=POINTS).to_dict()
    old = _old_curve(history)
    assert new == old
    assert json.dumps(new) == json.dumps(old)  # the run file's bytes
    assert list(new) == ["every", "recon"]  # no KL, no steps: the layout is unchanged


@pytest.mark.parametrize("n_updates", [1, 399, 1_000, 2_000, 2_001, 5_000, 12_345, 100_000])
def test_artifact_curve_is_the_old_run_file_layout(n_updates: int) -> None:
    _, history = _history(n_updates)
    art = _artifact({"steps": n_updates, "loss_history": history})
    new = art.loss_curve(POINTS).to_dict()
    assert json.dumps(new) == json.dumps(_old_curve(history))
    assert len(new["recon"]) <= POINTS


def test_old_default_every_and_zero_every() -> None:
    for history in ({"recon": [1.0, 2.0]}, {"every": 0, "recon": [1.0, 2.0]}, {}):
        assert loss_curve_from_history(history, max_points=POINTS).to_dict() == _old_curve(history)


# -- the step rule ------------------------------------------------------------------------
def test_a_point_is_placed_at_the_last_update_of_its_block() -> None:
    c = loss_curve_from_history({"every": 10, "recon": [3.0, 2.0, 1.0]}, last_step=25)
    assert c.steps == (10, 20, 25) and c.last_step == 25  # updates 1–10, 11–20, 21–25
    assert loss_curve_from_history({"every": 10, "recon": [3.0, 2.0, 1.0]}).steps == (10, 20, 30)
    assert loss_curve_from_history({"every": 1, "recon": [3.0, 2.0, 1.0]}, last_step=3).steps == (1, 2, 3)


@pytest.mark.parametrize("n_updates", [7, 2_000, 2_001, 4_999, 10_000])
def test_steps_name_the_updates_each_mean_is_over(n_updates: int) -> None:
    """Point i is the mean of updates steps[i-1]+1 … steps[i] (1-based) of the raw history."""
    raw, history = _history(n_updates)
    c = loss_curve_from_history(history, last_step=n_updates)
    starts = (0, *c.steps[:-1])
    for a, b, v in zip(starts, c.steps, c.recon, strict=True):
        assert b - a == c.every or (b == n_updates and 0 < b - a <= c.every)
        assert v == pytest.approx(float(np.mean(raw[a:b], dtype=np.float64)), rel=1e-12)
    assert c.last_step == n_updates


def test_downsampling_keeps_the_rule() -> None:
    # 5 stored blocks of 3 updates over 14 updates (the last block: 13–14), 3 blocks → 1 point
    c = loss_curve_from_history({"every": 3, "recon": [1.0, 2.0, 3.0, 4.0, 5.0]}, last_step=14, max_points=2)
    assert c.every == 9 and c.steps == (9, 14)
    assert c.recon == (2.0, 4.5)


def test_last_step_bounds() -> None:
    with pytest.raises(ValueError, match="before the last block"):
        loss_curve_from_history({"every": 10, "recon": [3.0, 2.0, 1.0]}, last_step=20)
    # a history that stops short of the steps trained keeps full blocks
    assert loss_curve_from_history({"every": 10, "recon": [3.0, 2.0]}, last_step=300).steps == (10, 20)
    assert loss_curve_from_history({"every": 1, "recon": []}, last_step=0).steps == ()


# -- max_points and KL -----------------------------------------------------------------------
@pytest.mark.parametrize("max_points", [1, 2, 3, 399, 400, 2_000])
def test_max_points(max_points: int) -> None:
    _, history = _history(5_001)
    c = loss_curve_from_history(history, last_step=5_001, max_points=max_points)
    assert 1 <= len(c) <= max_points and c.kl is not None and len(c.kl) == len(c)
    assert c.last_step == 5_001 and list(c.steps) == sorted(set(c.steps))
    full = loss_curve_from_history(history, last_step=5_001)
    assert len(full) == len(history["recon"])  # None keeps every stored point


def test_max_points_must_be_positive() -> None:
    with pytest.raises(ValueError, match="max_points"):
        loss_curve_from_history({"every": 1, "recon": [1.0]}, max_points=0)


def test_kl_is_downsampled_with_recon_and_optional_in_the_dict() -> None:
    c = loss_curve_from_history({"every": 2, "recon": [4.0, 2.0, 1.0], "kl": [1.0, 3.0, 5.0]}, max_points=2)
    assert c.recon == (3.0, 1.0) and c.kl == (2.0, 5.0) and c.steps == (4, 6)
    assert c.to_dict() == {"every": 4, "recon": [3.0, 1.0]}
    assert c.to_dict(kl=True) == {"every": 4, "recon": [3.0, 1.0], "kl": [2.0, 5.0]}
    assert loss_curve_from_history({"every": 1, "recon": [1.0]}).kl is None
    with pytest.raises(ValueError, match="KL"):
        loss_curve_from_history({"every": 1, "recon": [1.0, 2.0], "kl": [1.0]})


def test_round_trip() -> None:
    _, history = _history(3_333)
    c = loss_curve_from_history(history, last_step=3_333, max_points=POINTS)
    assert LossCurve.from_dict(c.to_dict(kl=True), last_step=c.last_step) == c
    assert LossCurve.from_dict(c.to_dict(), last_step=c.last_step) == LossCurve(
        every=c.every, steps=c.steps, recon=c.recon
    )
    with pytest.raises(ValueError, match="steps"):
        LossCurve(every=1, steps=(1,), recon=(1.0, 2.0))


# -- on the artifact ------------------------------------------------------------------------
def test_artifact_loss_curve_uses_its_history_and_steps() -> None:
    _, history = _history(4_321)
    art = _artifact({"steps": 4_321, "loss_history": history})
    assert art.loss_curve() == loss_curve_from_history(history, last_step=4_321)
    assert art.loss_curve(10) == loss_curve_from_history(history, last_step=4_321, max_points=10)
    assert art.loss_curve().last_step == 4_321 and art.loss_curve().kl is not None
    assert len(_artifact({}).loss_curve()) == 0


def test_trained_artifact_curve_matches_its_updates() -> None:
    from autorl.data import make_synthetic_dataset
    from autorl.latent import CVAEConfig, fit_cvae

    art = fit_cvae(
        make_synthetic_dataset(n_episodes=2, seed=3),
        CVAEConfig(fixed_steps=25, hidden_units=(8,), batch_size=16, seed=2),
        progress=False,
    )
    assert art.recon_history is not None
    c = art.loss_curve()
    assert c.steps == tuple(range(1, 26)) and c.recon == tuple(float(x) for x in art.recon_history)
    c4 = art.loss_curve(4)
    assert c4.steps == (7, 14, 21, 25)
    expected = [
        float(np.mean(art.recon_history[a:b], dtype=np.float64)) for a, b in ((0, 7), (7, 14), (14, 21), (21, 25))
    ]
    assert c4.recon == pytest.approx(expected, rel=1e-12)
