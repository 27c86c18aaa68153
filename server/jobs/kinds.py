"""Job kinds: a typed parameter dataclass per kind, validated on submit, and how to run it.

A kind is a ``JobKind``: its name, its parameter dataclass (a frozen stdlib dataclass; pydantic
validates a submitted JSON object against it, so types, ranges in ``Annotated`` metadata and unknown
fields are refused with the field's path), an optional ``check`` for what needs the index or the
disk (the dataset exists, the selection was exported), ``command``, which turns validated
parameters into a child's argv, and ``progress_files``/``artifacts``, which say where the child
reports. The service runs every kind the same way (local child process or Ray job), so adding one
is: write the dataclass and the three functions, and pass the kind in ``JobService(kinds=...)``
(the defaults are ``server.jobs.builtin.default_kinds()``). See ``docs/jobs.md``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import ConfigDict, TypeAdapter, ValidationError

KIND_NAME_PATTERN = r"^[a-z][a-z0-9-]{0,15}$"


class ParamError(ValueError):
    """A parameter that cannot be used; ``loc`` is its path inside ``params`` (field name first)."""

    def __init__(self, loc: Sequence[str | int], message: str, kind: str = "value_error") -> None:
        super().__init__(f"params.{'.'.join(map(str, loc))}: {message}")
        self.loc = tuple(loc)
        self.message = message
        self.kind = kind

    def to_json(self) -> dict[str, Any]:
        return {"loc": ["body", "params", *self.loc], "msg": self.message, "type": self.kind}


class ParamErrors(ValueError):
    """Every problem of one submission (pydantic's list, or one semantic ``ParamError``)."""

    def __init__(self, errors: Sequence[ParamError]) -> None:
        super().__init__("; ".join(str(e) for e in errors))
        self.errors = list(errors)

    def to_json(self) -> list[dict[str, Any]]:
        return [e.to_json() for e in self.errors]


@dataclass(frozen=True, slots=True)
class JobContext:
    """What a kind may use to check and build its command (no service, no global state)."""

    job_id: int
    attempt: int
    run_dir: Path
    data_dir: Path
    index_url: str
    python: str
    """The interpreter that runs ``server.cli`` for the job (the server's own by default)."""
    resume: bool = False
    """True on a resume of an interrupted/failed attempt: continue from the last checkpoint."""
    lerobot_python: str | None = None
    index: Any = None
    """An open ``IndexDB`` for ``check`` (None when building the command)."""


@dataclass(frozen=True, slots=True)
class Artifact:
    kind: str  # "checkpoint", "dataset", "summary", ...
    path: Path
    label: str
    detail: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def to_json(self, run_dir: Path) -> dict[str, Any]:
        try:
            rel: str | None = str(self.path.resolve().relative_to(run_dir.resolve()))
        except ValueError:
            rel = None  # outside the run directory (an exported dataset under datasets/)
        return {
            "kind": self.kind,
            "path": str(self.path),
            "run_path": rel,
            "label": self.label,
            "is_dir": self.path.is_dir(),
            **dict(self.detail),
        }


@dataclass(frozen=True, slots=True)
class JobKind:
    name: str
    params_type: type
    command: Callable[[Any, JobContext], list[str]]
    progress_files: Callable[[Any, Path], list[Path]]
    """JSONL progress files of a run directory (one per seed for a multi-seed training)."""
    total_steps: Callable[[Any], int]
    artifacts: Callable[[Any, Path], list[Artifact]]
    check: Callable[[Any, JobContext], None] | None = None
    resumable: bool = False
    """A resume continues from the last checkpoint (otherwise it starts the work again)."""
    description: str = ""

    def adapter(self) -> TypeAdapter[Any]:
        return _adapter(self.params_type)

    def parse(self, raw: Any) -> Any:
        """Validated parameters (``ParamErrors`` naming every bad field)."""
        if not isinstance(raw, Mapping):
            raise ParamErrors([ParamError((), "must be an object", "dict_type")])
        try:
            return self.adapter().validate_python(dict(raw))
        except ValidationError as exc:
            raise ParamErrors(
                [ParamError(tuple(e["loc"]), e["msg"], e["type"]) for e in exc.errors()]
            ) from None

    def schema(self) -> dict[str, Any]:
        return self.adapter().json_schema()


_ADAPTERS: dict[type, TypeAdapter[Any]] = {}


def _adapter(params_type: type) -> TypeAdapter[Any]:
    # A cache keyed by the (immutable) dataclass type; TypeAdapter construction is slow-ish.
    if params_type not in _ADAPTERS:
        if "__pydantic_config__" not in vars(params_type):
            # Unknown fields are mistakes (a typo would otherwise silently train with a default).
            params_type.__pydantic_config__ = ConfigDict(extra="forbid")  # type: ignore[attr-defined]
        _ADAPTERS[params_type] = TypeAdapter(params_type)
    return _ADAPTERS[params_type]


def params_json(params: Any) -> dict[str, Any]:
    """The parameters as stored in the index (JSON types)."""
    return _adapter(type(params)).dump_python(params, mode="json")


class KindRegistry:
    """The kinds one service runs, by name."""

    def __init__(self, kinds: Iterable[JobKind]) -> None:
        import re

        self._kinds: dict[str, JobKind] = {}
        for kind in kinds:
            if not re.match(KIND_NAME_PATTERN, kind.name):
                raise ValueError(f"job kind name {kind.name!r} must match {KIND_NAME_PATTERN}")
            if kind.name in self._kinds:
                raise ValueError(f"job kind {kind.name!r} registered twice")
            self._kinds[kind.name] = kind

    def get(self, name: str) -> JobKind:
        return self._kinds[name]  # KeyError for an unknown kind

    def __contains__(self, name: object) -> bool:
        return name in self._kinds

    def names(self) -> list[str]:
        return list(self._kinds)

    def __iter__(self):  # type: ignore[no-untyped-def]
        return iter(self._kinds.values())
