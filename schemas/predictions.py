"""What a learner predicted, as its proposal carries it (step 5 of the loop; read by the monitoring in steps 6-7).

A :class:`~schemas.messages.Proposal` holds one :data:`Predictions` value, a union discriminated on ``kind``:

* :class:`NoPredictions` (``none``): nothing predicted (random first trials, a stop);
* :class:`PolicyPrediction` (``trajectory``): PILCO's predicted state trajectory under the proposed policy;
* :class:`FirstPlan` (``gpmpc-first-plan``): GP-MPC's first plan from the start distribution, the predicted
  trajectory with the planned controls;
* :class:`LatentPlan` (``latent-plan``): meta-RL's first plan with each configuration's latent embedding
  (:class:`LatentEmbeddings`);
* :class:`SearchPredictions` (``search``): random search's incumbent (:class:`Incumbent`) and candidates;
* :class:`BOPredictions` (``bo``): Bayesian optimisation's, plus the posterior at the candidates and the
  posterior slices through the incumbent (:class:`BOSlices`).

The readers (the learner's Rerun logging, ``gplab report``, the benchmarks) test the variant with
``isinstance`` (:class:`PredictedTrajectory` for every variant that holds a trajectory, :class:`Candidates`
for both searches) and read its fields.

Older learners sent the same entries as a plain dict without ``kind`` (only GP-MPC's plan had one, and
meta-RL put its ``latents`` into that plan). :func:`legacy_kind` names the variant of such a dict from
the keys it holds, so every stored proposal still loads; a dict of no known shape, or a ``kind`` of no
variant, is refused with the reason. Every variant dumps only the fields that were given (and its
``kind``): the JSON of an optional entry a learner left out stays without it.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from annotated_types import MaxLen
from pydantic import (
    BeforeValidator,
    Field,
    SerializerFunctionWrapHandler,
    StringConstraints,
    model_serializer,
    model_validator,
)

from schemas.base import MAX_DIM, MAX_STEPS, MAX_TEXT, Model, Name, Text, Vector
from schemas.base import Matrix as SquareMatrix

#: A sequence of numbers (over time, over candidates, over a parameter vector): at most ``MAX_STEPS``.
Floats = Annotated[list[float], MaxLen(MAX_STEPS)]
#: Rows (over time, over candidates) of at most ``MAX_DIM`` numbers each: at most ``MAX_STEPS`` rows.
Matrix = Annotated[list[Vector], MaxLen(MAX_STEPS)]
#: Values of a posterior slice: ``None`` where the posterior or the acquisition was not finite.
MaybeFloats = Annotated[list[float | None], MaxLen(MAX_STEPS)]


def _shape(rows: list[list[Any]], what: str) -> tuple[int, int]:
    """``(rows, columns)`` of a rectangular nested list, refused when ragged."""
    widths = {len(r) for r in rows}
    if len(widths) > 1:
        raise ValueError(f"{what} is ragged: rows of {sorted(widths)} entries")
    return len(rows), widths.pop() if widths else 0


class Entry(Model):
    """A prediction entry: dumps the fields that were given and its ``kind``, nothing left at a default."""

    @model_serializer(mode="wrap")
    def _given_fields(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        data: dict[str, Any] = handler(self)
        given = self.model_fields_set | {"kind"}
        return {k: v for k, v in data.items() if k in given}


class NoPredictions(Entry):
    """Nothing predicted: the proposal of random first trials, of a stop, of a method without a model."""

    kind: Literal["none"] = "none"


# ---------------------------------------------------------------------------------- trajectories


class PredictedTrajectory(Entry):
    """A Gaussian state trajectory predicted from the start distribution; row ``t`` is the state at ``t * dt``.

    Not a variant itself: the base of those that hold a trajectory. ``covs`` or ``stds`` (or both, as
    the learners send) give the spread; :meth:`std_devs` reads it either way.
    """

    means: Matrix = Field(min_length=1, description="(H+1) x S predicted state means")
    covs: list[SquareMatrix] | None = Field(None, max_length=MAX_STEPS,
                                      description="(H+1) x S x S predicted state covariances")
    stds: Matrix | None = Field(None, description="(H+1) x S square roots of the covariances' diagonals")
    expected_costs: Floats = Field(description="H expected costs E[c(x_t)], t = 1..H")
    dt: float = Field(gt=0, description="control period (s) between rows")
    state_names: list[Name] = Field(max_length=MAX_DIM, description="a name per state dimension")

    @model_validator(mode="after")
    def _shapes(self) -> PredictedTrajectory:
        steps, dims = _shape(self.means, "means")
        if dims < 1:
            raise ValueError("means has rows of no state dimension")
        if self.covs is None and self.stds is None:
            raise ValueError("a predicted trajectory needs covs or stds")
        if self.stds is not None and _shape(self.stds, "stds") != (steps, dims):
            raise ValueError(f"stds has shape {_shape(self.stds, 'stds')}; means has {(steps, dims)}")
        if self.covs is not None and (len(self.covs) != steps
                                      or any(_shape(c, "covs") != (dims, dims) for c in self.covs)):
            raise ValueError(f"covs must be {steps} matrices of {dims} x {dims}")
        return self

    def std_devs(self) -> Matrix:
        """``(H+1) x S`` standard deviations: ``stds``, else the square roots of the covariances' diagonals
        (negative variances clipped to zero)."""
        if self.stds is not None:
            return [[abs(s) for s in row] for row in self.stds]
        assert self.covs is not None  # the validator wants one of the two
        return [[math.sqrt(max(c[i][i], 0.0)) for i in range(len(c))] for c in self.covs]


class PolicyPrediction(PredictedTrajectory):
    """PILCO: the trajectory predicted under the proposed policy, which the real rollout is held against."""

    kind: Literal["trajectory"] = "trajectory"


class PlannedTrajectory(PredictedTrajectory):
    """A GP-MPC plan: the predicted trajectory under the planned open-loop controls (base of the plan variants)."""

    controls: Matrix = Field(description="H x U planned controls")
    feasible: bool = Field(description="the plan met the state constraints")


class FirstPlan(PlannedTrajectory):
    """GP-MPC: the first plan from the start distribution (the tube the worker starts from)."""

    kind: Literal["gpmpc-first-plan"] = "gpmpc-first-plan"


class LatentEmbeddings(Entry):
    """Meta-RL: each configuration's latent belief ``q(h_p) = N(means[p], diag vars[p])``."""

    means: Matrix = Field(description="P x L latent means")
    vars: Matrix = Field(description="P x L latent variances")
    labels: list[Annotated[str, StringConstraints(max_length=MAX_TEXT)]] = Field(
        max_length=MAX_DIM, description="a label per configuration (its parameters)")
    solved: list[bool] = Field(max_length=MAX_DIM, description="per configuration: it has had a successful trial")

    @model_validator(mode="after")
    def _shapes(self) -> LatentEmbeddings:
        shape = _shape(self.means, "latents.means")
        if _shape(self.vars, "latents.vars") != shape:
            raise ValueError(f"latents.vars has shape {_shape(self.vars, 'latents.vars')}; the means have {shape}")
        if any(v < 0 for row in self.vars for v in row):
            raise ValueError("latents.vars must not be negative")
        return self


