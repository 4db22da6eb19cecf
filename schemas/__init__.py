"""The contract of gplab: pydantic models for specs, messages and records, Zenoh keys, errors.

This package imports nothing else of gplab; every other package depends on it. Modules:

* ``base``: the strict base model and the bounded field types;
* ``magnitudes``: the magnitude caps of costs, states, actions, gains and bounds;
* ``specs``: the experiment spec a user submits (step 1 of the loop) and the trial spec each trial runs;
* ``algorithms``: the algorithm configs (``random``, ``bo``, ``pilco``) and their union on ``kind``;
* ``gpmpc``: GP-MPC's and meta-RL's algorithm configs and the controller spec a trial runs;
* ``qd``: quality diversity's algorithm configs (``map_elites``, the behaviour map; ``ite``, damage recovery);
* ``policy_params``: a PILCO policy's parameters (RBF network or linear), shapes and values checked;
* ``biped``: the biped's config and its damage fields (re-exported by ``robots``).
* ``robots``: each robot's config model and facts (state and action names, angle dimensions, tasks);
* ``user_robots``: a lab's own robot: an MJCF file or a Gymnasium environment, with its card as data;
* ``messages``: what crosses the bus (leases, jobs, completions, proposals, status);
* ``predictions``: what a proposal predicted, a union on ``kind`` (trajectories, plans, latents, searches);
* ``endpoints``: the typed endpoint table (queryable -> request model, reply model);
* ``keys``: the whole Zenoh key space (``gplab/<lab>/...``);
* ``records``: what a trial's MCAP file holds;
* ``trial_file``: the check of a trial's MCAP file against the contract (orchestrator and learner);
* ``errors``: the error hierarchy shared by the SDK, CLI, daemon and workers.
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
