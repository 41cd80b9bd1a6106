"""The adaptive warm-up's stopping rule: a reconstruction-loss plateau detector.

Pure Python (no torch, no numpy, no clock), so the rule is unit-tested on hand-worked loss
sequences. It implements Algorithm 2, lines 4–10 as made exact in DESIGN.md §3 ("Plateau
rule"): keep the loss history L; after each update, when |L| is a multiple of W and
|L| ≥ 2W, compare the means of the last two *full* windows

    μ_curr = mean(L[-W:]),   μ_prev = mean(L[-2W:-W]),   Δ = (μ_prev − μ_curr) / μ_prev,

then ``c += 1`` if Δ < δ else ``c = 0``, and stop once ``c ≥ P``.

Deviation from the paper, on purpose: Algorithm 2, line 6 writes μ_curr = Mean(L[-W:-1]),
which in Python slicing drops the newest loss and averages W − 1 values against a W-value
μ_prev. We average the full window L[-W:] so both means cover exactly W updates.

Only the current and the previous window are kept (O(W) memory, not O(steps)); window means
are exact-rounded sums (``math.fsum``) divided by W, so the result does not depend on the
order of floating-point accumulation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from autorl.errors import NonFiniteLossError, SpecError

__all__ = ["PlateauCheck", "PlateauDetector"]


@dataclass(frozen=True, kw_only=True)
class PlateauCheck:
    """One evaluation of the plateau rule (Algorithm 2, lines 5–8)."""

    step: int
    """|L| at the check: the number of updates so far (a multiple of W, ≥ 2W)."""
    mu_prev: float
    """Mean of L[-2W:-W], the previous full window."""
    mu_curr: float
    """Mean of L[-W:], the window just completed."""
    delta: float
    """Relative improvement Δ = (μ_prev − μ_curr) / μ_prev (Equation 8)."""
    counter: int
    """Patience counter c after this check (Algorithm 2, line 8)."""
    plateau: bool
    """Whether Δ < δ at this check."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "mu_prev": self.mu_prev,
            "mu_curr": self.mu_curr,
            "delta": self.delta,
            "counter": self.counter,
            "plateau": self.plateau,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PlateauCheck:
        return cls(
            step=int(data["step"]),
            mu_prev=float(data["mu_prev"]),
            mu_curr=float(data["mu_curr"]),
            delta=float(data["delta"]),
            counter=int(data["counter"]),
            plateau=bool(data["plateau"]),
        )


def relative_improvement(mu_prev: float, mu_curr: float) -> float:
    """Δ of Equation 8; 0.0 when μ_prev is 0 (nothing left to improve counts as a plateau)."""
    if mu_prev == 0.0:
        return 0.0
    return (mu_prev - mu_curr) / mu_prev


class PlateauDetector:
    """Decides when the CVAE's reconstruction loss has stopped improving.

    Feed it one loss per update; :meth:`update` returns True once training should stop
    (Algorithm 2, line 10) and keeps returning True afterwards. Checks go on being made and
    recorded if more losses are fed (fixed-step mode uses this to record where the adaptive
    rule would have stopped: :attr:`stopped_at`).

    Args:
        delta: Threshold δ on the relative improvement between consecutive windows.
        window: Window size W in updates; checks happen at |L| = 2W, 3W, 4W, …
        patience: P, the number of consecutive checks with Δ < δ that stop training.

    Example:
        >>> det = PlateauDetector(delta=0.05, window=2, patience=1)
        >>> [det.update(x) for x in [4.0, 4.0, 2.0, 2.0, 1.9, 1.9]]
        [False, False, False, False, False, False]
        >>> [(c.step, c.delta, c.counter) for c in det.checks]
        [(4, 0.5, 0), (6, 0.050000000000000044, 0)]

        The last check has Δ = 0.05 in real arithmetic but 0.05000000000000004 in floats, so
        it is not < δ; a seventh and eighth loss of 1.9 give Δ = 0 and stop:

        >>> det.update(1.9), det.update(1.9)
        (False, True)
    """

    def __init__(self, *, delta: float, window: int, patience: int) -> None:
        if isinstance(delta, bool) or not isinstance(delta, (int, float)) or not math.isfinite(delta):
            raise SpecError(f"delta: must be a finite number, got {delta!r}")
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise SpecError(f"window: must be an integer ≥ 1, got {window!r}")
        if isinstance(patience, bool) or not isinstance(patience, int) or patience < 1:
            raise SpecError(f"patience: must be an integer ≥ 1, got {patience!r}")
        self.delta = float(delta)
        self.window = window
        self.patience = patience
        self._steps = 0
        self._counter = 0
        self._current: list[float] = []
        self._prev_mean: float | None = None
        self._stopped_at: int | None = None
        self._checks: list[PlateauCheck] = []

    # -- state -----------------------------------------------------------------------------
    @property
    def steps(self) -> int:
        """|L|: how many losses have been fed."""
        return self._steps

    @property
    def counter(self) -> int:
        """The patience counter c."""
        return self._counter

    @property
    def checks(self) -> list[PlateauCheck]:
        """Every check made so far, oldest first (a copy)."""
        return list(self._checks)

    @property
    def last_check(self) -> PlateauCheck | None:
        return self._checks[-1] if self._checks else None

    @property
    def stopped(self) -> bool:
        """Whether the stop condition c ≥ P has been met."""
        return self._stopped_at is not None

    @property
    def stopped_at(self) -> int | None:
        """|L| at which the rule fired, or None."""
        return self._stopped_at

    # -- the rule --------------------------------------------------------------------------
    def update(self, loss: float) -> bool:
        """Append one loss (Algorithm 2, line 4) and apply lines 5–10.

        Returns:
            True when training should stop (c ≥ P), now or at an earlier update.

        Raises:
            NonFiniteLossError: ``loss`` is NaN or infinite.
        """
        value = float(loss)
        if not math.isfinite(value):
            raise NonFiniteLossError(f"reconstruction loss is {value} at update {self._steps + 1}")
        self._steps += 1
        self._current.append(value)
        if len(self._current) < self.window:
            return self.stopped
        # a full window ends at this update: |L| is a multiple of W (Algorithm 2, line 5)
        mu_curr = math.fsum(self._current) / self.window
        self._current = []
        mu_prev, self._prev_mean = self._prev_mean, mu_curr
        if mu_prev is None:  # |L| = W: no previous window to compare with yet
            return self.stopped
        delta = relative_improvement(mu_prev, mu_curr)  # line 7
        plateau = delta < self.delta
        self._counter = self._counter + 1 if plateau else 0  # line 8
        self._checks.append(
            PlateauCheck(
                step=self._steps,
                mu_prev=mu_prev,
                mu_curr=mu_curr,
                delta=delta,
                counter=self._counter,
                plateau=plateau,
            )
        )
        if self._counter >= self.patience and self._stopped_at is None:  # line 10
            self._stopped_at = self._steps
        return self.stopped


def replay_plateau(losses: Any, *, delta: float, window: int, patience: int) -> PlateauDetector:
    """Run a detector over a whole recorded loss history, stopping where it would have stopped.

    Training does not depend on (δ, W, P), only *when* it stops does, so replaying the
    per-step history of one long run gives the exact stopping step of every (δ, W, P) with
    the same seed (used by ``benchmarks/cvae.py``).
    """
    det = PlateauDetector(delta=delta, window=window, patience=patience)
    for x in losses:
        if det.update(float(x)):
            break
    return det
