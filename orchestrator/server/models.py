"""Named models (meta-RL): who holds a model name, the artifact it points to, what an experiment starts from.

Where it sits: inside the engine's transitions (:mod:`orchestrator.server.engine`), in their SAVEPOINTs.
At submit (step 1 of the loop) :meth:`NamedModels.admit` checks a spec's ``model`` before anything is
stored: ``meta`` must name a model that points at an artifact of the same robot, and is pinned to that
artifact (experiment, iteration, sha256, size), so a rerun of the spec starts from the same bytes
whatever the name points at later; ``save_as`` must not be held by another experiment. Then
:meth:`NamedModels.record` stores the pin and takes the name. In step 5 a proposal that carries a model
artifact moves its experiment's name to it (:meth:`NamedModels.artifact_stored`, in the proposal's
commit), and every learn job of a ``meta`` experiment carries its pin (:meth:`NamedModels.pin`). The
``orch/models`` endpoint lists the names (:meth:`NamedModels.listing`).

A name is held from the submit that takes it. It is free again only if its holder ended (done, failed,
cancelled) without ever shipping an artifact; a name that points at an artifact stays with its
experiment, since later experiments may be pinned to it.
"""

from __future__ import annotations

import hashlib

from orchestrator.server import codec
from orchestrator.server.artifacts import ArtifactStore
from orchestrator.server.rows import ModelPinRow, NamedModelRow
from orchestrator.server.store import Store
from schemas.errors import ConflictError, NotFoundError, SpecError, TooLargeError
from schemas.gpmpc import GPMPCPolicySpec
from schemas.messages import NamedModel, NamedModelRef, Proposal
from schemas.specs import ExperimentSpec


class NamedModels:
    """The model names of the lab over one database.

    Args:
        store: The database (the engine groups the calls in its transactions).
    """

    def __init__(self, store: Store) -> None:
        self.store = store

    def admit(self, spec: ExperimentSpec) -> NamedModelRef | None:
        """Check the ``model`` of a spec about to be submitted; nothing is stored.

        Returns:
            The artifact ``model.meta`` names now (what the experiment is pinned to), or ``None``.

        Raises:
            NotFoundError: ``model.meta`` names no model, or one that points at no artifact yet.
            SpecError: ``model.meta``'s model was learned on another robot.
            ConflictError: ``model.save_as`` is held by another experiment.
        """
        source = spec.model
        if source is None:
            return None
        if source.save_as is not None:
            self._check_free(source.save_as)
        if source.meta is None:
            return None
        row = self.store.named_model(source.meta)
        if row is None:
            raise NotFoundError(f"model.meta: no model named {source.meta!r}; known: {self._known()}")
        ref = _record(row).ref()
        if ref is None:
            raise NotFoundError(f"model.meta: model {source.meta!r} has no artifact yet (experiment "
                                f"{row.experiment_id} holds the name, its learner has shipped no model); "
                                f"known: {self._known()}")
        if row.robot != spec.robot.name:
            raise SpecError(f"model.meta: model {source.meta!r} was learned on {row.robot}; this experiment "
                            f"runs {spec.robot.name}")
        return ref

    def _check_free(self, name: str) -> None:
        row = self.store.named_model(name)
        if row is None:
            return
        holder = self.store.experiment(row.experiment_id)
        state = holder.state if holder is not None else "gone"
        if row.sha256 is None and state != "running":
            return  # its holder ended without a model: the name is free again
        what = f"it points at its model of iteration {row.iteration}" if row.sha256 is not None else "no model yet"
        raise ConflictError(f"model.save_as: the name {name!r} is held by experiment {row.experiment_id} "
                            f"({state}; {what}); choose another name")

    def _known(self) -> str:
        names = [r.name for r in self.store.named_models() if r.sha256 is not None]
        return ", ".join(names) if names else "none"

    def record(self, exp_id: str, spec: ExperimentSpec, pin: NamedModelRef | None, now: float) -> None:
        """Store what :meth:`admit` allowed for the new experiment ``exp_id``: its pin, and its ``save_as`` name."""
        if pin is not None:
            self.store.insert_pin(ModelPinRow(exp_id, pin.name, pin.experiment_id, pin.iteration, pin.sha256,
                                              pin.size, now))
        if spec.model is not None and spec.model.save_as is not None:
            self.store.hold_model_name(spec.model.save_as, exp_id, spec.robot.name, spec.algorithm.kind, now)

    def artifact_stored(self, exp_id: str, spec: ExperimentSpec, iteration: int, sha256: str, size: int,
                        now: float) -> None:
        """A proposal of ``exp_id`` stored a model artifact: its ``save_as`` name (if any) points at it now."""
        if spec.model is None or spec.model.save_as is None:
            return
        name = spec.model.save_as
        if self.store.point_model_name(name, exp_id, iteration, sha256, size, now):
            return
        if self.store.named_model(name) is None:  # its row is missing (a hand-edited database): take it again
            self.store.hold_model_name(name, exp_id, spec.robot.name, spec.algorithm.kind, now)
            self.store.point_model_name(name, exp_id, iteration, sha256, size, now)

    def pin(self, exp_id: str) -> NamedModelRef | None:
        """The named model artifact ``exp_id`` starts from, as pinned at its submit (``None``: none)."""
        row = self.store.pin(exp_id)
        if row is None:
            return None
        return NamedModelRef(name=row.name, experiment_id=row.source_experiment, iteration=row.iteration,
                             sha256=row.sha256, size=row.size)

    def listing(self, name: str | None = None) -> list[NamedModel]:
        """Every model name (or the one called ``name``), by name.

        Raises:
            NotFoundError: ``name`` names no model.
        """
        if name is None:
            return [_record(r) for r in self.store.named_models()]
        row = self.store.named_model(name)
        if row is None:
            raise NotFoundError(f"no model named {name!r}; known: {self._known()}")
        return [_record(row)]


