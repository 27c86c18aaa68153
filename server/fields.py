"""Request field types shared by the routers: text that is valid Unicode, bounded numbers."""

from __future__ import annotations

from typing import Annotated

from pydantic import AfterValidator, Field

INT64_MAX = 2**63 - 1


def _unicode(value: str) -> str:
    # JSON allows "\ud800" (a lone surrogate); it is no text and cannot be stored as UTF-8.
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError("must be valid Unicode text (it contains a lone surrogate)") from None
    if "\x00" in value:
        raise ValueError("must not contain NUL characters")
    return value


Text = Annotated[str, AfterValidator(_unicode)]
"""A string that is storable text (no lone surrogates, no NUL); add ``Field(max_length=…)``."""

Int64 = Annotated[int, Field(ge=0, le=INT64_MAX)]
"""A non-negative integer that fits the index's 64-bit columns."""
