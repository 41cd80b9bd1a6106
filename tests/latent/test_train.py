"""CVAE pre-training (autorl.latent._train): stop reasons, history, determinism."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from autorl.data import OfflineDataset
from autorl.errors import NonFiniteLossError
from autorl.latent import CVAEConfig, fit_cvae, replay_plateau
from tests.latent.latent_helpers import TINY, same_weights


def test_fixed_mode_trains_exactly_n_steps(ds: OfflineDataset) -> None:
    art = fit_cvae(ds, CVAEConfig(fixed_steps=60, window=10, **TINY), progress=False)
    m = art.metadata
    assert (art.steps, art.stop_reason) == (60, "fixed")
    assert art.recon_history is not None and art.recon_history.shape == (60,)
    assert art.kl_history is not None and art.kl_history.shape == (60,)
    # checks are recorded (at 20, 30, …, 60) but never stop a fixed run
    assert [c["step"] for c in m["plateau_checks"]] == [20, 30, 40, 50, 60]
    # final losses: means over the last window W=10
    assert m["final_recon_loss"] == pytest.approx(float(np.mean(art.recon_history[-10:], dtype=np.float64)))
    assert m["final_kl_loss"] == pytest.approx(float(np.mean(art.kl_history[-10:], dtype=np.float64)))
    assert m["final_loss"] == pytest.approx(m["final_recon_loss"] + 0.5 * m["final_kl_loss"])
    assert set(m["versions"]) >= {"autorl", "torch", "d3rlpy"}
    assert m["seconds"] > 0 and m["key"] == art.key
    assert m["loss_history"]["every"] == 1 and len(m["loss_history"]["recon"]) == 60


def test_adaptive_stops_on_plateau_where_the_rule_says(ds: OfflineDataset) -> None:
    cfg = CVAEConfig(delta=0.05, window=25, patience=2, max_steps=5_000, **TINY)
    art = fit_cvae(ds, cfg, progress=False)
    assert art.stop_reason == "plateau"
    assert art.recon_history is not None
    # replaying the recorded per-step history through the rule stops at the same step
    det = replay_plateau(art.recon_history, delta=0.05, window=25, patience=2)
    assert det.stopped_at == art.steps == art.metadata["plateau_step"]
    assert art.steps % 25 == 0 and art.steps >= 3 * 25
    last = art.metadata["plateau_checks"][-1]
    assert last["step"] == art.steps and last["counter"] == 2


def test_adaptive_hits_max_steps(ds: OfflineDataset) -> None:
    art = fit_cvae(ds, CVAEConfig(delta=0.05, window=1_000, patience=2, max_steps=40, **TINY), progress=False)
    assert (art.steps, art.stop_reason, art.metadata["plateau_checks"]) == (40, "max_steps", [])


def test_deterministic_for_a_seed_on_cpu(ds: OfflineDataset) -> None:
    cfg = CVAEConfig(fixed_steps=30, seed=11, **TINY)
    torch.manual_seed(123)
    before = torch.random.get_rng_state()
    threads = torch.get_num_threads()
    a = fit_cvae(ds, cfg, progress=False, num_threads=1)
    # the caller's RNG and thread count are left as they were
    assert torch.equal(torch.random.get_rng_state(), before)
    assert torch.get_num_threads() == threads
    b = fit_cvae(ds, cfg, progress=False, num_threads=2)
    assert same_weights(a, b)
    assert a.recon_history is not None and b.recon_history is not None
    np.testing.assert_array_equal(a.recon_history, b.recon_history)
    c = fit_cvae(ds, dataclasses.replace(cfg, seed=12), progress=False)
    assert not same_weights(a, c)


def test_progress_bar_shows_steps_loss_and_delta(ds: OfflineDataset, capsys: pytest.CaptureFixture[str]) -> None:
    fit_cvae(ds, CVAEConfig(fixed_steps=200, window=50, **TINY), progress=True)
    err = capsys.readouterr().err
    assert "200/200" in err and "recon=" in err and "delta=" in err
    assert "plateau check @ 100: μ_prev=" in err and "Δ=" in err


def test_non_finite_loss_raises_with_the_step(ds: OfflineDataset) -> None:
    bad = dataclasses.replace(ds, observations=ds.observations * np.float32(1e30))
    with pytest.raises(NonFiniteLossError, match="step"):
        fit_cvae(bad, CVAEConfig(fixed_steps=50, learning_rate=1.0, optimizer="sgd", **TINY), progress=False)
