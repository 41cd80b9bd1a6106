"""The episode-end rule of the dataset contract (Section 4.2): one pure helper, every edge."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from autorl.data import MIN_SUCCESS_STEPS, EpisodeEnd, episode_end

GOING_ON = EpisodeEnd(terminal=False, timeout=False)
TERMINAL = EpisodeEnd(terminal=True, timeout=False)
TIMEOUT = EpisodeEnd(terminal=False, timeout=True)

SUCCESS = {"is_success": 1.0}
FAILURE = {"is_success": 0.0}


def test_min_success_steps_is_the_papers_two() -> None:
    assert MIN_SUCCESS_STEPS == 2


@pytest.mark.parametrize(
    ("info", "steps", "truncated", "max_steps", "expected"),
    [
        # success at step 1 is not terminal: the episode goes on
        (SUCCESS, 1, False, None, GOING_ON),
        (SUCCESS, 1, False, 50, GOING_ON),
        # success from step 2 on is terminal
        (SUCCESS, 2, False, None, TERMINAL),
        (SUCCESS, 2, False, 50, TERMINAL),
        (SUCCESS, 30, False, 50, TERMINAL),
        # success on the last allowed step wins over the limit: terminal, not timeout
        (SUCCESS, 50, True, None, TERMINAL),
        (SUCCESS, 50, False, 50, TERMINAL),
        (SUCCESS, 50, True, 50, TERMINAL),
        # no success: timeout at the limit (the env's truncation or max_steps), nothing before
        (FAILURE, 1, False, 50, GOING_ON),
        (FAILURE, 49, False, 50, GOING_ON),
        (FAILURE, 50, True, None, TIMEOUT),
        (FAILURE, 50, False, 50, TIMEOUT),
        (FAILURE, 50, True, 50, TIMEOUT),
        (FAILURE, 50, False, None, GOING_ON),  # no limit given and the env did not truncate
        # a 1-step limit: success at step 1 does not count, so it is a timeout
        (SUCCESS, 1, True, None, TIMEOUT),
        (SUCCESS, 1, False, 1, TIMEOUT),
        # no is_success key at all is no success
        ({}, 2, False, 50, GOING_ON),
        ({}, 50, True, 50, TIMEOUT),
    ],
)
def test_episode_end_rule(
    info: dict[str, Any], steps: int, truncated: bool, max_steps: int | None, expected: EpisodeEnd
) -> None:
    end = episode_end(info, steps=steps, truncated=truncated, max_steps=max_steps)
    assert end == expected
    assert end.done == (expected != GOING_ON)
    assert not (end.terminal and end.timeout)


def test_episode_end_accepts_numpy_flags_and_returns_plain_bools() -> None:
    # what the Fetch envs and a vector env's counters actually hand over
    end = episode_end({"is_success": np.float64(1.0)}, steps=np.int64(2), truncated=np.bool_(False))  # type: ignore[arg-type]
    assert end == TERMINAL
    assert type(end.terminal) is bool and type(end.timeout) is bool
    end = episode_end({"is_success": np.float32(0.0)}, steps=np.int64(50), truncated=np.bool_(True))  # type: ignore[arg-type]
    assert end == TIMEOUT
    assert type(end.terminal) is bool and type(end.timeout) is bool


def test_never_both_over_every_combination() -> None:
    for success in (0.0, 1.0):
        for steps in range(1, 6):
            for truncated in (False, True):
                for max_steps in (None, 1, 3, 5):
                    end = episode_end({"is_success": success}, steps=steps, truncated=truncated, max_steps=max_steps)
                    assert not (end.terminal and end.timeout)
                    assert end.terminal == (success == 1.0 and steps >= MIN_SUCCESS_STEPS)
                    at_limit = truncated or (max_steps is not None and steps >= max_steps)
                    assert end.timeout == (at_limit and not end.terminal)
