"""Intelligent Trial and Error as a learner strategy (``algorithm.kind == "ite"``, step 5 of the loop).

Cully, Clune, Tarapore & Mouret (Nature 2015): a damaged robot adapts by trying the gaits of a behaviour map
built beforehand (a ``map_elites`` experiment registered with ``model: {save_as: NAME}``), chosen by M-BOA
(:class:`workers.algorithms.qd.MBOA`): a GP over the descriptor space whose prior mean is the map's performance
of each niche. The spec names the map with ``model: {meta: NAME}``; the orchestrator pins it at submit and each
learn job carries the pin (``LearnJob.base_model``). Every learn job:

1. fetches and checks the map (:func:`workers.model_artifacts.archive_from_bytes`) and builds M-BOA over its
   filled niches, their descriptors scaled to ``[0, 1]`` by the map's descriptor box (``lengthscale`` is then
   in Cully's units), with the config's settings;
2. replays the experiment's finished trials in order (:meth:`MBOA.observe`): each ran one niche's gait, found
   again by its parameters, and its real performance is the walk task's score per second
   (:func:`workers.learner.strategies.map_elites.performance`), as in the map;
3. stops the experiment (a proposal with no trials and ``stop``) when :meth:`MBOA.should_stop`: the best real
   performance reached ``alpha`` times the highest posterior mean, or ``max_trials`` trials ran;
4. otherwise proposes one trial: the UCB niche's gait (:meth:`MBOA.next`; the map's best niche first) on the
   experiment's robot, the damaged configuration.

Diagnostics per learn job: the niche chosen and its predicted mean and standard deviation, the posterior
maximum, the best real performance, and the last trial's real performance beside what was predicted for it
(so the proposals in order give predicted against real per trial). No randomness but the trials' seeds.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from robots.cards import card_for
from schemas.errors import SpecError
from schemas.messages import LearnJob, Proposal, TrialRecord
from schemas.qd import IteConfig
from workers.algorithms.qd import MBOA, Archive, MBOATrial
from workers.learner.strategies.base import Strategy, StrategyError, TrialData
from workers.learner.strategies.map_elites import descriptor_box, performance
from workers.learner.strategies.observations import is_usable
from workers.learner.strategies.params import make_trials, policy_to_params
from workers.model_artifacts import archive_from_bytes


def build_mboa(archive: Archive, config: IteConfig) -> tuple[MBOA, np.ndarray, np.ndarray]:
    """M-BOA over the map's filled niches: ``(mboa, niche indices (m,), gait params (m, p))``, row ``i`` of the
    prior being niche ``indices[i]``.

    Raises:
        StrategyError: the map has no filled niche.
    """
    idx, params, desc, perf = archive.elites()
    if not idx.size:
        raise StrategyError("ite: the behaviour map has no filled niche to try")
    scaled = (desc - archive.lo) / (archive.hi - archive.lo)
    mboa = MBOA(scaled, perf, lengthscale=config.lengthscale, signal_variance=config.signal_variance,
                noise=config.noise, kappa=config.kappa, alpha=config.alpha, budget=config.max_trials)
    return mboa, idx, params


def replay(mboa: MBOA, params: np.ndarray, trials: Sequence[TrialRecord], duration_s: float) -> tuple[int, int]:
    """Observe each finished trial of ``trials`` in index order at the prior row whose gait it ran.

    Returns:
        ``(observed, excluded)``: trials fed to M-BOA, and finished ones left out (failed, no result, or a gait
        that is not one of the map's).
    """
    rows: dict[tuple[float, ...], int] = {}
    for i, row in enumerate(params.tolist()):
        rows.setdefault(tuple(row), i)
    observed = excluded = 0
    for t in sorted(trials, key=lambda r: r.index):
        if t.state in ("queued", "running") and t.result is None:
            continue
        gait = policy_to_params(t.spec.policy)
        row = None if gait is None else rows.get(tuple(gait))
        if row is None or t.result is None or not is_usable(t):
            excluded += 1
            continue
        mboa.observe(row, performance(t.result, duration_s))
        observed += 1
    return observed, excluded


def _last(trial: MBOATrial | None, niches: np.ndarray) -> dict[str, float]:
    if trial is None:
        return {}
    return {"last_niche": float(niches[trial.index]), "last_real": trial.real,
            "last_predicted_mean": trial.predicted_mean, "last_predicted_std": trial.predicted_std,
            "last_error": trial.real - trial.predicted_mean}


class IteStrategy(Strategy[IteConfig]):
    """M-BOA over a named behaviour map, one real trial per learn job, stopping by Cully's rule."""

    config_type = IteConfig

    def propose_for(self, job: LearnJob, config: IteConfig, data: TrialData | None) -> Proposal:
        """Replay the real trials, then stop or propose the next niche's gait.

        Raises:
            StrategyError: no map is named or fetchable, the named model is not a map, or its shape does not
                fit the robot (descriptor dimensions, gait parameters).
        """
        base = job.base_model
        if base is None:
            raise StrategyError("ite adapts from a behaviour map: the experiment names none (model: {meta: NAME})")
        if data is None:
            raise StrategyError("ite needs the named map's bytes (a TrialData accessor that fetches models)")
        try:
            archive = archive_from_bytes(data.model(base))
        except SpecError as e:
            raise StrategyError(f"ite: model {base.name!r} is not a behaviour map: {e}") from None
        card = card_for(job.spec.robot)
        lo, _ = descriptor_box(card)
        gait = card.policy("gait")
        if archive.descriptor_dim != len(lo) or gait is None or archive.param_dim != len(gait.params):
            raise StrategyError(f"ite: map {base.name!r} has {archive.descriptor_dim} descriptor dim(s) and "
                                f"{archive.param_dim} parameters; {card.name} reports {len(lo)} and its gait has "
                                f"{0 if gait is None else len(gait.params)}")
        mboa, niches, params = build_mboa(archive, config)
        observed, excluded = replay(mboa, params, job.trials, job.spec.task.duration_s)
        mean, std = mboa.posterior()
        best = mboa.best()
        diagnostics = {"map_niches": float(mboa.niches), "trials_observed": float(observed),
                       "excluded": float(excluded), "posterior_max": float(mean.max()),
                       "posterior_argmax_niche": float(niches[int(np.argmax(mean))]),
                       **_last(mboa.history[-1] if mboa.history else None, niches)}
        if best is not None:
            diagnostics.update({"best_real": best.real, "best_niche": float(niches[best.index])})
        if mboa.should_stop():
            why = (f"{len(mboa.history)} trial(s), the budget of {mboa.budget}" if len(mboa.history) >= mboa.budget
                   else f"best real {best.real:.3f} >= {mboa.alpha:g} x posterior max {mean.max():.3f}"
                   if best is not None else "")
            return Proposal(iteration=job.iteration, trials=[], stop=True, diagnostics=diagnostics,
                            message=f"ite: adapted ({why}); best niche {diagnostics.get('best_niche', -1):.0f}")
        row = mboa.next()
        diagnostics.update({"chosen_niche": float(niches[row]), "predicted_mean": float(mean[row]),
                            "predicted_std": float(std[row])})
        return Proposal(iteration=job.iteration, trials=make_trials([params[row].tolist()], job.spec, job.iteration),
                        diagnostics=diagnostics, expected_cost_after=-float(mean[row]) * job.spec.task.duration_s,
                        message=f"ite: trial {observed + 1} tries niche {int(niches[row])} (predicted "
                                f"{mean[row]:.3f} +- {std[row]:.3f}; posterior max {mean.max():.3f})")
