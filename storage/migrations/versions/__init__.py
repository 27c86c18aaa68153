"""Alembic revisions of the episode index; each is a frozen copy of the schema change it made."""
