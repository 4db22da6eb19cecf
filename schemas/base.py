"""Base model of the contract: strict pydantic models shared by every process.

Every spec, message and record in gplab derives from :class:`Model`: unknown fields are refused
(``extra="forbid"``), so a typo in a spec is an error rather than a silent default.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict

SCHEMA_VERSION = 1


class Model(BaseModel):
    """Strict base model: unknown fields are refused, values are validated on assignment."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, protected_namespaces=())
