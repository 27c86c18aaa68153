"""Labeling's configuration and vocabulary: the labels, their definitions, labels per episode, cameras."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from controller.config_loader import require

LABELS = ("stable", "loose", "drop")

# The paper's definitions (Appendix "Metric Roles and Failure Taxonomy"), shown on the page.
LABEL_DEFINITIONS: dict[str, Any] = {
    "source": 'Appendix "Metric Roles and Failure Taxonomy" of the paper',
    "scope": "Whole-episode task outcome, judged from the wrist- and front-camera videos. These are "
             "video outcomes, not force ground truth.",
    "labels": [
        {"label": "stable", "keys": ["1", "S"],
         "definition": "Completed placement followed by secure retention, without visible migration or "
                       "irreversible deformation."},
        {"label": "loose", "keys": ["2", "L"],
         "definition": "The object remains retained but shows visible loosening, migration, deformation, "
                       "or unstable placement."},
        {"label": "drop", "keys": ["3", "D"], "definition": "Object loss."},
    ],
    "deformation": {"keys": ["F"],
                    "definition": "Flag when the object is visibly, irreversibly deformed (dented, creased, "
                                  "crushed) at any time in the episode, whichever outcome you choose."},
}


@dataclass(frozen=True, slots=True)
class LabelingConfig:
    """``required_labels``: labels per episode (the consensus rule's n); ``cameras``: the videos shown;
    ``clip_cache_dir``: where cut/transcoded clips go (default ``<data dir>/cache/label-clips``)."""

    required_labels: int = 5
    cameras: tuple[str, ...] = ("front", "wrist")
    clip_cache_dir: Path | None = None

    def validate(self) -> None:
        require(1 <= self.required_labels <= 50, "required_labels", "must be 1..50")
        require(len(self.cameras) >= 1, "cameras", "at least one camera")
        require(len(set(self.cameras)) == len(self.cameras), "cameras", "must not repeat")

    def rule(self) -> Any:
        from storage.consensus import ConsensusRule

        return ConsensusRule(required_labels=self.required_labels).validate()

