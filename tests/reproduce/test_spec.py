"""Reproduction specs (autorl.reproduce._spec): errors name the key path; scales; configuration names."""

from __future__ import annotations

from typing import Any

import pytest
import yaml

from autorl import reproduce as rp
from autorl.errors import SpecError
from autorl.reproduce import parse_reproduce_spec, plan_reproduction
from tests.reproduce.reproduce_helpers import STUDIES, TASK_SPECS, spec_body


@pytest.mark.parametrize(
    ("body", "message"),
    [
        (
            spec_body(
                scales={"smoke": {"total_steps": 1, "window_scale": 0.1, "dataset": {"collect": {"episodes": 2}}}}
            ),
            "scales.smoke.total_steps: must be ≥ 2",
        ),
        (
            spec_body(
                scales={
                    "smoke": {
                        "total_steps": 600,
                        "window_scale": 0.004,
                        "dataset": {"collect": {"episodes": 2}},
                        "x": 1,
                    }
                }
            ),
            "scales.smoke.x: unknown key",
        ),
        (
            spec_body(
                scales={"smoke": {"total_steps": 600, "window_scale": 0.1, "dataset": {"collect": {"episodes": 2}}}}
            ),
            "scales.smoke.window_scale: adaptive-3-5k uses W = 500",
        ),
        (
            spec_body(
                scales={"smoke": {"total_steps": 600, "window_scale": 0.004, "dataset": {"collect": {"episodes": 0}}}}
            ),
            "scales.smoke.dataset.collect.episodes: must be an integer ≥ 1, got 0",
        ),
        (
            spec_body(
                scales={
                    "smoke": {
                        "total_steps": 600,
                        "window_scale": 0.004,
                        "dataset": {"collect": {"behaviour": "ddpg-her", "ddpg_her": {"train_reward": "shaped"}}},
                    }
                }
            ),
            "scales.smoke.dataset.collect.ddpg_her.train_reward: must be one of dense, sparse, got 'shaped'",
        ),
        (
            spec_body(
                scales={"tiny": {"total_steps": 600, "window_scale": 0.004, "dataset": {"collect": {"episodes": 2}}}}
            ),
            "scales.tiny:",
        ),
        (spec_body(alpha=0.0), "alpha: must be > 0"),
        (spec_body(task="FetchNope"), "task:"),
        (spec_body(policy={"gamma": 2.0}), "policy.gamma: must be in (0, 1]"),
        (spec_body(policy={"nope": 1}), "policy.nope: unknown key; known: "),
        (spec_body(adaptive=[{"delta": 0.03, "window": 5000}, {"delta": 0.03, "window": 5000}]), "adaptive:"),
        ({"name": "no top-level key"}, "single top-level key 'reproduce'"),
        (
            spec_body(
                scales={"smoke": {"total_steps": 600, "window_scale": "half", "dataset": {"collect": {"episodes": 2}}}}
            ),
            "scales.smoke.window_scale: must be a number in (0, 1] or 'proportional', got 'half'",
        ),
        (
            spec_body(
                scales={"smoke": {"total_steps": 600, "window_scale": 1.5, "dataset": {"collect": {"episodes": 2}}}}
            ),
            "scales.smoke.window_scale: must be a number in (0, 1] or 'proportional', got 1.5",
        ),
        (spec_body(results="{task}-{nope}"), "results: may use only the fields {task} and {scale}"),
        (spec_body(results="../escape"), "results:"),
    ],
)
def test_spec_errors_name_the_key_path(body: dict[str, Any], message: str) -> None:
    with pytest.raises(SpecError) as err:
        parse_reproduce_spec(body, source="s.yaml")
    assert str(err.value).startswith("s.yaml: ")
    assert message in str(err.value)


def test_unknown_scale_and_missing_scale() -> None:
    spec = parse_reproduce_spec(spec_body())
    with pytest.raises(SpecError, match="scale: must be one of"):
        plan_reproduction(spec, "huge")
    with pytest.raises(SpecError, match=r"scales\.cpu: this spec defines only smoke"):
        plan_reproduction(spec, "cpu")


def test_adaptive_names() -> None:
    assert rp.adaptive_name(0.03, 5_000) == "adaptive-3-5k"
    assert rp.adaptive_name(0.06, 10_000) == "adaptive-6-10k"
    assert rp.adaptive_name(0.10, 15_000) == "adaptive-10-15k"
    assert plan_reproduction(parse_reproduce_spec(spec_body()), "smoke").conservative == "adaptive-3-5k"


def test_study_spec_test_skips_reproduction_specs() -> None:
    for name in TASK_SPECS.values():
        assert list(yaml.safe_load((STUDIES / name).read_text())) == ["reproduce"]
