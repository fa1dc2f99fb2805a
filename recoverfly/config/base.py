"""The strict base model every config section derives from."""

from __future__ import annotations

from typing import ClassVar

from pydantic import BaseModel, ConfigDict


class Section(BaseModel):
    """A config section: unknown keys are errors, values are immutable once validated."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)
    # removed key -> what replaces it, for the one-line error a config naming it gets
    renamed: ClassVar[dict[str, str]] = {}
