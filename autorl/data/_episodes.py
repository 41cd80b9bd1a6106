"""The episode-end rule of the dataset contract (Section 4.2), shared by rollout and evaluation.

This module owns how an episode ends. Fetch dense envs never terminate by themselves, so:
success read from ``info["is_success"]`` after at least :data:`MIN_SUCCESS_STEPS` steps ends
the episode with ``terminal=True, timeout=False``; otherwise reaching the step limit ends it
with ``terminal=False, timeout=True``; never both. Data collection
(:func:`~autorl.data.rollout_episode`) and policy evaluation (:mod:`autorl.policy._evaluate`)
call :func:`episode_end` after every env step, so a dataset episode and an evaluation episode
end on the same step with the same flags. Tasks outside the Fetch table end as the env says
(:func:`env_episode_end`); :func:`task_episode_end` picks the task's rule.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

__all__ = ["MIN_SUCCESS_STEPS", "EpisodeEnd", "env_episode_end", "episode_end", "task_episode_end"]

MIN_SUCCESS_STEPS = 2
"""Success ends an episode only after at least this many steps (Section 4.2)."""


class EpisodeEnd(NamedTuple):
    """How an episode stands after a step: the dataset's ``terminal`` / ``timeout`` flags."""

    terminal: bool
    """Ended on success (``info["is_success"]`` after at least :data:`MIN_SUCCESS_STEPS` steps)."""
    timeout: bool
    """Ended at the step limit without success."""

    @property
    def done(self) -> bool:
        """Whether the episode ended (on success or at the step limit)."""
        return self.terminal or self.timeout


def env_episode_end(*, terminated: bool, truncated: bool, steps: int, max_steps: int | None = None) -> EpisodeEnd:
    """The rule of non-Fetch tasks: episodes end as the env says (``terminated`` wins over the limit)."""
    at_limit = bool(truncated) or (max_steps is not None and int(steps) >= max_steps)
    return EpisodeEnd(terminal=bool(terminated), timeout=at_limit and not terminated)


def task_episode_end(
    task: Any, info: Mapping[str, Any], *, steps: int, terminated: bool, truncated: bool
) -> EpisodeEnd:
    """The episode-end rule of ``task``: Fetch's success rule, or the env's own flags."""
    if task.episode_rule == "success":
        return episode_end(info, steps=steps, truncated=truncated, max_steps=task.max_episode_steps)
    return env_episode_end(terminated=terminated, truncated=truncated, steps=steps, max_steps=task.max_episode_steps)


def episode_end(info: Mapping[str, Any], *, steps: int, truncated: bool, max_steps: int | None = None) -> EpisodeEnd:
    """Apply the episode-end rule to the step just taken; pure.

    Success wins over the step limit: a success on the last allowed step is ``terminal``.

    Args:
        info: the ``info`` dict the env's ``step`` returned; success is
            ``bool(info.get("is_success", 0.0))``.
        steps: steps taken in this episode, the one just taken included (1 after the first).
        truncated: the env's ``truncated`` flag (its time limit).
        max_steps: the task's step limit, also applied here when given (``steps >= max_steps``).

    Returns:
        ``EpisodeEnd(terminal, timeout)``; both false while the episode goes on, never both true.

    Example:
        >>> episode_end({"is_success": 1.0}, steps=1, truncated=False)
        EpisodeEnd(terminal=False, timeout=False)
        >>> episode_end({"is_success": 1.0}, steps=2, truncated=False)
        EpisodeEnd(terminal=True, timeout=False)
        >>> episode_end({"is_success": 0.0}, steps=50, truncated=True).timeout
        True
    """
    terminal = bool(info.get("is_success", 0.0)) and int(steps) >= MIN_SUCCESS_STEPS
    at_limit = bool(truncated) or (max_steps is not None and int(steps) >= max_steps)
    return EpisodeEnd(terminal=terminal, timeout=at_limit and not terminal)
