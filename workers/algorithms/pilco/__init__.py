"""PILCO (Deisenroth & Rasmussen 2011): policies, moment-matched long-term prediction, policy search.

Stands on ``gp`` (the dynamics model, the features, the moment matching) and ``costs``; independent of the
other methods. Modules, with their public names:

* ``policies`` - RBF-network and linear policies through the sine squash, their typed parameters and dict
  forms (the sim worker rebuilds the shipped policy with this code): ``Policy``, ``RBFPolicy``,
  ``LinearPolicy``, ``policy_from_dict``, ``policy_from_params``.
* ``batch`` - the total predicted cost of a batch of policies in one pass (the screening of fresh starts):
  ``joint_with_trig_batch``, ``moment_match_batch``, ``PolicyBatch``, ``batched_total_cost``.
* ``policy_search`` - one-step propagation, long-term prediction, screening and L-BFGS policy search:
  ``propagate``, ``RolloutPrediction``, ``rollout_prediction``, ``PolicyOptResult``, ``ScreenResult``,
  ``fresh_starts``, ``screen_policies``, ``optimise_policy``.
"""

from workers.algorithms.pilco.batch import PolicyBatch, batched_total_cost, joint_with_trig_batch, moment_match_batch
from workers.algorithms.pilco.policies import LinearPolicy, Policy, RBFPolicy, policy_from_dict, policy_from_params
from workers.algorithms.pilco.policy_search import (
    PolicyOptResult,
    RolloutPrediction,
    ScreenResult,
    fresh_starts,
    optimise_policy,
    propagate,
    rollout_prediction,
    screen_policies,
)

__all__ = ["LinearPolicy", "Policy", "PolicyBatch", "PolicyOptResult", "RBFPolicy", "RolloutPrediction", "ScreenResult",
           "batched_total_cost", "fresh_starts", "joint_with_trig_batch", "moment_match_batch", "optimise_policy",
           "policy_from_dict", "policy_from_params", "propagate", "rollout_prediction", "screen_policies"]
