"""The experiment plan: typed, from TOML, the paper's protocol by default (issue "experiments").

``reflex-station experiment PLAN.toml --out DIR`` runs the steps in order; each step is sized here.
The default plan is the paper's single-seed protocol (Experiments 1a, 1c, 2 and 3); ``quick_plan()``
is the same chain at toy sizes, for the test suite.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import StrEnum
from pathlib import Path

from controller.config_loader import ConfigError, from_mapping, load_toml, require

PAPER_SEEDS = (42, 3407, 2025, 7, 123)
"""Training seeds of the paper's additional-seed robustness tables."""


class Variant(StrEnum):
    """A training-data / objective variant (the rows of the paper's tables)."""

    REFLEX = "reflex"  # reflex-regulated demonstrations
    VISUAL_MANUAL = "visual_manual"  # visually screened manual demonstrations (30 of 100)
    CONTACT_MANUAL = "contact_manual"  # contact-screened manual (top 30 of 100 by CQ-near occupancy)
    REFLEX_DYN = "reflex_dyn"  # reflex demonstrations + the gripper dynamics loss


class Condition(StrEnum):
    ID = "id"  # the training cup, randomized placement
    OOD = "ood"  # the unseen paper cup
    DISTURBANCE = "disturbance"  # the randomized stick-push disturbance


class Labeling(StrEnum):
    SIMULATED = "simulated"  # the stated-error-model panel (experiment.simulated_panel)
    HUMAN = "human"  # wait for five annotators through the labeling pages


@dataclass(frozen=True)
class CollectStep:
    reflex_episodes: int = 30
    manual_episodes: int = 100
    seed: int = 0  # scene seeds are seed .. seed + n - 1 for each mode (paired across modes)
    object: str = "plastic_cup"

    def validate(self) -> None:
        require(self.reflex_episodes >= 2, "reflex_episodes", "must be >= 2 (train + validation)")
        require(self.manual_episodes >= 2, "manual_episodes", "must be >= 2")
        require(self.seed >= 0, "seed", "must be >= 0")


@dataclass(frozen=True)
class LabelStep:
    panel: Labeling = Labeling.SIMULATED
    panel_seed: int = 0
    p_confuse: float = 0.1
    p_deformation_flip: float = 0.1

    def validate(self) -> None:
        require(0.0 <= self.p_confuse <= 1.0, "p_confuse", "must be in [0, 1]")
        require(0.0 <= self.p_deformation_flip <= 1.0, "p_deformation_flip", "must be in [0, 1]")


@dataclass(frozen=True)
class PoolStep:
    visual_n: int = 30  # the paper: 30 of 100 visually screened
    contact_n: int = 30  # the paper: top 30 of 100 by CQ-near occupancy
    selection_seed: int = 0

    def validate(self) -> None:
        require(self.visual_n >= 2, "visual_n", "must be >= 2")
        require(self.contact_n >= 2, "contact_n", "must be >= 2")


@dataclass(frozen=True)
class TrainStep:
    variants: tuple[Variant, ...] = tuple(Variant)
    seeds: tuple[int, ...] = (42,)
    preset: str = "cpu"
    steps: int = 2000
    batch: int = 8
    dyn_loss: float = 0.1  # λ_dyn of the reflex_dyn variant (the paper's 0.1)

    def validate(self) -> None:
        require(len(self.variants) > 0, "variants", "name at least one variant")
        require(len(set(self.variants)) == len(self.variants), "variants", "must not repeat")
        require(len(self.seeds) > 0, "seeds", "name at least one seed")
        require(len(set(self.seeds)) == len(self.seeds), "seeds", "must not repeat")
        require(self.preset in ("cpu", "paper"), "preset", "must be 'cpu' or 'paper'")
        require(self.steps >= 1, "steps", "must be >= 1")
        require(self.batch >= 1, "batch", "must be >= 1")
        require(self.dyn_loss > 0, "dyn_loss", "must be > 0")


