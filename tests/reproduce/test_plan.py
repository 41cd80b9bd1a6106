"""The reproduction plan (autorl.reproduce._plan): the five configurations at every scale, the paper's CVAE configs."""

from __future__ import annotations

import pytest
import yaml

from autorl.errors import SpecError
from autorl.reproduce import (
    CONFIGURATION_NAMES,
    PAPER_TOTAL_STEPS,
    load_reproduce_spec,
    parse_reproduce_spec,
    parse_window_scale,
    plan_reproduction,
    results_dir_name,
)
from tests.reproduce.reproduce_helpers import STUDIES, TASK_SPECS


@pytest.mark.parametrize("task", sorted(TASK_SPECS))
def test_shipped_specs_plan_the_five_configurations(task: str) -> None:
    spec = load_reproduce_spec(STUDIES / TASK_SPECS[task])
    assert spec.task == task
    assert set(spec.scales) == {"smoke", "cpu", "paper"}
    for scale in ("smoke", "cpu", "paper"):
        plan = plan_reproduction(spec, scale)
        assert [c.name for c in plan.configurations] == list(CONFIGURATION_NAMES)
        assert plan.warmup_steps + plan.policy_steps == plan.total_steps
        assert plan.warmup_steps == round(0.5 * plan.total_steps)
        fixed = plan.configuration("fixed")
        assert fixed.cvae_fixed_steps == plan.warmup_steps  # "for the baseline's warm-up steps"
        for c in plan.configurations[2:]:
            assert c.window == max(1, round(c.window_paper * plan.window_scale))
            assert c.patience == 2 and c.cvae_max_steps == plan.warmup_steps
    paper = plan_reproduction(spec, "paper")
    assert paper.total_steps == 1_000_000 and paper.window_scale == 1.0
    assert [c.window for c in paper.configurations[2:]] == [5_000, 10_000, 15_000]
    assert spec.scale("paper").dataset.collect.behaviour == "ddpg-her"
    cpu = plan_reproduction(spec, "cpu")
    assert [c.window for c in cpu.configurations[2:]] == [500, 1_000, 1_500]
    assert cpu.evaluation["n_seeds"] == 10 and cpu.evaluation["n_episodes"] == 10


def test_cvae_configs_match_the_paper() -> None:
    plan = plan_reproduction(load_reproduce_spec(STUDIES / "reproduce-reach.yaml"), "cpu")
    fixed = plan.cvae_config("fixed", 1)
    assert fixed.mode == "fixed" and fixed.fixed_steps == 10_000 and fixed.seed == 1
    ad = plan.cvae_config("adaptive-6-10k", 2)
    assert (ad.delta, ad.window, ad.patience, ad.max_steps, ad.seed) == (0.06, 1_000, 2, 10_000, 2)
    coupled = plan.coupled_config()
    assert coupled.resolve_warmup(plan.total_steps) == plan.warmup_steps
    assert coupled.hidden_units == ad.hidden_units and coupled.learning_rate == ad.learning_rate
    assert coupled.beta == ad.beta
    with pytest.raises(ValueError):
        plan.cvae_config("baseline", 0)


def test_window_rules_scale_or_keep_the_papers_w_over_t() -> None:
    """``window_scale: 0.1`` shrinks W tenfold; ``proportional`` keeps W / T (5k-15k of 1M)."""
    spec = load_reproduce_spec(STUDIES / "reproduce-reach-ddpg.yaml")
    scaled = plan_reproduction(spec, "cpu")
    assert (scaled.window_rule, scaled.window_scale) == ("w0.1", 0.1)
    assert [c.window for c in scaled.configurations[2:]] == [500, 1_000, 1_500]
    prop = plan_reproduction(spec, "cpu", window_scale="proportional")
    assert (prop.window_rule, prop.window_scale) == ("proportional", 0.02)
    assert [c.window for c in prop.configurations[2:]] == [100, 200, 300]
    for c in prop.configurations[2:]:
        assert c.window / prop.total_steps == c.window_paper / PAPER_TOTAL_STEPS
        assert c.window_paper in (5_000, 10_000, 15_000)
    # baseline and fixed do not depend on the W rule (their runs are shared between rules)
    assert prop.configuration("baseline") == scaled.configuration("baseline")
    assert prop.configuration("fixed") == scaled.configuration("fixed")
    assert results_dir_name(spec, "cpu") == "FetchReachDense-cpu-ddpg"
    assert results_dir_name(spec, "cpu", window_scale="proportional") == "FetchReachDense-cpu-ddpg-proportional"
    assert results_dir_name(spec, "cpu", window_scale=0.05) == "FetchReachDense-cpu-ddpg-w0.05"
    assert results_dir_name(spec, "cpu", window_scale=0.1) == "FetchReachDense-cpu-ddpg"


def test_a_window_override_too_long_for_the_cap_is_refused() -> None:
    spec = load_reproduce_spec(STUDIES / "reproduce-reach-ddpg.yaml")
    with pytest.raises(
        SpecError, match=r"window_scale 1.0: adaptive-3-5k uses W = 5000, which needs ≥ \(P \+ 1\)·W = 15000"
    ):
        plan_reproduction(spec, "cpu", window_scale=1.0)


def test_proportional_in_the_spec() -> None:
    body = yaml.safe_load((STUDIES / "reproduce-reach-ddpg.yaml").read_text())
    body["reproduce"]["scales"]["cpu"]["window_scale"] = "proportional"
    spec = parse_reproduce_spec(body)
    assert spec.scale("cpu").window_factor == 0.02
    plan = plan_reproduction(spec, "cpu")
    assert plan.window_rule == "proportional"
    assert [c.window for c in plan.configurations[2:]] == [100, 200, 300]
    # overriding with the spec's own rule adds no suffix
    assert results_dir_name(spec, "cpu", window_scale="proportional") == "FetchReachDense-cpu-ddpg"
    assert results_dir_name(spec, "cpu", window_scale=0.1) == "FetchReachDense-cpu-ddpg-w0.1"


@pytest.mark.parametrize(
    ("text", "expected"),
    [("proportional", "proportional"), ("Proportional", "proportional"), ("0.1", 0.1), ("1", 1.0)],
)
def test_parse_window_scale(text: str, expected: float | str) -> None:
    assert parse_window_scale(text) == expected


@pytest.mark.parametrize("text", ["0", "1.5", "half", "-0.1", "nan"])
def test_parse_window_scale_refuses(text: str) -> None:
    with pytest.raises(SpecError, match=r"^--window-scale: must be a number in \(0, 1\] or 'proportional'"):
        parse_window_scale(text)
