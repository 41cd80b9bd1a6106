"""Start-up notices of gymnasium-robotics and the old gym are silenced; our own warnings are not.

The notices are printed at import time, once per process, so each check runs a fresh
interpreter (the first one shows they do appear without :func:`autorl._quiet.quiet`).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ADROIT = "reward functions were updated in v1.2.1"
GYM = "Gym has been unmaintained since 2022"

# imports d3rlpy (which imports gym) and gymnasium-robotics, then warns from an autorl module
_IMPORTS_AND_WARN = """
import warnings
import d3rlpy, gymnasium_robotics
warnings.warn_explicit("autorl-own-warning", UserWarning, "autorl/_probe.py", 1, module="autorl._probe")
warnings.warn_explicit("autorl-runtime-warning", RuntimeWarning, "autorl/_probe.py", 2, module="autorl._probe")
"""


def _run(code: str) -> str:
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=300, check=True
    )
    return proc.stdout + proc.stderr


def test_the_notices_appear_without_quiet() -> None:
    out = _run(_IMPORTS_AND_WARN)
    assert ADROIT in out and GYM in out  # else this file tests nothing: the packages changed


def test_the_cli_entry_point_silences_them_and_keeps_our_warnings() -> None:
    probe = textwrap.indent(_IMPORTS_AND_WARN, "    ")
    out = _run(
        f"""
import sys
from autorl.cli import app, main

@app.command("probe-imports", hidden=True)
def probe_imports() -> None:
{probe}

sys.argv = ["autorl", "probe-imports"]
try:
    main()
except SystemExit as exc:
    assert not exc.code, exc.code
"""
    )
    assert ADROIT not in out and GYM not in out, out
    assert "UserWarning: autorl-own-warning" in out and "RuntimeWarning: autorl-runtime-warning" in out


def test_quiet_is_idempotent_and_only_drops_those_notices() -> None:
    import farama_notifications
    import gym_notices.notices

    from autorl._quiet import quiet

    gymnasium_notices = dict(farama_notifications.notifications.get("gymnasium", {}))
    quiet()
    quiet()
    assert "gymnasium_robotics" not in farama_notifications.notifications
    assert gym_notices.notices.notices == {}
    assert farama_notifications.notifications.get("gymnasium", {}) == gymnasium_notices


def test_importing_autorl_first_silences_them() -> None:
    out = _run("import autorl\n" + _IMPORTS_AND_WARN)
    assert ADROIT not in out and GYM not in out
    assert "autorl-own-warning" in out


@pytest.mark.slow
def test_a_benchmark_and_its_worker_processes_print_no_banner(tmp_path: Path) -> None:
    """``benchmarks/batched.py`` at its smallest size: its spawned workers import d3rlpy afresh."""
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run(
        [sys.executable, str(root / "benchmarks" / "batched.py"), "--ks", "1", "--steps", "2", "--eval-every", "2",
         "--seeds", "1", "--episodes", "1", "--data-episodes", "10", "--cvae-steps", "2", "--precision", "fp32"],
        capture_output=True, text=True, timeout=600, cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "batched fp32" in proc.stdout  # it ran its workers
    assert GYM not in proc.stderr and ADROIT not in proc.stderr, proc.stderr[-2000:]
