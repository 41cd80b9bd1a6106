"""Importing autorl makes OpenMP threads wait passively (unless the user chose a policy).

With ``budget.threads: auto`` a worker's torch threads are its usable cores; libgomp's default
spin-wait then stalls every op behind a thread that a busy neighbour has descheduled (measured
80x slower, see ``autorl/__init__.py``). The variable must be set before torch loads OpenMP.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

_PROBE = "import autorl, os, torch; print(os.environ.get('OMP_WAIT_POLICY'))"


def _probe(env_value: str | None) -> str:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if env_value is not None:
        env["OMP_WAIT_POLICY"] = env_value
    out = subprocess.run(
        [sys.executable, "-c", _PROBE], capture_output=True, text=True, env=env, timeout=120, check=True
    )
    return out.stdout.strip()


@pytest.mark.parametrize(("given", "expected"), [(None, "PASSIVE"), ("ACTIVE", "ACTIVE")])
def test_autorl_sets_a_passive_openmp_wait_policy_unless_one_is_given(given: str | None, expected: str) -> None:
    assert _probe(given) == expected