def _record(r: NamedModelRow) -> NamedModel:
    return NamedModel(name=r.name, experiment_id=r.experiment_id, iteration=r.iteration, sha256=r.sha256, size=r.size,
                      robot=r.robot, algorithm=r.algorithm, created_at=r.created_at, updated_at=r.updated_at)


def checked_model(artifacts: ArtifactStore, exp_id: str, iteration: int,
                  p: Proposal) -> tuple[bytes | None, str | None]:
    """A proposal's model artifact decoded (bytes and sha256, or ``None``s), with every trial's reference to it
    or to a model stored before checked.

    Raises:
        SpecError: the artifact is not base64, or a trial names a model that is not this one and not one stored
            before (wrong iteration, digest or size).
        TooLargeError: the artifact exceeds the store's bound.
    """
    data: bytes | None = None
    if p.model_b64 is not None:
        data = codec.decode_b64(p.model_b64, "proposal.model_b64")
        if len(data) > artifacts.max_model_bytes:
            raise TooLargeError(f"proposal.model_b64: a model artifact of {len(data)} bytes exceeds the bound "
                                f"of {artifacts.max_model_bytes}")
    digest = hashlib.sha256(data).hexdigest() if data is not None else None
    for k, t in enumerate(p.trials):
        ref = t.policy.model if isinstance(t.policy, GPMPCPolicySpec) else None
        if ref is None:
            continue
        if ref.iteration == iteration:
            if data is None or ref.sha256 != digest or ref.size != len(data):
                raise SpecError(f"proposal.trials[{k}].policy.model: names the model of iteration {iteration}, "
                                "which the proposal does not carry with that digest and size")
        elif ref.iteration > iteration:
            raise SpecError(f"proposal.trials[{k}].policy.model: iteration {ref.iteration} is in the future")
        else:
            stored = artifacts.read_model(exp_id, ref.iteration)
            if hashlib.sha256(stored).hexdigest() != ref.sha256:
                raise SpecError(f"proposal.trials[{k}].policy.model: digest differs from the stored model of "
                                f"iteration {ref.iteration}")
    return data, digest
