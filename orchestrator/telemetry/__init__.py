"""The telemetry layer of gplab: everything that writes an experiment's Rerun recording from plain data.

Imported by the daemon (the lab view), the workers and learners (their sinks, entity paths and shapes)
and the CLI (where the ``.rrd`` files are); it imports neither :mod:`orchestrator.client` nor
:mod:`orchestrator.server`, nor MuJoCo or torch (what reads a simulator lives in :mod:`workers.monitoring`
and hands arrays here).

* :mod:`~orchestrator.telemetry.monitor`: the Rerun sinks of a process (``.rrd`` files, live stream);
* :mod:`~orchestrator.telemetry.blueprint`: the recording layout (entity paths, timelines, default blueprint);
* :mod:`~orchestrator.telemetry.lab`: the lab view the daemon logs (costs per trial, lab status, events);
* :mod:`~orchestrator.telemetry.learner`: what a learner logs after each proposal (predictions, diagnostics);
* :mod:`~orchestrator.telemetry.trial`: one trial's per-step stream (states, actions, costs, poses, plans);
* :mod:`~orchestrator.telemetry.plans`: GP-MPC's plan plots (the plan against trial time, axes, the wall);
* :mod:`~orchestrator.telemetry.damage`: damage recovery's pictures from arrays (the behaviour map as a heat map,
  coverage and QD-score, ITE's prior, posterior, tried niches and trials);
* :mod:`~orchestrator.telemetry.shapes`: robot geometry as Rerun shapes, from arrays (no MuJoCo).
"""