class LatentPlan(PlannedTrajectory):
    """Meta-RL (``gpmpc_meta``, mode ``meta``): the first configuration's first plan and the latent embeddings."""

    kind: Literal["latent-plan"] = "latent-plan"
    latents: LatentEmbeddings


# -------------------------------------------------------------------------------------- searches


class Incumbent(Entry):
    """The best candidate observed so far (the lowest mean cost over its starts)."""

    trial_index: int = Field(ge=0, description="its trial (the first of its starts)")
    params: Floats
    cost: float = Field(description="its observed total cost (the mean over its starts)")
    trial_indices: list[int] | None = Field(None, max_length=MAX_DIM,
                                            description="the trials of each start (several starts only)")
    starts: int | None = Field(None, ge=1, description="finished starts (several starts only)")
    posterior_mean_cost: float | None = Field(None, description="BO: the posterior mean cost at its parameters")


class Candidates(Entry):
    """What a search proposes: the new parameter rows and the incumbent (base of both search variants)."""

    incumbent: Incumbent | None = None
    candidates: Matrix = Field(description="the new candidates' parameter rows")
    confirm: Matrix | None = Field(None, description="replicate: survivors: candidates run from one more start")


class SearchPredictions(Candidates):
    """Random search: uniform draws in the bounds."""

    kind: Literal["search"] = "search"


