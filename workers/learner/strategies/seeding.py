"""Seeds of a strategy's randomness (step 5 of the loop: every draw of a proposal is reproducible).

Strategies never touch a global RNG. Each random stream of a learn job (BO's Sobol scrambling, a
random search's draws, PILCO's restarts, ...) is seeded with :func:`stream_seed` from
``(spec.seed, iteration, stream name)``, and each proposed trial gets its own seed from
:func:`trial_seeds` (the sim worker seeds the trial's initial state and noise with it). The same job
therefore always gets the same proposal.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import numpy as np

from schemas.messages import LearnJob, Proposal, TrialRecord
from schemas.specs import RandomPolicySpec, TrialSpec

#: Trial seeds lie in ``[0, 2**63)`` (the range :class:`~schemas.specs.TrialSpec` accepts).
SEED_BOUND = 2**63
_TRIAL_DOMAIN = 1  # spawn-key domain of per-trial seeds
_STREAM_DOMAIN = 2  # spawn-key domain of a strategy's internal random streams


def derive_seed(root: int, *keys: int) -> int:
    """Hash ``root`` and non-negative integer ``keys`` into a seed in ``[0, 2**63)``.

    Uses :class:`numpy.random.SeedSequence` (``entropy=root``, ``spawn_key=keys``), so different key
    tuples give statistically independent seeds.
    """
    state = np.random.SeedSequence(entropy=int(root), spawn_key=tuple(int(k) for k in keys))
    return int(state.generate_state(1, dtype=np.uint64)[0]) >> 1


def stream_seed(spec_seed: int, iteration: int, stream: str) -> int:
    """Seed of a strategy's internal random stream ``stream`` (e.g. ``"bo.sobol"``) at ``iteration``."""
    return derive_seed(spec_seed, _STREAM_DOMAIN, iteration, zlib.crc32(stream.encode("utf-8")))


def trial_seeds(spec_seed: int, iteration: int, n: int) -> list[int]:
    """Seeds of the ``n`` trials proposed at ``iteration``: ``derive_seed(spec_seed, TRIAL, it, k)``.

    Seeds are distinct within the batch (a collision, probability ~2**-63, moves on to the next k)
    and independent across iterations.
    """
    seeds: list[int] = []
    k = 0
    while len(seeds) < n:
        s = derive_seed(spec_seed, _TRIAL_DOMAIN, iteration, k)
        if s not in seeds:
            seeds.append(s)
        k += 1
    return seeds


def random_first(job: LearnJob, initial_random_trials: int, usable: Sequence[TrialRecord], method: str) -> Proposal:
    """The proposal of the random trials a model-based method starts from: what is left of
    ``initial_random_trials`` (at least one, at most the trials left), seeded from the spec's seed."""
    done = sum(isinstance(t.spec.policy, RandomPolicySpec) for t in usable)
    n = min(max(initial_random_trials - done, 1), job.remaining_trials)
    seeds = trial_seeds(job.spec.seed, job.iteration, n)
    return Proposal(iteration=job.iteration,
                    trials=[TrialSpec(policy=RandomPolicySpec(), seed=s, iteration=job.iteration) for s in seeds],
                    message=f"{method}: {n} random trial(s) (iteration {job.iteration})",
                    diagnostics={"n_trials_used": float(len(usable))})