@dataclass(frozen=True)
class EvaluateStep:
    trials: int = 20
    conditions: tuple[Condition, ...] = (Condition.ID, Condition.OOD, Condition.DISTURBANCE)
    arbiter: tuple[bool, ...] = (False, True)  # policy-only and policy + arbiter
    seed: int = 1000  # trial i uses scene seed seed + i for every policy and gripper mode
    schedule: str = "act"  # act: 15 Hz + temporal ensembling; pi05: 10-step chunk at 20 Hz
    # Longest trial, simulated seconds. None: duration_factor x the longest demonstration this plan
    # collected (reflex or manual), the same for every cell. A trial cut off before a policy had
    # the time its slowest demonstrations took would count their pace as a failure: the earlier
    # fixed 20 s lay below the default plan's manual demonstrations (15.5-20.1 s, median 17.9 s;
    # reflex 10.6-12.5 s), and 9 of visual-manual's 20 policy-only ID trials ended there not lifted.
    # 1.5 leaves a slow demonstration's pace half as much time again (hesitation, a re-grasp).
    duration_s: float | None = None
    duration_factor: float = 1.5
    # Arbiter thresholds on the policy's gripper output, placed relative to the gripper opening the
    # reflex demonstrations actually hold the cup at (a reflex-data policy predicts that opening).
    # While the reflex holds, the gripper the policy observes stays at the hold opening, so its
    # release intent never opens the gripper the way the demonstrations' release did: probed on
    # the reflex demonstrations' own frames (the default run's cpu reflex policy, state and images
    # frozen at each of 7 demos' last 1.5 s before release, 15 Hz ensembling), the ensembled output
    # settles at 59.2-62.6 mm = hold + 5.8-9.2 mm, while during the carry it stays at or below
    # hold + 0.3 mm. Open intent above hold + 5 mm is reached; the earlier hold + 10 mm never was
    # (0/20 releases in policy + arbiter). Close intent below hold + 3 mm (2.5 times the policy's
    # 1.1-1.25 mm validation gripper error) keeps a 2 mm hysteresis band between the two.
    g_close_margin_mm: float = 3.0
    g_open_margin_mm: float = 5.0

    def validate(self) -> None:
        require(self.trials >= 1, "trials", "must be >= 1")
        require(self.schedule in ("act", "pi05"), "schedule", "must be 'act' or 'pi05'")
        # A trial needs time to reach, grasp and lift (reflex-station evaluate refuses <= 5 s).
        require(self.duration_s is None or self.duration_s > 5.0, "duration_s", "must be > 5 s")
        require(1.0 <= self.duration_factor <= 10.0, "duration_factor", "must be in [1, 10]")
        require(0 < self.g_close_margin_mm < self.g_open_margin_mm, "g_open_margin_mm",
                "must be larger than g_close_margin_mm (> 0)")
        require(len(self.conditions) > 0, "conditions", "name at least one condition")
        require(len(self.arbiter) > 0, "arbiter", "name at least one gripper mode")
        require(self.seed >= 0, "seed", "must be >= 0")


@dataclass(frozen=True)
class ExperimentPlan:
    name: str = "paper"
    collect: CollectStep = field(default_factory=CollectStep)
    label: LabelStep = field(default_factory=LabelStep)
    pools: PoolStep = field(default_factory=PoolStep)
    train: TrainStep = field(default_factory=TrainStep)
    evaluate: EvaluateStep = field(default_factory=EvaluateStep)
    workers: int = 2
    """Child processes at once (collection per mode, training runs, evaluation cells), each with one
    torch thread. 2: this station's 2-core reference machine; every unit is seeded on its own, so the
    figures do not depend on it."""

    def validate(self) -> None:
        require(bool(self.name.strip()), "name", "must not be empty")
        require(1 <= self.workers <= 64, "workers", "must be in 1..64")
        require(self.pools.visual_n <= self.collect.manual_episodes, "pools.visual_n",
                f"cannot select {self.pools.visual_n} of {self.collect.manual_episodes} manual episodes")
        require(self.pools.contact_n <= self.collect.manual_episodes, "pools.contact_n",
                f"cannot select {self.pools.contact_n} of {self.collect.manual_episodes} manual episodes")


def default_plan() -> ExperimentPlan:
    return ExperimentPlan()


def quick_plan() -> ExperimentPlan:
    """The whole chain at toy sizes (minutes on two cores): for tests, not for conclusions."""
    return ExperimentPlan(
        name="quick",
        collect=CollectStep(reflex_episodes=3, manual_episodes=4),
        pools=PoolStep(visual_n=2, contact_n=2),
        train=TrainStep(steps=10, batch=2),
        # One paired trial per policy and gripper mode on the pi05 schedule (2 queries/s instead of
        # 15): the chain, not the figures, is what the quick plan checks.
        evaluate=EvaluateStep(trials=1, conditions=(Condition.ID,), schedule="pi05", duration_s=12.0),
    )


def multiseed_plan() -> ExperimentPlan:
    """The paper's additional-seed robustness tables: every variant over the five seeds."""
    return replace(default_plan(), name="multiseed", train=TrainStep(seeds=PAPER_SEEDS))


def load_plan(path: str | Path) -> ExperimentPlan:
    """A plan from TOML (top-level keys are the dataclass fields); unknown keys name themselves."""
    return load_toml(ExperimentPlan, path)


def plan_from_mapping(data: dict) -> ExperimentPlan:
    return from_mapping(ExperimentPlan, data)


__all__ = [
    "Condition",
    "ConfigError",
    "ExperimentPlan",
    "Labeling",
    "Variant",
    "default_plan",
    "load_plan",
    "multiseed_plan",
    "plan_from_mapping",
    "quick_plan",
]
