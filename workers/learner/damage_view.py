"""What the learner draws of damage recovery after each learn job: the behaviour map and ITE's adaptation.

Where it sits: the learner service (:mod:`workers.learner.service`) calls :meth:`DamageViews.log` after
:func:`orchestrator.telemetry.learner.log_proposal`, with the learn job, the strategy's proposal and the
job's :class:`~workers.learner.strategies.TrialData`. This module reads the numbers (the orchestrator's
telemetry layer imports no ``workers`` and no torch) and hands plain arrays to
:mod:`orchestrator.telemetry.damage`, which draws them:

* ``map_elites``: the archive the proposal ships (``model_b64``, decoded by
  :func:`workers.model_artifacts.archive_from_bytes`) as ``Archive.grid()``, and the proposal's diagnostics
  (``evaluations``, ``coverage``, ``qd_score``) added to the experiment's :class:`MapHistory`;
* ``ite``: the named map (``job.base_model``, fetched once per pin and kept), M-BOA rebuilt as the strategy
  builds it (:func:`workers.learner.strategies.ite.build_mboa` and ``replay`` over the job's trials), so
  the posterior mean, the niches tried in order and predicted against real per trial are M-BOA's own; the
  chosen gait is the proposal's ``chosen_niche`` (when it stopped: ``best_niche``).

Best effort, like the rest of the monitoring: a picture that cannot be made is logged as a warning and
the learn job goes on.
"""

from __future__ import annotations

import base64
import logging

import numpy as np

from orchestrator.telemetry.damage import (
    HeatMap,
    ItePicture,
    MapHistory,
    MapPicture,
    heat_map,
    log_ite,
    log_map,
    niche_cell,
)
from orchestrator.telemetry.monitor import Monitor
from robots.cards import card_for
from schemas.messages import LearnJob, NamedModelRef, Proposal
from schemas.qd import IteConfig, MapElitesConfig
from schemas.specs import ExperimentSpec
from workers.algorithms.qd import Archive
from workers.learner.strategies.base import TrialData
from workers.learner.strategies.ite import build_mboa, replay
from workers.model_artifacts import archive_from_bytes

log = logging.getLogger("gplab.monitor.damage")


def descriptor_names(spec: ExperimentSpec, dims: int) -> list[str]:
    """The card's descriptor names when it has ``dims`` of them, else ``d0, d1, ...``."""
    desc = card_for(spec.robot).descriptor
    names = list(desc.names) if desc is not None else []
    return names if len(names) == dims else [f"d{i}" for i in range(dims)]


def archive_heat_map(archive: Archive, spec: ExperimentSpec, values: np.ndarray | None = None) -> HeatMap:
    """The archive as a heat map; ``values``: per niche ``(niches,)`` instead of the elites' performance."""
    grid = archive.grid() if values is None else np.asarray(values, dtype=np.float64).reshape(archive.cells)
    return heat_map(grid, archive.lo.tolist(), archive.hi.tolist(), descriptor_names(spec, archive.descriptor_dim))


def map_picture(job: LearnJob, proposal: Proposal, history: MapHistory) -> MapPicture | None:
    """A ``map_elites`` learn job's picture, or ``None`` when its proposal ships no archive."""
    if proposal.model_b64 is None:
        return None
    archive = archive_from_bytes(base64.b64decode(proposal.model_b64))
    d = proposal.diagnostics
    progress = history.add(job.experiment_id, job.iteration, d.get("evaluations", float(len(job.trials))),
                           d.get("coverage", archive.coverage()), d.get("qd_score", archive.qd_score()))
    return MapPicture(archive_heat_map(archive, job.spec), progress)


def ite_picture(job: LearnJob, proposal: Proposal, archive: Archive, config: IteConfig) -> ItePicture:
    """An ``ite`` learn job's picture from its map, M-BOA replayed over the job's trials, and the proposal."""
    mboa, niches, params = build_mboa(archive, config)
    replay(mboa, params, job.trials, job.spec.task.duration_s)
    mean, _ = mboa.posterior()
    posterior = np.full(archive.niches, np.nan)
    posterior[niches] = mean
    cells = archive.cells
    tried = [niche_cell(int(niches[h.index]), cells) for h in mboa.history]
    d = proposal.diagnostics
    pick = d.get("chosen_niche", d.get("best_niche"))
    chosen, text = None, "no gait chosen yet"
    if pick is not None and int(pick) in set(niches.tolist()):
        row = int(np.flatnonzero(niches == int(pick))[0])
        chosen = niche_cell(int(pick), cells)
        _, _, desc, perf = archive.elites()
        names = descriptor_names(job.spec, archive.descriptor_dim)
        what = "next trial" if "chosen_niche" in d else "adapted: the best real gait"
        text = "\n".join([f"**{what}**: niche {int(pick)}", "",
                          "- descriptor: " + ", ".join(f"{n} {v:.3g}" for n, v in zip(names, desc[row], strict=True)),
                          f"- map performance {perf[row]:.3g}, posterior mean {mean[row]:.3g}",
                          "- gait parameters: " + ", ".join(f"{v:.4g}" for v in params[row])])
    prior = archive_heat_map(archive, job.spec)
    return ItePicture(prior=prior, posterior=archive_heat_map(archive, job.spec, posterior),
                      tried=tried, predicted=[h.predicted_mean for h in mboa.history],
                      predicted_std=[h.predicted_std for h in mboa.history], real=[h.real for h in mboa.history],
                      chosen=chosen, gait=text, threshold=float(config.alpha * mean.max()))


class DamageViews:
    """The damage-recovery pictures of one learner process: each map experiment's history, the last map read."""

    def __init__(self) -> None:
        self.history = MapHistory()
        self._map: tuple[NamedModelRef, Archive] | None = None

    def _archive(self, ref: NamedModelRef, data: TrialData) -> Archive:
        if self._map is None or self._map[0] != ref:
            self._map = (ref, archive_from_bytes(data.model(ref)))
        return self._map[1]

    def log(self, monitor: Monitor, job: LearnJob, proposal: Proposal, data: TrialData | None) -> None:
        """Draw the learn job's picture when its method has one (never raises)."""
        alg = job.spec.algorithm
        if not isinstance(alg, MapElitesConfig | IteConfig):
            return
        at = len(job.trials) if proposal.trials else max(len(job.trials) - 1, 0)
        try:
            if isinstance(alg, MapElitesConfig):
                picture = map_picture(job, proposal, self.history)
                if picture is not None:
                    log_map(monitor, job.experiment_id, at, picture)
            elif job.base_model is not None and data is not None:
                log_ite(monitor, job.experiment_id, at, ite_picture(job, proposal, self._archive(job.base_model, data),
                                                                    alg))
        except Exception as e:
            log.warning("rerun: no damage-recovery picture for %s iteration %d: %s", job.experiment_id,
                        job.iteration, e)
