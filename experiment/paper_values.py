"""The paper's printed numbers, for the report's "paper" columns (never used to compute anything).

Keys are (variant, condition, arbiter); counts are out of 20 trials unless noted. ACT rows come from
Table "ACT ID deployment", "contact-screened ablation" and "dynamics consistency loss"; the paper-cup
(Exp. 1c) and disturbance (Exp. 3) rows were run with π0.5 in the paper, which the report says.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class PaperOutcomes:
    stable: int
    loose: int | None  # None: not printed in the paper
    drop: int | None
    trials: int = 20
    backbone: str = "ACT"


@dataclass(frozen=True, slots=True)
class PaperRegime:
    cq_episodes: int | None
    near_run: int
    cq_near_teacher: float | None  # fraction
    trials: int = 20


@dataclass(frozen=True, slots=True)
class PaperRefinement:
    near_run: int
    onset_occupancy: float
    time_to_release_s: float
    reduction: float | None
    trials: int = 20


# Experiment 1a (ACT, ID) and the contact-screened ablation; Exp. 1c and 3 with π0.5.
OUTCOMES: dict[tuple[str, str, bool], PaperOutcomes] = {
    ("reflex", "id", False): PaperOutcomes(19, 1, 0),
    ("visual_manual", "id", False): PaperOutcomes(3, 11, 6),
    ("visual_manual", "id", True): PaperOutcomes(10, 4, 6),
    ("contact_manual", "id", False): PaperOutcomes(6, None, None),  # only "6/20 stable" is printed
    ("reflex", "ood", False): PaperOutcomes(8, 2, 0, trials=10, backbone="π0.5"),
    ("visual_manual", "ood", False): PaperOutcomes(3, 5, 2, trials=10, backbone="π0.5"),
}

REGIME: dict[tuple[str, str, bool], PaperRegime] = {
    ("reflex", "id", False): PaperRegime(19, 15, 0.687),
    ("contact_manual", "id", False): PaperRegime(5, 5, 0.246),
}

REFINEMENT: dict[str, PaperRefinement] = {
    "reflex": PaperRefinement(15, 0.722, 15.7, None),
    "reflex_dyn": PaperRefinement(18, 0.827, 13.4, 0.146),
}

# Experiment 3 (π0.5 reflex-data policy, 20 disturbed trials per mode): retained (not dropped).
DISTURBANCE_RETAINED: dict[bool, int] = {False: 11, True: 20}

# Multi-seed summaries quoted in the main text (mean ± sd over the additional seeds).
MULTISEED_TEXT = {
    "exp2_onset_act": "72.3±1.6% → 82.6±1.4%",
    "exp3_retention": "52.5±6.5% vs 98.8±2.5% (π0.5)",
}
