"""The plateau rule on hand-worked loss sequences (DESIGN.md §3, Algorithm 2 lines 5–10).

Each test spells out the window means, Δ at each check and the counter, and asserts the
exact step at which the detector says stop.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from autorl.errors import NonFiniteLossError, SpecError
from autorl.latent import PlateauDetector, replay_plateau


def run(losses: list[float], **kw: float | int) -> tuple[int | None, PlateauDetector]:
    """Feed losses one by one; return the first update (1-based) where update() said stop."""
    det = PlateauDetector(**kw)  # type: ignore[arg-type]
    for i, x in enumerate(losses, start=1):
        if det.update(x):
            return i, det
    return None, det


def test_flat_stops_after_patience_checks() -> None:
    # W=3: windows [1,1,1] [1,1,1] ...; every check has Δ = 0 < δ.
    # P=1: first check at |L| = 2W = 6 → c=1 → stop at 6.
    stop, det = run([1.0] * 30, delta=0.01, window=3, patience=1)
    assert stop == 6
    assert [(c.step, c.mu_prev, c.mu_curr, c.delta, c.counter) for c in det.checks] == [(6, 1.0, 1.0, 0.0, 1)]
    # P=2: checks at 6 (c=1) and 9 (c=2) → stop at 9; P=3 → 12, i.e. (P + 1)·W
    assert run([1.0] * 30, delta=0.01, window=3, patience=2)[0] == 9
    assert run([1.0] * 30, delta=0.01, window=3, patience=3)[0] == 12


def test_steadily_falling_never_stops() -> None:
    # window means halve: 8, 4, 2, 1, 0.5 → Δ = 0.5 at every check ≥ δ = 0.06 → c stays 0
    losses = [m for m in (8.0, 4.0, 2.0, 1.0, 0.5) for _ in range(2)]
    stop, det = run(losses, delta=0.06, window=2, patience=1)
    assert stop is None
    assert [(c.step, c.delta, c.counter) for c in det.checks] == [(4, 0.5, 0), (6, 0.5, 0), (8, 0.5, 0), (10, 0.5, 0)]


def test_falling_then_flattening() -> None:
    # W=2, P=2, δ=0.06; window means 8, 4, 2, 1.9, 1.89:
    #   |L|=4: Δ=(8-4)/8=0.5 c=0;  6: (4-2)/4=0.5 c=0;  8: (2-1.9)/2=0.05 c=1;
    #   10: (1.9-1.89)/1.9≈0.0053 c=2 ≥ P → stop at 10
    losses = [8.0, 8.0, 4.0, 4.0, 2.0, 2.0, 1.9, 1.9, 1.89, 1.89, 1.0, 1.0]
    stop, det = run(losses, delta=0.06, window=2, patience=2)
    assert stop == 10
    assert [c.counter for c in det.checks] == [0, 0, 1, 2]
    assert det.checks[2].delta == pytest.approx(0.05)
    assert det.checks[3].delta == pytest.approx(0.01 / 1.9)


def test_noisy_counter_resets() -> None:
    # W=2 with ±a noise inside each window (the means are what count), δ=0.05, P=2.
    # means 100, 99, 79.2, 78.408, 78.408 → Δ = 0.01 (c=1), 0.2 (c=0 reset), 0.01 (c=1), 0 (c=2)
    means = [100.0, 99.0, 79.2, 78.408, 78.408, 50.0]
    losses = []
    for m, a in zip(means, [3.0, 7.0, 0.5, 10.0, 2.5, 1.0], strict=True):
        losses += [m + a, m - a]
    stop, det = run(losses, delta=0.05, window=2, patience=2)
    assert stop == 10
    assert [c.step for c in det.checks] == [4, 6, 8, 10]
    assert [c.counter for c in det.checks] == [1, 0, 1, 2]
    assert [c.plateau for c in det.checks] == [True, False, True, True]
    assert det.checks[0].delta == pytest.approx(0.01)
    assert det.checks[1].delta == pytest.approx(0.2)


def test_rising_loss_counts_as_plateau() -> None:
    # means 1 then 2: Δ = (1 - 2)/1 = -1 < δ → c=1; P=1 stops at 2W = 8
    stop, det = run([1.0] * 4 + [2.0] * 4 + [3.0] * 4, delta=0.03, window=4, patience=1)
    assert stop == 8
    assert det.checks[0].delta == -1.0


def test_window_boundaries() -> None:
    det = PlateauDetector(delta=0.5, window=5, patience=1)
    # no check before |L| = 2W (the first window has nothing to compare with), none between multiples
    for _ in range(9):
        assert det.update(1.0) is False
    assert det.checks == []
    assert det.update(1.0) is True  # |L| = 10 = 2W: Δ = 0 → c = 1 = P
    assert det.stopped_at == 10
    assert [c.step for c in det.checks] == [10]
    # W = 1 checks after every update from the second one
    stop, det1 = run([2.0, 1.0, 1.0], delta=0.1, window=1, patience=1)
    assert stop == 3
    assert [(c.step, c.delta) for c in det1.checks] == [(2, 0.5), (3, 0.0)]


def test_a_window_straddling_the_plateau_point_uses_whole_windows() -> None:
    # W=3: windows are [1..3], [4..6], [7..9]: a drop at update 5 belongs to the 2nd window.
    # means: 10, (10+1+1)/3=4, 1 → Δ(6)=0.6, Δ(9)=0.75 → no plateau (δ=0.5), then flat → stop at 12
    losses = [10.0, 10.0, 10.0, 10.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    stop, det = run(losses, delta=0.5, window=3, patience=1)
    assert stop == 12
    assert [(c.step, c.mu_curr) for c in det.checks] == [(6, 4.0), (9, 1.0), (12, 1.0)]
    assert [c.delta for c in det.checks] == [pytest.approx(0.6), pytest.approx(0.75), 0.0]


def test_full_window_not_the_papers_off_by_one() -> None:
    # Algorithm 2 line 6 reads μ_curr = Mean(L[-W:-1]), which would drop the newest loss:
    # for W=2 and L=[1, 1, 1, 0.5] that gives μ_curr=1, Δ=0 (a plateau). We average the full
    # window: μ_curr = 0.75, Δ = 0.25 — no plateau at δ = 0.1 (DESIGN.md §3).
    stop, det = run([1.0, 1.0, 1.0, 0.5], delta=0.1, window=2, patience=1)
    assert stop is None
    assert det.checks[0].mu_curr == 0.75
    assert det.checks[0].delta == 0.25


def test_keeps_returning_true_and_recording_after_stop() -> None:
    det = PlateauDetector(delta=0.1, window=1, patience=1)
    assert det.update(1.0) is False
    assert det.update(1.0) is True
    assert det.update(0.1) is True  # stays stopped; the check is still recorded
    assert det.stopped_at == 2
    assert [(c.step, c.counter) for c in det.checks] == [(2, 1), (3, 0)]


def test_zero_previous_mean_is_a_plateau() -> None:
    stop, det = run([0.0, 0.0, 0.0, 0.0], delta=0.01, window=2, patience=1)
    assert stop == 4
    assert det.checks[0].delta == 0.0


def test_non_finite_loss_is_an_error() -> None:
    det = PlateauDetector(delta=0.1, window=2, patience=1)
    det.update(1.0)
    with pytest.raises(NonFiniteLossError, match="update 2"):
        det.update(math.nan)
    with pytest.raises(NonFiniteLossError):
        det.update(math.inf)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"delta": math.nan, "window": 2, "patience": 1}, "delta"),
        ({"delta": 0.1, "window": 0, "patience": 1}, "window"),
        ({"delta": 0.1, "window": 2.5, "patience": 1}, "window"),
        ({"delta": 0.1, "window": 2, "patience": 0}, "patience"),
        ({"delta": 0.1, "window": 2, "patience": True}, "patience"),
    ],
)
def test_invalid_settings_name_the_field(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(SpecError, match=f"^{field}:"):
        PlateauDetector(**kwargs)  # type: ignore[arg-type]


def test_check_roundtrips_through_dict() -> None:
    _, det = run([1.0] * 4, delta=0.1, window=2, patience=1)
    c = det.checks[0]
    assert type(c).from_dict(c.to_dict()) == c


def _naive_stop(losses: list[float], delta: float, window: int, patience: int) -> int | None:
    """DESIGN.md's rule written with Python slices over the whole history."""
    hist: list[float] = []
    c = 0
    for x in losses:
        hist.append(x)
        n = len(hist)
        if n % window == 0 and n >= 2 * window:
            cur = math.fsum(hist[-window:]) / window
            prev = math.fsum(hist[-2 * window : -window]) / window
            d = 0.0 if prev == 0 else (prev - cur) / prev
            c = c + 1 if d < delta else 0
            if c >= patience:
                return n
    return None


@settings(max_examples=200, deadline=None)
@given(
    losses=st.lists(st.floats(min_value=0.0, max_value=10.0), min_size=0, max_size=80),
    delta=st.floats(min_value=0.0, max_value=0.9),
    window=st.integers(min_value=1, max_value=6),
    patience=st.integers(min_value=1, max_value=3),
)
def test_matches_the_rule_written_with_slices(losses: list[float], delta: float, window: int, patience: int) -> None:
    stop, _ = run(losses, delta=delta, window=window, patience=patience)
    assert stop == _naive_stop(losses, delta, window, patience)
    replayed = replay_plateau(losses, delta=delta, window=window, patience=patience)
    assert replayed.stopped_at == stop
