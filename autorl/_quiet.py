"""A newcomer's first screen is ours: :func:`quiet` silences two third-party start-up notices.

Both are ``print(..., file=sys.stderr)`` at *import time*, looked up in a dict of notices
that the printing package reads when it is first imported in a process; neither honours an
environment variable or a warnings filter:

* ``gymnasium_robotics/__init__.py`` prints ``farama_notifications.notifications
  ["gymnasium_robotics"][version]``: "AdroitHandRelocateDense-v1, … reward functions were
  updated in v1.2.1 …" (about Adroit envs we never use);
* ``gym/__init__.py`` (the unmaintained ``gym`` 0.26, imported by ``d3rlpy.types``) prints
  ``gym_notices.notices.notices[version]``: the four-line "Gym has been unmaintained since
  2022 …" banner.

:func:`quiet` removes those entries before the packages are imported, so nothing is printed
and nothing else is swallowed: no stream is redirected, no warnings filter changes, so our
own ``UserWarning``/``RuntimeWarning`` s (and every other package's warnings) stay visible.
It imports only the two tiny notice modules (never gym, gymnasium or d3rlpy), is idempotent
and cheap, and must run in every process before the first ``import d3rlpy`` /
``gymnasium_robotics``: the CLI calls it when ``autorl.cli`` is imported (which a spawn or
forkserver child of the CLI re-imports first), worker entry points call it first thing.

Lives at the bottom of the house (stdlib plus the two notice packages, both optional).
"""

from __future__ import annotations

import contextlib

__all__ = ["quiet"]

_FARAMA_PROJECTS = ("gymnasium_robotics",)
"""Projects whose ``farama_notifications`` entries we drop (gymnasium's own are kept)."""


def quiet() -> None:
    """Drop the gymnasium-robotics Adroit notice and the old ``gym`` banner for this process.

    Safe to call any number of times, from any process, before or after those packages are
    imported (after, it is too late for that process's banner but harmless).

    Example:
        >>> quiet()
        >>> quiet()  # idempotent
    """
    with contextlib.suppress(Exception):  # not installed, or another layout: nothing to silence
        from farama_notifications import notifications  # type: ignore[import-untyped]

        for project in _FARAMA_PROJECTS:
            notifications.pop(project, None)
    with contextlib.suppress(Exception):
        import gym_notices.notices as gym_notices  # type: ignore[import-untyped]

        gym_notices.notices.clear()
