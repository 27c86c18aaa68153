"""Jobs that really run: any kind the jobs service registers, the interrupted state, backend, launcher, run
directory, live progress, artifacts, the backend's handle and the attempt number.

Revision ID: 0005_i11
Revises: 0004_i16
Create Date: 2026-12-17

The jobs table is rebuilt (its CHECK constraints change, which SQLite cannot ALTER): its rows are
read, the table is dropped and created anew and the rows are written back, all in the migration's
transaction, so a failure leaves the old table as it was. Dropping first (rather than renaming)
keeps the constraint names free on PostgreSQL, where they are schema-wide. Existing rows keep every
value; the new columns get their defaults. Downgrading refuses when a row uses a kind or state the
old schema cannot hold, instead of dropping it. Enumerations are spelled out here (not imported
from the models) so this revision stays what it was when later revisions change the models.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005_i11"
down_revision: str | Sequence[str] | None = "0004_i16"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

OLD_KINDS = ("train", "deploy", "collect")
OLD_STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")
NEW_STATUSES = (*OLD_STATUSES, "interrupted")
BACKENDS = ("local", "ray")
KIND_NAME_CHECK = (
    "length(kind) BETWEEN 1 AND 16 AND lower(kind) = kind AND kind NOT LIKE '% %'"
    " AND substr(kind, 1, 1) BETWEEN 'a' AND 'z'"
)


def _in(column: str, values: Sequence[str]) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


def _ts(name: str, nullable: bool = False) -> sa.Column:
    return sa.Column(name, sa.DateTime(timezone=True), nullable=nullable)


def _columns(new: bool) -> list[sa.Column]:
    cols = [
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("params", sa.JSON(), nullable=False),
        _ts("created_at"),
        _ts("started_at", nullable=True),
        _ts("finished_at", nullable=True),
        sa.Column("result", sa.JSON(), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
    ]
    if new:
        cols += [
            sa.Column("backend", sa.String(16), nullable=False, server_default="local"),
            sa.Column("launched_by", sa.String(255), nullable=False, server_default=""),
            sa.Column("run_dir", sa.String(4096), nullable=True),
            sa.Column("progress", sa.JSON(), nullable=True),
            sa.Column("artifacts", sa.JSON(), nullable=True),
            sa.Column("external_id", sa.String(255), nullable=True),
            sa.Column("attempt", sa.Integer(), nullable=False, server_default="1"),
        ]
    return cols


def _constraints(new: bool) -> list[sa.Constraint]:
    statuses = NEW_STATUSES if new else OLD_STATUSES
    ended = (
        ("succeeded", "failed", "cancelled", "interrupted") if new else ("succeeded", "failed", "cancelled")
    )
    # New: any kind the jobs service registers (its registry is the list), so adding a kind needs no
    # migration; the name's shape is checked here, the name itself by the service.
    kind_check = KIND_NAME_CHECK if new else _in("kind", OLD_KINDS)
    out: list[sa.Constraint] = [
        sa.CheckConstraint(kind_check, name=op.f("ck_jobs_kind_valid")),
        sa.CheckConstraint(_in("status", statuses), name=op.f("ck_jobs_status_valid")),
        sa.CheckConstraint("status <> 'failed' OR error IS NOT NULL", name=op.f("ck_jobs_failed_has_error")),
        sa.CheckConstraint(
            f"finished_at IS NULL OR {_in('status', ended)}", name=op.f("ck_jobs_finished_is_terminal")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_jobs")),
    ]
    if new:
        out += [
            sa.CheckConstraint(_in("backend", BACKENDS), name=op.f("ck_jobs_backend_valid")),
            sa.CheckConstraint("attempt >= 1", name=op.f("ck_jobs_attempt_positive")),
        ]
    return out


def _rebuild(new: bool) -> None:
    conn = op.get_bind()
    # Typed columns, so JSON and timestamps are decoded and re-encoded the same way on every backend.
    old = sa.table("jobs", *(c for c in _columns(new=False)))
    rows = [dict(r._mapping) for r in conn.execute(sa.select(old))]
    if not new:
        bad = [r["id"] for r in rows if r["kind"] not in OLD_KINDS or r["status"] not in OLD_STATUSES]
        if bad:
            raise RuntimeError(
                f"cannot downgrade: jobs {bad} use a kind or state revision 0003 cannot hold; "
                "delete them first"
            )
    op.drop_index(op.f("ix_jobs_status"), table_name="jobs")
    op.drop_table("jobs")
    op.create_table("jobs", *_columns(new), *_constraints(new))
    op.create_index(op.f("ix_jobs_status"), "jobs", ["status"])
    if rows:
        conn.execute(sa.insert(sa.table("jobs", *_columns(new=False))), rows)


def upgrade() -> None:
    _rebuild(new=True)


def downgrade() -> None:
    _rebuild(new=False)
