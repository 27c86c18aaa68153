"""The labeling service below the server: it is driven by a ``Labeler`` (name, admin or not), not by
the server's ``Principal``, and refuses with ``LabelRefused`` carrying the status the router returns."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import select

from storage.index.models import Annotator, AnnotatorRole
from storage.labeling import Labeler, LabelingConfig, LabelingService, LabelRefused
from storage.labeling.review import episode_detail


def test_labeler_seam_records_annotators_and_admins(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'index.db'}"
    service = LabelingService(url, tmp_path, LabelingConfig(required_labels=3))
    try:
        ana = service.user(Labeler("ana"))
        boss = service.user(Labeler("boss", admin=True))
        assert service.user(Labeler("ana")) == ana and ana.id != boss.id
        with service.index.session() as s:
            roles = dict(s.execute(select(Annotator.name, Annotator.role)).all())
        assert roles == {"ana": AnnotatorRole.ANNOTATOR.value, "boss": AnnotatorRole.ADMIN.value}
        assert (tmp_path / "labeling.key").stat().st_mode & 0o777 == 0o600  # the handle key, created once
        assert service.next_view(ana) == {"done": True, "remaining": 0, "episode": None}
        with pytest.raises(LabelRefused, match="no episode with handle") as refused:
            service.resolve("ana", "0" * 16)
        assert refused.value.status == 404
        with pytest.raises(LabelRefused, match="no episode with id 7") as refused:
            episode_detail(service, 7)
        assert refused.value.status == 404
    finally:
        service.close()

