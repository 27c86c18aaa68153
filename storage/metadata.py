"""Per-episode collection metadata (stored in the episode's sidecar record, see ``storage.layout``)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from importlib import metadata as importlib_metadata
from typing import Any

from storage.errors import DatasetError


class CollectionMode(StrEnum):
    MANUAL = "manual"
    REFLEX = "reflex"
    POLICY = "policy"
    POLICY_ARBITER = "policy_arbiter"


def software_version() -> str:
    """Installed version of the ``reflex-station`` package (``"unknown"`` when run from a bare tree)."""
    try:
        return importlib_metadata.version("reflex-station")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


@dataclass(frozen=True, slots=True)
class EpisodeMetadata:
    """Who recorded what, how. ``station_config`` is the station's full config as a JSON mapping."""

    collection_mode: CollectionMode = CollectionMode.MANUAL
    operator: str = ""
    object_name: str = ""
    condition: str = ""
    seed: int | None = None
    software_version: str = field(default_factory=software_version)
    station_config: Mapping[str, Any] = field(default_factory=dict)
    extra: Mapping[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        out = {
            "collection_mode": CollectionMode(self.collection_mode).value,
            "operator": self.operator,
            "object": self.object_name,
            "condition": self.condition,
            "seed": self.seed,
            "software_version": self.software_version,
            "station_config": dict(self.station_config),
            "extra": dict(self.extra),
        }
        try:
            json.dumps(out)
        except (TypeError, ValueError) as exc:
            raise DatasetError(f"episode metadata is not JSON-serialisable: {exc}") from None
        return out

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> EpisodeMetadata:
        try:
            mode = CollectionMode(data.get("collection_mode", "manual"))
        except ValueError:
            raise DatasetError(f"unknown collection mode {data.get('collection_mode')!r}") from None
        seed = data.get("seed")
        return cls(
            collection_mode=mode,
            operator=str(data.get("operator", "")),
            object_name=str(data.get("object", "")),
            condition=str(data.get("condition", "")),
            seed=None if seed is None else int(seed),
            software_version=str(data.get("software_version", "unknown")),
            station_config=dict(data.get("station_config") or {}),
            extra=dict(data.get("extra") or {}),
        )
