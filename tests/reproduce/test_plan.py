"""The reproduction plan (autorl.reproduce._plan): the five configurations at every scale, the paper's CVAE configs."""

from __future__ import annotations

import pytest

from autorl.reproduce import CONFIGURATION_NAMES, load_reproduce_spec, plan_reproduction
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
