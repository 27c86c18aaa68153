"""Export every current label with its episode's consensus, as CSV or JSON.

One row per (episode, annotator) label: dataset, episode, annotator, label, deformation flag, note,
revision, when it was first given and last changed (ISO 8601 UTC), and the episode's consensus status,
outcome and deformation under the given rule. Rows are ordered by dataset id, episode index and
annotator name, so two exports of the same index are byte-identical. The JSON form wraps the same rows
with the rule and the export time (passed in, not read from a clock here). Files are written
atomically: a reader sees the previous export or the new one, never half of one.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from dataclasses import astuple, dataclass, fields
from datetime import datetime
from enum import StrEnum
from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from storage.atomic import replace_bytes_atomic
from storage.consensus import DEFAULT_RULE, ConsensusRule
from storage.index.models import Annotator, Episode, EpisodeStatus, Label
from storage.outcomes import load_episode_labels

JSON_FORMAT = "reflex-station-labels"
JSON_VERSION = 1


class ExportFormat(StrEnum):
    CSV = "csv"
    JSON = "json"


@dataclass(frozen=True, slots=True)
class LabelRow:
    dataset: str
    dataset_id: int
    episode_id: int
    episode_index: int
    annotator: str
    label: str
    deformation: bool
    note: str
    revision: int
    created_at: str  # first labeled, ISO 8601 UTC
    updated_at: str  # last changed, ISO 8601 UTC
    consensus_status: str
    consensus_label: str | None
    consensus_deformation: bool | None

    def to_json(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


FIELDS: tuple[str, ...] = tuple(f.name for f in fields(LabelRow))


def _iso(at: datetime) -> str:
    return at.isoformat().replace("+00:00", "Z")


def export_rows(
    session: Session,
    *,
    dataset_id: int | None = None,
    rule: ConsensusRule = DEFAULT_RULE,
    statuses: Sequence[EpisodeStatus | str] = tuple(EpisodeStatus),
) -> list[LabelRow]:
    """Current labels with consensus; by default of episodes in every status (labels are kept)."""
    loaded = load_episode_labels(session, dataset_id=dataset_id, statuses=statuses)
    episodes = {e.episode_id: e for e in loaded}
    consensus = {episode_id: e.consensus(rule) for episode_id, e in episodes.items()}
    stmt = (select(Label, Annotator.name).join(Annotator, Annotator.id == Label.annotator_id)
            .join(Episode, Episode.id == Label.episode_id)
            .order_by(Episode.dataset_id, Episode.episode_index, Annotator.name))
    if dataset_id is not None:
        stmt = stmt.where(Episode.dataset_id == dataset_id)
    rows = []
    for label, annotator in session.execute(stmt):
        episode = episodes.get(label.episode_id)
        if episode is None:  # an episode in a status that was not asked for
            continue
        c = consensus[label.episode_id]
        rows.append(LabelRow(
            dataset=episode.dataset, dataset_id=episode.dataset_id, episode_id=episode.episode_id,
            episode_index=episode.episode_index, annotator=annotator, label=label.label,
            deformation=label.deformation, note=label.note, revision=label.revision,
            created_at=_iso(label.created_at), updated_at=_iso(label.updated_at),
            consensus_status=c.status.value, consensus_label=c.label.value if c.label else None,
            consensus_deformation=c.deformation))
    return rows


FORMULA_PREFIXES = ("=", "+", "-", "@", "\t", "\r")
"""Cells a spreadsheet would run as a formula (OWASP "CSV injection")."""


def csv_cell(value: Any) -> Any:
    """A cell value safe to open in a spreadsheet: text that starts like a formula gets a leading
    ``'`` (which spreadsheets show as text). Numbers stay numbers (``-0.5`` is no formula)."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str) and value.startswith(FORMULA_PREFIXES):
        return "'" + value
    return value


def to_csv(rows: Sequence[LabelRow]) -> str:
    """CSV with a header; booleans as true/false, unknown values as empty cells, formula-like text
    neutralized (``csv_cell``)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(FIELDS)
    for row in rows:
        writer.writerow([csv_cell(v) for v in astuple(row)])
    return out.getvalue()


def to_json(rows: Sequence[LabelRow], *, rule: ConsensusRule = DEFAULT_RULE, exported_at: datetime) -> str:
    document = {
        "format": JSON_FORMAT,
        "version": JSON_VERSION,
        "exported_at": _iso(exported_at),
        "consensus_rule": rule.to_json(),
        "fields": list(FIELDS),
        "labels": [row.to_json() for row in rows],
    }
    return json.dumps(document, indent=2, ensure_ascii=False) + "\n"


def write_labels(
    session: Session,
    path: Path | str,
    fmt: ExportFormat | str,
    *,
    exported_at: datetime,
    dataset_id: int | None = None,
    rule: ConsensusRule = DEFAULT_RULE,
) -> int:
    """Write the export to ``path`` atomically; returns the number of label rows."""
    kind = ExportFormat(fmt)
    rows = export_rows(session, dataset_id=dataset_id, rule=rule)
    text = to_csv(rows) if kind is ExportFormat.CSV else to_json(rows, rule=rule, exported_at=exported_at)
    replace_bytes_atomic(Path(path), text.encode("utf-8"))
    return len(rows)
