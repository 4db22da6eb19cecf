"""Monitoring of the lab in Rerun (worker side): MuJoCo geometry, trial streams, learner predictions.

* ``geometry``: MuJoCo geometry as Rerun shapes, for any MJCF;
* ``sim``: one trial's per-step stream (robot, states, actions, costs; step 4 of the loop);
* ``learner``: what the learner logs after each proposal (step 5);
* ``replay``: ``gplab replay TRIAL.mcap``, a recorded trial logged again with the live code;
* ``report``: ``gplab report ID``, PNG plots and a markdown summary of an experiment.

The orchestrator side (sinks, recording layout, blueprint, per-trial telemetry) is in
:mod:`orchestrator.client.monitor`, :mod:`orchestrator.client.blueprint` and :mod:`orchestrator.server.telemetry`; this
package holds what needs MuJoCo, torch or MCAP parsing, and the ``gplab replay`` / ``gplab report``
commands (``python -m workers.monitoring.replay`` / ``.report``).
"""
