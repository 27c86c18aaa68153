"""ORM models of the outcome tables added in revision 0003 (registered on ``Base.metadata``).

* ``adjudications``: an admin's final outcome (with a reason) for an episode whose labels reached no
  majority. Append-only: a corrected decision is a new row and the latest one counts, so every
  decision stays on record.
* ``consensus_locks``: an episode whose outcome is final; the labeling API refuses label changes on
  a locked episode. An adjudication locks its episode.
* ``curated_selections``: a screened selection (visual or contact) with its rule, its source pool
  and the episodes it kept, optionally with the curated dataset it was exported to.

The operations on them live in ``storage.outcomes``; this module holds only the tables, so the index
package can import it without importing the consensus logic.
"""

from __future__ import annotations

from datetime import datetime
from enum import StrEnum
from typing import Any

from sqlalchemy import JSON, Boolean, CheckConstraint, ForeignKey, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from storage.index.models import Base, Outcome, in_check


class SelectionKind(StrEnum):
    VISUAL = "visual"
    CONTACT = "contact"


class Adjudication(Base):
    __tablename__ = "adjudications"
    __table_args__ = (
        CheckConstraint(in_check("label", Outcome), name="label_valid"),
        CheckConstraint("trim(reason) <> ''", name="reason_nonempty"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    episode_id: Mapped[int] = mapped_column(ForeignKey("episodes.id", ondelete="RESTRICT"), index=True)
    admin_id: Mapped[int] = mapped_column(ForeignKey("annotators.id", ondelete="RESTRICT"))
    label: Mapped[str] = mapped_column(String(16))
    deformation: Mapped[bool] = mapped_column(Boolean)
    reason: Mapped[str] = mapped_column(Text)
    decided_at: Mapped[datetime]


class ConsensusLock(Base):
    __tablename__ = "consensus_locks"

    episode_id: Mapped[int] = mapped_column(ForeignKey("episodes.id", ondelete="RESTRICT"), primary_key=True)
    locked_by: Mapped[int] = mapped_column(ForeignKey("annotators.id", ondelete="RESTRICT"))
    locked_at: Mapped[datetime]


class CuratedSelection(Base):
    __tablename__ = "curated_selections"
    __table_args__ = (CheckConstraint(in_check("kind", SelectionKind), name="kind_valid"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    kind: Mapped[str] = mapped_column(String(16))
    rule: Mapped[dict[str, Any]]
    source_episode_ids: Mapped[list[int]] = mapped_column(JSON)  # the screened pool (index ids)
    selected_episode_ids: Mapped[list[int]] = mapped_column(JSON)  # kept, in pool order
    output_root: Mapped[str | None] = mapped_column(String(4096))  # the exported dataset, if any
    created_at: Mapped[datetime]
