"""PILCO learns: one iteration on real cart-pole rollouts turns a random trial into a policy that balances.

The test fails if the learner stops learning (a broken gradient, a model that ignores its data, a policy the
worker runs differently from the one optimised): after one random trial of the balance task (2 s, start
near upright, measurement noise 0.01), one PILCO iteration with a linear policy must cut both the predicted
and the real cost of the next trial to under half. Everything is seeded, so the figures are the same on
every machine (real cost 17.1 -> 3.1 here); it takes about 10 s on 2 cores.
"""

from __future__ import annotations

from schemas.specs import ExperimentSpec, PilcoPolicySpec, RandomPolicySpec
from tests.helpers.pilco_loop import Loop


def test_one_pilco_iteration_halves_the_cost_of_balancing() -> None:
    spec = ExperimentSpec.model_validate({
        "name": "pilco-learns", "robot": {"name": "cartpole", "pole_length": 0.6, "noise_std": 0.01},
        "task": {"name": "balance", "duration_s": 2.0},
        "algorithm": {"kind": "pilco", "policy": "linear", "optimiser_iters": 30, "gp_iters": 50, "gp_restarts": 1},
        "budget": {"max_trials": 4}, "seed": 0})
    loop = Loop(spec)
    loop.step()
    p = loop.step()
    random_trial, learned = loop.trials
    assert isinstance(random_trial.spec.policy, RandomPolicySpec) and isinstance(learned.spec.policy, PilcoPolicySpec)
    assert p.expected_cost_before is not None and p.expected_cost_after is not None
    assert p.expected_cost_after < 0.5 * p.expected_cost_before, p.message
    assert random_trial.result is not None and learned.result is not None
    assert learned.result.total_cost < 0.5 * random_trial.result.total_cost, (random_trial.result, learned.result)
