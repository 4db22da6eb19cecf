"""The layout of an experiment's Rerun recording (entity paths, timelines) and its default blueprint.

Where it sits: this is the one place that names what each process logs, like ``schemas/keys.py`` for
the bus. The sim worker (``workers.monitoring.sim``), the learner (``workers.monitoring.learner``) and
the orchestrator (``orchestrator.server.telemetry``) build their entity paths with these helpers; the
orchestrator sends :func:`default_blueprint` when an experiment is submitted.

Timelines: ``trial`` (sequence: the trial index) and ``sim_time`` (duration: simulated seconds since
the trial's start). Per-step data carry both; per-trial data (costs, diagnostics, BO slices) carry
``trial``. Series plotted against ``sim_time`` get one entity per trial (``.../trial_0003...``) so
that the trials of an experiment lie over each other instead of joining into one line, and the
entity's name says what the line is (the viewer's default series name).

==================================  ==========  ===============================================
entity                              from        what
==================================  ==========  ===============================================
``world/robot/<geom>``              sim worker  MuJoCo geoms: shape (static) and pose per step
``state/<dim>/trial_<n>_actual``    sim worker  observed state per step
``action/<name>/trial_<n>``         sim worker  applied action per step
``step_cost/trial_<n>``             sim worker  cost per step
``state/<dim>/trial_<n>_<series>``  learner     ``mean``, ``upper``, ``lower``: predicted mean, ±2σ
``learner/diagnostics/<key>``       learner     GP fit diagnostics per learn iteration
``plan/<dim>/mean|upper|lower|limit`` sim worker GP-MPC: the tube planned at each step (2-D strips over the
                                                horizon, time scaled to [0, 2]) and the constraint line
``plan_ms/trial_<n>``               sim worker  GP-MPC: planning time of each control step (ms)
``bo/slice/p<i>/...``               learner     BO posterior ±2σ and acquisition along parameter i
``trials/cost|success|best_so_far`` orchestr.   per trial; ``trials/cost_bars`` a static bar chart
``lab/...``                         orchestr.   experiments running, workers busy and idle
``events``                          orchestr.   progress messages
==================================  ==========  ===============================================
"""

from __future__ import annotations

import rerun.blueprint as rrb

from schemas.gpmpc import GPMPCConfig, MetaGPMPCConfig
from schemas.robots import robot_info
from schemas.specs import BOConfig, ExperimentSpec

TRIAL = "trial"
SIM_TIME = "sim_time"

WORLD = "world"
ROBOT = "world/robot"
TRIALS = "trials"
LAB = "lab"
EVENTS = "events"
DIAGNOSTICS = "learner/diagnostics"
BO_SLICES = "bo/slice"
PLAN = "plan"
LATENTS = "learner/latents"

#: Robots with at most this many state dimensions get one plot per dimension; larger ones one plot.
MAX_STATE_PLOTS = 6
#: Series of a state dimension in one trial.
ACTUAL, MEAN, UPPER, LOWER = "actual", "mean", "upper", "lower"


def trial_label(index: int) -> str:
    """``trial_0003``: the per-trial entity name."""
    return f"trial_{index:04d}"


def part(name: str) -> str:
    """One entity path part from a free name (geom, state, action, diagnostic key)."""
    return "".join(c if c.isalnum() or c in "_-" else "_" for c in name) or "_"


def state_path(dim: str, trial: int, series: str) -> str:
    """``state/<dim>/trial_<n>_<series>`` with ``series`` one of ACTUAL, MEAN, UPPER, LOWER."""
    return f"state/{part(dim)}/{trial_label(trial)}_{series}"


def action_path(name: str, trial: int) -> str:
    return f"action/{part(name)}/{trial_label(trial)}"


def step_cost_path(trial: int) -> str:
    return f"step_cost/{trial_label(trial)}"


def geom_path(name: str) -> str:
    return f"{ROBOT}/{part(name)}"


def slice_path(param: int) -> str:
    return f"{BO_SLICES}/p{param}"


