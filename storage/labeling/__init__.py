"""Labeling over the episode index: the blind annotator service (``service``), label
administration — consensus, adjudication, agreement, screening, exports (``review``) — and their
configuration (``config``). The server's routers (``server/api/labeling.py``, ``server/api/admin.py``)
only parse, authorize and call these."""

from storage.labeling.config import LABEL_DEFINITIONS, LABELS, LabelingConfig
from storage.labeling.service import IndexUser, Labeler, LabelingService, LabelRefused

__all__ = ["LABELS", "LABEL_DEFINITIONS", "IndexUser", "LabelRefused", "Labeler", "LabelingConfig",
           "LabelingService"]
