"""Alembic environment and revisions of the episode index schema (run by ``storage.index.schema``)."""