def plan_path(dim: str, series: str) -> str:
    """``plan/<dim>/<series>``: GP-MPC's planned tube of one state dimension (``mean``, ``upper``,
    ``lower``) or its constraint line (``limit``), replaced at every control step."""
    return f"{PLAN}/{part(dim)}/{series}"


def plan_time_path(trial: int) -> str:
    return f"plan_ms/{trial_label(trial)}"


def default_blueprint(spec: ExperimentSpec) -> rrb.Blueprint:
    """The default layout for one experiment.

    Rows: the robot's 3-D view beside cost and action per step; one plot per state dimension with
    the actual trajectories and the learner's predicted mean and ±2σ band; cost per trial (a bar
    chart and series on the ``trial`` timeline), the lab's workers and the progress log; for BO the
    posterior slices through the incumbent, the GP diagnostics and the best cost so far.

    Args:
        spec: The submitted spec (robot, algorithm).

    Returns:
        The blueprint (time panel on ``sim_time``).
    """
    names = robot_info(spec.robot.name).state_names
    robot_row = rrb.Horizontal(
        rrb.Spatial3DView(origin=f"/{WORLD}", name="robot"),
        rrb.Vertical(rrb.TimeSeriesView(origin="/step_cost", name="cost per step"),
                     rrb.TimeSeriesView(origin="/action", name="action")),
        column_shares=[2, 1])
    if len(names) <= MAX_STATE_PLOTS:
        state_views = [rrb.TimeSeriesView(origin=f"/state/{part(n)}", name=f"{n}: actual vs predicted ±2σ")
                       for n in names]
    else:
        state_views = [rrb.TimeSeriesView(origin="/state", name="states: actual vs predicted ±2σ")]
    state_row = rrb.Horizontal(*state_views)
    trials_row = rrb.Horizontal(
        rrb.BarChartView(origin=f"/{TRIALS}/cost_bars", name="cost per trial"),
        rrb.TimeSeriesView(origin=f"/{TRIALS}", contents=[f"/{TRIALS}/cost", f"/{TRIALS}/success"],
                           name="cost and success per trial (trial timeline)"),
        rrb.TimeSeriesView(origin=f"/{LAB}", name="lab: experiments, workers busy / idle"),
        rrb.TextLogView(origin=f"/{EVENTS}", name="events"))
    rows: list[rrb.Container] = [robot_row, state_row, trials_row]
    if isinstance(spec.algorithm, MetaGPMPCConfig):
        rows.append(rrb.Horizontal(
            rrb.Spatial2DView(origin=f"/{LATENTS}", name="latent embeddings q(h_p) ±2σ (green: solved)")))
    if isinstance(spec.algorithm, GPMPCConfig | MetaGPMPCConfig):
        plans = [rrb.Spatial2DView(origin=f"/{PLAN}/{part(n)}", name=f"{n}: planned mean ±2σ over the horizon")
                 for n in names[:MAX_STATE_PLOTS]]
        rows.append(rrb.Horizontal(*plans, rrb.TimeSeriesView(origin="/plan_ms", name="planning time per step (ms)")))
    if isinstance(spec.algorithm, BOConfig):
        slices = [rrb.Spatial2DView(origin=f"/{slice_path(i)}", name=f"p{i}: posterior cost ±2σ, acquisition")
                  for i in range(len(spec.algorithm.bounds))]
        rows.append(rrb.Horizontal(
            *slices,
            rrb.TimeSeriesView(origin=f"/{TRIALS}/best_so_far", name="best so far vs evaluations"),
            rrb.TimeSeriesView(origin=f"/{DIAGNOSTICS}", name="GP fit (trial timeline)")))
    else:
        rows.append(rrb.Horizontal(
            rrb.TimeSeriesView(origin=f"/{TRIALS}/best_so_far", name="best so far vs evaluations"),
            rrb.TimeSeriesView(origin=f"/{DIAGNOSTICS}", name="learner diagnostics (trial timeline)")))
    return rrb.Blueprint(rrb.Vertical(*rows, row_shares=[3, 2, 2, 2, 2, 2][: len(rows)]),
                         rrb.TimePanel(timeline=SIM_TIME), collapse_panels=False)
