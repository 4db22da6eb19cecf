"""The strategy interface (step 5 of the loop: a learn job becomes a proposal).

The learner service leases a :class:`~schemas.messages.LearnJob`, looks the experiment's strategy up
by ``spec.algorithm.kind`` (:mod:`workers.learner.strategies.registry`) and calls
:meth:`Strategy.propose`, which quarantines the bad trials (:mod:`workers.learner.strategies.screening`)
and returns a :class:`~schemas.messages.Proposal`: the next
:class:`~schemas.specs.TrialSpec` objects plus diagnostics and predictions.

:meth:`Strategy.propose` is a template method. It does what every strategy must do first (check that
the job is of the strategy's kind, narrow ``spec.algorithm`` to the strategy's config type, answer a
spent budget with the stop proposal) and then hands the job to :meth:`Strategy.propose_for`, the one
method a strategy implements. Strategies are pure: no I/O, no logging, randomness only from seeds
derived from ``spec.seed`` and the iteration (:mod:`workers.learner.strategies.seeding`).
Model-based strategies that need whole trajectories get a :class:`TrialData` accessor; the service
injects it, the strategy never opens files itself.
"""

from __future__ import annotations

import abc
import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, Generic, TypeVar

from schemas.base import Model
from schemas.errors import GplabError
from schemas.messages import LearnJob, NamedModelRef, Proposal
from workers.learner.strategies import screening

#: The ``spec.algorithm`` config a strategy answers (one of ``schemas.specs.AlgorithmConfig``).
ConfigT = TypeVar("ConfigT", bound=Model)


class StrategyError(GplabError):
    """A learn job does not fit the strategy asked to answer it (wrong config kind, bad shapes)."""

    code = "invalid"


class UnknownStrategyError(StrategyError):
    """No strategy is registered under the requested kind."""


@dataclass(frozen=True)
class TrialData:
    """Accessor for full trial trajectories and stored model artifacts, injected by the learner service.

    Attributes:
        fetch: ``fetch(index) -> bytes`` returns the MCAP file of the experiment's trial ``index``.
        fetch_model: ``fetch_model(experiment_id, iteration) -> bytes`` returns a model artifact the
            orchestrator stored (``orch/model-data``); ``None``: this learner cannot fetch models.
    """

    fetch: Callable[[int], bytes]
    fetch_model: Callable[[str, int], bytes] | None = None

    def mcap(self, index: int) -> bytes:
        """Return the MCAP bytes of trial ``index``."""
        return self.fetch(index)

    def model(self, ref: NamedModelRef) -> bytes:
        """Return the bytes of a named model artifact (e.g. ``job.base_model``), checked against ``ref``.

        Raises:
            StrategyError: no model fetcher was injected, or the bytes differ from ``ref`` in size or sha256.
            NotFoundError: the orchestrator has no such artifact.
        """
        if self.fetch_model is None:
            raise StrategyError(f"model {ref.name!r}: this learner was given no way to fetch model artifacts")
        data = self.fetch_model(ref.experiment_id, ref.iteration)
        if len(data) != ref.size:
            raise StrategyError(f"model {ref.name!r} (iteration {ref.iteration} of {ref.experiment_id}): "
                                f"{len(data)} bytes arrived, the pinned artifact has {ref.size}")
        if hashlib.sha256(data).hexdigest() != ref.sha256:
            raise StrategyError(f"model {ref.name!r} (iteration {ref.iteration} of {ref.experiment_id}): the bytes "
                                f"do not have the pinned sha256 {ref.sha256[:12]}...")
        return data


def config_kind(config_type: type[Model]) -> str:
    """The ``algorithm.kind`` a config model stands for: the default of its ``kind`` field.

    The kind is written once, in the config; the strategy class (:attr:`Strategy.kind`) and the registry
    (:func:`~workers.learner.strategies.registry.register_strategy`) read it from there.

    Raises:
        StrategyError: ``config_type`` has no ``kind`` field with a non-empty string default.
    """
    field = config_type.model_fields.get("kind")
    kind = None if field is None else field.default
    if not isinstance(kind, str) or not kind:
        raise StrategyError(f"{config_type.__name__} names no kind: an algorithm config needs a field "
                            f"kind: Literal[...] with that string as its default")
    return kind


def stop_proposal(job: LearnJob, kind: str) -> Proposal:
    """The proposal for a job with no budget left: no trials, ``stop=True``."""
    return Proposal(iteration=job.iteration, trials=[], stop=True, message=f"{kind}: trial budget spent")


class Strategy(abc.ABC, Generic[ConfigT]):
    """A learner strategy: turns a learn job (all trials so far) into the next trials.

    Subclasses set :attr:`config_type` to the config model of ``spec.algorithm`` they answer and
    implement :meth:`propose_for`; :attr:`kind` follows from the config (:func:`config_kind`), and a
    subclass that writes it itself is refused.

    Attributes:
        kind: The ``algorithm.kind`` this strategy answers, ``config_kind(config_type)``.
        config_type: The config model of ``spec.algorithm`` for that kind.
    """

    kind: ClassVar[str]
    config_type: type[ConfigT]
    #: Whether the strategy learns from trial files (then :meth:`propose` screens them too).
    reads_trial_files: ClassVar[bool] = False

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "kind" in cls.__dict__:
            raise TypeError(f"{cls.__name__} sets kind; a strategy's kind comes from its config_type's kind field")
        config_type = getattr(cls, "config_type", None)  # set here or inherited; the abstract bases have none
        if config_type is not None:
            cls.kind = config_kind(config_type)

    def propose(self, job: LearnJob, data: TrialData | None = None) -> Proposal:
        """Return the proposal for ``job``.

        Args:
            job: The learn job; ``job.trials == []`` asks for the initial batch.
            data: Accessor for trial trajectories (model-based strategies); ``None`` when not needed.

        Returns:
            At most ``job.remaining_trials`` trial specs for ``job.iteration``; with no budget left,
            no trials and ``stop=True``.

        A finished trial whose record or (:attr:`reads_trial_files`) file breaks the contract is quarantined
        first (:func:`~workers.learner.strategies.screening.screen`): the strategy sees it as failed, the
        proposal reports it, and the job goes on without it.

        Raises:
            StrategyError: ``job.spec.algorithm`` is not of this strategy's kind (or the strategy
                refuses the job, see :meth:`propose_for`).
        """
        config = job.spec.algorithm
        if config.kind != self.kind or not isinstance(config, self.config_type):
            raise StrategyError(
                f"strategy {self.kind!r} cannot answer a job whose algorithm.kind is {config.kind!r} "
                f"(it expects a {self.config_type.__name__})"
            )
        if job.remaining_trials <= 0:
            return stop_proposal(job, self.kind)
        screened = screening.screen(job, data if self.reads_trial_files else None)
        return screened.report(self.propose_for(screened.job, config, data))

    @abc.abstractmethod
    def propose_for(self, job: LearnJob, config: ConfigT, data: TrialData | None) -> Proposal:
        """Answer a job of this strategy's kind that has budget left.

        Args:
            job: The learn job (``job.remaining_trials >= 1``).
            config: ``job.spec.algorithm``, narrowed to :attr:`config_type`.
            data: Accessor for trial trajectories, or ``None``.

        Returns:
            At most ``job.remaining_trials`` trial specs for ``job.iteration``.
        """
