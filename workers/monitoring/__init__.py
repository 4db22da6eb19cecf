"""Monitoring on the worker side: what reads a simulator or a recorded trial file and hands it to telemetry.

The telemetry layer (sinks, recording layout, blueprint, the lab view, learner logging, the trial
stream, shapes) is :mod:`orchestrator.telemetry`, which needs no MuJoCo or torch; this package holds
what does need MuJoCo or MCAP parsing, and the success test the report and the benchmarks score trials with:

* :mod:`~workers.monitoring.sim`: the trial stream bound to a MuJoCo robot (fed by the rollout or a replay),
  the robot's visible geoms and their poses read as arrays;
* :mod:`~workers.monitoring.replay`: ``gplab replay`` (``python -m workers.monitoring.replay``);
* :mod:`~workers.monitoring.report`: ``gplab report`` (``python -m workers.monitoring.report``);
* :mod:`~workers.monitoring.report_trials`: the report's per-trial success by both criteria and GP-MPC's time
  per control step;
* :mod:`~workers.monitoring.report_damage`: the report's damage-recovery figures: MAP-Elites' final map as a heat
  map and its progress over learn jobs, ITE's predicted vs real performance per trial and the tried niches;
* :mod:`~workers.monitoring.success`: a task's success test per step from the robot's card, the lab's window
  rule (the last steps, as ``TrialResult.success``) and the paper's (any consecutive steps), success rates
  per trial and by trial ``k`` over seeds;
* :mod:`~workers.monitoring.curves`: learning curves over seeds from per-seed trial records, as the GP-MPC
  benchmark reports them (both rules, seeds that chose the settings apart from the held-out ones, the held-out
  NLPD per trial, step-scalar percentiles).
"""
