"""Experiment plans from TOML: the paper's defaults, strict validation naming the field."""

from __future__ import annotations

import pytest

from controller.config_loader import validate_tree
from experiment.plan import (
    PAPER_SEEDS,
    Condition,
    ConfigError,
    Variant,
    default_plan,
    load_plan,
    multiseed_plan,
    plan_from_mapping,
    quick_plan,
)


def test_default_plan_is_the_papers_protocol() -> None:
    plan = default_plan()
    assert (plan.collect.reflex_episodes, plan.collect.manual_episodes) == (30, 100)
    assert (plan.pools.visual_n, plan.pools.contact_n) == (30, 30)
    assert set(plan.train.variants) == set(Variant) and plan.train.dyn_loss == 0.1
    assert plan.evaluate.trials == 20 and set(plan.evaluate.conditions) == set(Condition)
    assert plan.evaluate.arbiter == (False, True)
    # Trials sized by the collected demonstrations, not a fixed length (experiment.plan.EvaluateStep).
    assert plan.evaluate.duration_s is None and plan.evaluate.duration_factor == 1.5
    assert multiseed_plan().train.seeds == PAPER_SEEDS
    assert quick_plan().collect.reflex_episodes < 10
    for built_in in (plan, quick_plan(), multiseed_plan()):  # the built-in plans obey their own rules
        validate_tree(built_in)


def test_plan_from_toml(tmp_path) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "plan.toml"
    path.write_text('name = "mine"\n[train]\nvariants = ["reflex", "reflex_dyn"]\nseeds = [7, 123]\n'
                    '[evaluate]\nconditions = ["disturbance"]\narbiter = [false]\n')
    plan = load_plan(path)
    assert plan.name == "mine" and plan.train.variants == (Variant.REFLEX, Variant.REFLEX_DYN)
    assert plan.train.seeds == (7, 123) and plan.evaluate.conditions == (Condition.DISTURBANCE,)
    assert plan.collect == default_plan().collect


@pytest.mark.parametrize(("data", "field"), [
    ({"train": {"variants": ["reflex", "teleport"]}}, "train.variants[1]"),
    ({"train": {"steps": 0}}, "train.steps"),
    ({"train": {"seeds": [1, 1]}}, "train.seeds"),
    ({"collect": {"manual_episodes": 10}}, "pools.visual_n"),
    ({"evaluate": {"trials": True}}, "evaluate.trials"),
    ({"colect": {}}, "colect"),
    ({"evaluate": {"duration_s": 3.0}}, "evaluate.duration_s"),
    ({"evaluate": {"duration_factor": 0.5}}, "evaluate.duration_factor"),
])
def test_bad_plans_name_the_field(data: dict, field: str) -> None:
    with pytest.raises(ConfigError) as info:
        plan_from_mapping(data)
    assert info.value.field == field
