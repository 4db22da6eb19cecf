"""Monitoring of the lab in Rerun (worker side): MuJoCo geometry, trial streams, learner predictions.

The orchestrator side (sinks, recording layout, blueprint, per-trial telemetry) is in
:mod:`orchestrator.monitor`, :mod:`orchestrator.blueprint` and :mod:`orchestrator.telemetry`; this
package holds what needs MuJoCo, torch or MCAP parsing, and the ``gplab replay`` / ``gplab report``
commands (``python -m workers.monitoring.replay`` / ``.report``).
"""
