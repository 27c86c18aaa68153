"""Episode index: SQL database of datasets, episodes (with tactile summaries), labels and jobs.

``open_index(url)`` opens (and migrates) the database; ``reindex``/``index_episode`` fill it from
datasets on disk; ``storage.index.repo`` holds the label and job operations.
"""

# adjudication: registers the 0003 tables (adjudications, locks, selections) on Base.metadata.
from storage.index import adjudication as adjudication
from storage.index.db import IndexDatabaseError, IndexDB, default_url
from storage.index.reindex import DatasetInfo, EpisodeRecord, EpisodeSource, index_episode, reindex
from storage.index.schema import NotAnIndexError, SchemaTooNewError, open_index
from storage.index.summary import TactileSummary, tactile_summary

__all__ = [
    "DatasetInfo",
    "EpisodeRecord",
    "EpisodeSource",
    "IndexDB",
    "IndexDatabaseError",
    "NotAnIndexError",
    "SchemaTooNewError",
    "TactileSummary",
    "default_url",
    "index_episode",
    "open_index",
    "reindex",
    "tactile_summary",
]
