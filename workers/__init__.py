"""The workers: the processes that run trials and learn from them, and what they share.

Subpackages: ``sim`` (the sim worker, step 4 of the loop), ``learner`` (the learner service and its
strategies, step 5), ``algorithms`` (the pure numerics) and ``monitoring`` (Rerun logging, ``gplab replay`` /
``gplab report``). Modules both services use:

* ``shell``: the one service shell (options, logging, sinks, client, lease loop, signals: ``run_service``);
* ``runtime``: the lease loop (lease, renew, complete, retry) over a client;
* ``cache``: the fetch-once cache of trial records, parsed trajectories and model artifacts;
* ``recording``: the one :class:`~workers.recording.Trajectory` and its MCAP trial file;
* ``model_artifacts``: a GP dynamics model or a MAP-Elites archive as safetensors bytes (the model artifacts);
* ``robot_models``: what the model-based methods know about each robot (start distribution, closed-form cost).
"""
