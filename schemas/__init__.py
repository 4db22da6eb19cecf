"""The contract of gplab: pydantic models for specs, messages and records, Zenoh keys, errors.

This package imports nothing else of gplab; every other package depends on it.
"""

from schemas.base import SCHEMA_VERSION, Model
from schemas.errors import (
    ConflictError,
    GplabError,
    NotFoundError,
    SpecError,
    StaleLeaseError,
    TooLargeError,
    UnavailableError,
)
from schemas.specs import ExperimentSpec, TrialSpec, load_spec, parse_spec

__all__ = [
    "SCHEMA_VERSION",
    "ConflictError",
    "ExperimentSpec",
    "GplabError",
    "Model",
    "NotFoundError",
    "SpecError",
    "StaleLeaseError",
    "TooLargeError",
    "TrialSpec",
    "UnavailableError",
    "load_spec",
    "parse_spec",
]