class SliceDim(Entry):
    """The posterior along one parameter through the incumbent: its bounds and ``points`` values each."""

    index: int = Field(ge=0)
    low: float
    high: float
    x: MaybeFloats
    mean_cost: MaybeFloats
    std_cost: MaybeFloats
    acquisition: MaybeFloats

    @model_validator(mode="after")
    def _lengths(self) -> SliceDim:
        n = {len(self.x), len(self.mean_cost), len(self.std_cost), len(self.acquisition)}
        if len(n) > 1:
            raise ValueError(f"slice {self.index}: x, mean_cost, std_cost and acquisition differ in length")
        return self


class BOSlices(Entry):
    """BO's posterior slices through the incumbent (monitoring only): one :class:`SliceDim` per parameter, or
    an ``error`` and no dims when they could not be computed."""

    incumbent: Floats = Field(default_factory=list)
    incumbent_mean_cost: float | None = None
    points: int = Field(0, ge=0)
    dims: list[SliceDim] = Field(max_length=MAX_DIM)
    error: Text | None = None


class BOPredictions(Candidates):
    """Bayesian optimisation: after an acquisition step also its name, the posterior cost (and survival) at
    the candidates and the slices; a Sobol step sends the candidates alone."""

    kind: Literal["bo"] = "bo"
    acquisition: Literal["qlognei", "ucb"] | None = None
    posterior_mean_cost: Floats | None = None
    posterior_std_cost: Floats | None = None
    posterior_mean_survival: Floats | None = None
    slices: BOSlices | None = None


# ---------------------------------------------------------------------------------------- the union

#: Keys only a BO proposal's predictions held.
_BO_KEYS = frozenset({"acquisition", "posterior_mean_cost", "posterior_std_cost", "posterior_mean_survival",
                      "slices"})


def legacy_kind(value: dict[str, Any]) -> str:
    """The variant of a predictions dict as learners sent it before it had a ``kind``.

    ``{}``: ``none``; ``means``: ``trajectory`` (PILCO), or ``latent-plan`` with ``latents``; a BO-only
    key: ``bo``; ``candidates`` or ``incumbent``: ``search`` (random search, or BO's Sobol steps, which
    held the same keys).

    Raises:
        ValueError: the dict holds none of these keys.
    """
    if not value:
        return "none"
    if "means" in value:
        return "latent-plan" if "latents" in value else "trajectory"
    if _BO_KEYS & value.keys():
        return "bo"
    if "candidates" in value or "incumbent" in value:
        return "search"
    raise ValueError(f"predictions without a kind of no known shape (keys {sorted(map(str, value))[:8]}); expected a "
                     f"kind of {sorted(KINDS)}")


def _tagged(value: Any) -> Any:
    """Give a dict without ``kind`` the kind its keys name (:func:`legacy_kind`); meta-RL's old plan with
    latents (``kind: gpmpc-first-plan``) becomes a ``latent-plan``."""
    if not isinstance(value, dict):
        return value
    if "kind" not in value:
        return {"kind": legacy_kind(value), **value}
    if value["kind"] == "gpmpc-first-plan" and "latents" in value:
        return {**value, "kind": "latent-plan"}
    return value


#: What a proposal predicted: one variant, discriminated on ``kind`` (older untagged dicts are tagged first).
Predictions = Annotated[
    NoPredictions | PolicyPrediction | FirstPlan | LatentPlan | SearchPredictions | BOPredictions,
    Field(discriminator="kind"),
    BeforeValidator(_tagged),
]
#: The ``kind`` of every variant.
KINDS = frozenset({"none", "trajectory", "gpmpc-first-plan", "latent-plan", "search", "bo"})
