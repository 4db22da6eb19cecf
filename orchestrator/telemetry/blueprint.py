"""The layout of an experiment's Rerun recording (entity paths, timelines) and its default blueprint.

Where it sits: this is the one place that names what each process logs, like ``schemas/keys.py`` for
the bus. The sim worker (``orchestrator.telemetry.trial``), the learner (``orchestrator.telemetry.learner``) and
the orchestrator (``orchestrator.telemetry.lab``) build their entity paths with these helpers; the
orchestrator sends :func:`default_blueprint` when an experiment is submitted.

Timelines: ``trial`` (sequence: the trial index) and ``sim_time`` (duration: simulated seconds since
the trial's start). Per-step data carry both; per-trial data (costs, diagnostics, BO slices) carry
``trial``. Series plotted against ``sim_time`` get one entity per trial (``.../trial_0003...``) so
that the trials of an experiment lie over each other instead of joining into one line, each in the
trial's colour (:func:`trial_color`). What is per trial is also logged static (bar charts, documents),
so the default blueprint reads on ``sim_time`` alone.

==================================  ==========  ===============================================
entity                              from        what
==================================  ==========  ===============================================
``world/robot/<geom>``              sim worker  MuJoCo geoms: shape (static) and pose per step
``world/label``                     sim worker  the newest trial's number above the robot (static)
``frame``                           sim worker  a robot without geometry (a Gymnasium environment's ``rgb_array``
                                                frames): a JPEG picture every ``frame_every_s`` of sim time
``state/<dim>/trial_<n>_actual``    sim worker  observed state per step
``action/<name>/trial_<n>``         sim worker  applied action per step
``step_cost/trial_<n>``             sim worker  cost per step
``state/<dim>/trial_<n>_<series>``  learner     ``mean``, ``upper``, ``lower``: predicted mean, ±2σ
``learner/diagnostics/<key>``       learner     GP fit diagnostics per learn iteration
``learner/diagnostics_table``       learner     the latest iterations' diagnostics (static markdown)
``plan/<dim>/<part>``               sim worker  GP-MPC: a plot per state and control step (2-D, scene x = trial
                                                time in s): ``mean``, ``upper``, ``lower`` (the plan ±2σ),
                                                ``measured``, ``limit`` (the wall), ``now``, ``axes``, ``ticks``
                                                (:mod:`orchestrator.telemetry.plans`)
``step_ms/<scalar>/trial_<n>``      sim worker  GP-MPC: ``latency_ms``, ``compute_ms``, ``plan_ms`` per control step
``step_ms/period``                  sim worker  GP-MPC: the control period (ms), the line those should stay under
``bo/slice/p<i>/...``               learner     BO posterior ±2σ and acquisition along parameter i
``map/archive/...``                 learner     map_elites: the archive as a heat map over the descriptor box
                                                (``image``, ``axes``, ``ticks``, ``legend``;
                                                :mod:`orchestrator.telemetry.damage`)
``map/coverage|qd_score/...``       learner     map_elites: coverage, QD-score against evaluations (2-D plots)
``ite/prior|posterior/...``         learner     ite: the map and the posterior mean as heat maps, ``tried``
                                                (the niches in trial order), ``chosen`` (the chosen gait)
``ite/trials/...``                  learner     ite: predicted (±2σ) and real performance per trial, the stop
``ite/gait``                        learner     ite: the chosen niche and its gait parameters (markdown)
``trials/cost|success|best_so_far`` orchestr.   per trial, on ``trial``
``trials/bars/<series>``            orchestr.   static bar charts: real_cost, successful, predicted, best_so_far
``lab/...``                         orchestr.   experiments running, workers busy and idle; ``lab/status`` text
``events``                          orchestr.   progress messages (on ``trial`` and at ``sim_time`` 0)
==================================  ==========  ===============================================
"""

from __future__ import annotations

from typing import Literal

import rerun.blueprint as rrb
import rerun.blueprint.encodings as rrbe

from robots.cards import card_for, default_card, robot_names
from schemas.algorithms import BOConfig
from schemas.gpmpc import GPMPCConfig, MetaGPMPCConfig
from schemas.qd import IteConfig, MapElitesConfig
from schemas.robots import DisplayHints
from schemas.specs import ExperimentSpec

TRIAL = "trial"
SIM_TIME = "sim_time"

WORLD = "world"
ROBOT = "world/robot"
TRIALS = "trials"
LAB = "lab"
EVENTS = "events"
DIAGNOSTICS = "learner/diagnostics"
DIAGNOSTICS_TABLE = "learner/diagnostics_table"
LAB_STATUS = "lab/status"
LABEL = "world/label"
FRAME = "frame"
BO_SLICES = "bo/slice"
PLAN = "plan"
LATENTS = "learner/latents"
MAP_ARCHIVE = "map/archive"
MAP_COVERAGE = "map/coverage"
MAP_QD = "map/qd_score"
ITE_PRIOR = "ite/prior"
ITE_POSTERIOR = "ite/posterior"
ITE_TRIALS = "ite/trials"
ITE_GAIT = "ite/gait"

PlayState = Literal["paused", "playing", "following"]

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


#: The step scalars drawn per control step (ms), when the planner reports them: measurement to control,
#: all planning compute of the step (feedback and preparation), and the plan call itself.
STEP_MS = ("latency_ms", "compute_ms", "plan_ms")
STEP_MS_ROOT = "step_ms"
PERIOD_PATH = f"{STEP_MS_ROOT}/period"


def step_ms_path(scalar: str, trial: int) -> str:
    """``step_ms/<scalar>/trial_<n>``: one of :data:`STEP_MS` per control step of trial ``trial``."""
    return f"{STEP_MS_ROOT}/{part(scalar)}/{trial_label(trial)}"


def plan_time_path(trial: int) -> str:
    """The planning time per control step of trial ``trial`` (``step_ms/plan_ms/trial_<n>``)."""
    return step_ms_path("plan_ms", trial)


#: Height of a plan plot's area over its width (scene units: the width is the trial's duration in seconds).
PLOT_ASPECT = 0.5
#: Scene margins around a plan plot's area, as fractions of its width (left for the y ticks, below for x's).
PLOT_MARGINS = {"left": 0.13, "right": 0.03, "top": 0.07, "bottom": 0.1}


def plot_bounds(duration: float) -> rrb.VisualBounds2D:
    """The 2-D bounds that frame a plan plot of a ``duration``-second trial, margins and labels included."""
    w, m = float(duration), PLOT_MARGINS
    return rrb.VisualBounds2D(x_range=(-m["left"] * w, (1 + m["right"]) * w),
                              y_range=(-m["top"] * w, PLOT_ASPECT * w + m["bottom"] * w))


def state_units(robot: str) -> dict[str, str]:
    """The units of a robot's state dimensions that its card implies: ``rad`` for an angle, ``rad/s`` for
    its ``<angle>_dot``; the others are absent (the cards do not say)."""
    if robot not in robot_names():
        return {}
    out: dict[str, str] = {}
    for s in default_card(robot).states:
        if s.angle:
            out[s.name] = "rad"
            out[f"{s.name}_dot"] = "rad/s"
    return out


def bars_path(series: str) -> str:
    """``trials/bars/<series>``: a static bar chart over trial indices (``real_cost``, ``successful``,
    ``predicted``, ``best_so_far``), replaced whenever a trial ends, so it reads the same on every timeline."""
    return f"{TRIALS}/bars/{series}"


# ----------------------------------------------------------------------------------------- colours

#: One colour per trial, cycling after 12 (Tableau 10 without its grey, then navy, olive and black): the
#: trial's real line in full colour, its predicted mean lighter and its ±2σ band lighter still.
PALETTE: tuple[tuple[int, int, int], ...] = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (188, 189, 34), (23, 190, 207), (0, 0, 128), (128, 128, 0), (0, 0, 0))
#: How far each series of a trial is blended towards white.
SHADES = {ACTUAL: 0.0, MEAN: 0.35, UPPER: 0.6, LOWER: 0.6}
#: Line widths (ui points) of the series of a trial.
WIDTHS = {ACTUAL: 2.5, MEAN: 1.5, UPPER: 1.0, LOWER: 1.0}


def trial_color(trial: int, series: str = ACTUAL) -> tuple[int, int, int]:
    """The colour of ``series`` (ACTUAL, MEAN, UPPER, LOWER) of trial ``trial``."""
    base, w = PALETTE[trial % len(PALETTE)], SHADES.get(series, 0.0)
    r, g, b = (round(c + (255 - c) * w) for c in base)
    return r, g, b


# ----------------------------------------------------------------------------------------- layout


#: More trials than this and the per-step legends are hidden (each trial is a line).
MAX_LEGEND_TRIALS = 15


def display_for(robot: str) -> DisplayHints:
    """How robot ``robot`` is shown: its card's display hints (plotted states, y ranges, camera), or the defaults."""
    return default_card(robot).display if robot in robot_names() else DisplayHints()


def _legend(visible: bool, corner: str = "RightTop") -> rrb.PlotLegend:
    return rrb.PlotLegend(corner=corner, visible=visible)  # type: ignore[arg-type]


def _steps_tab(spec: ExperimentSpec) -> rrb.Container:
    """Per step, on ``sim_time``: the robot, cost and action per step, actual vs predicted states."""
    info = card_for(spec.robot)
    show = info.display
    names = [n for n in info.state_names if not show.plotted or n in show.plotted][:MAX_STATE_PLOTS]
    few = spec.budget.max_trials <= MAX_LEGEND_TRIALS
    x, y, z = show.target
    ex, ey, ez = show.eye
    eye = rrb.EyeControls3D(kind="Orbital", position=(x + ex, y + ey, z + ez), look_target=show.target,
                            eye_up=(0.0, 0.0, 1.0),
                            tracking_entity=f"/{ROBOT}/{part(show.track)}" if show.track else None)
    robot: rrb.View = rrb.Spatial3DView(origin=f"/{WORLD}", name="robot: the newest trial (label above it)",
                                        eye_controls=eye, line_grid=rrb.LineGrid3D(visible=True, spacing=0.5))
    if show.frames:  # a Gymnasium environment without MuJoCo geometry: its own pictures
        robot = rrb.Spatial2DView(origin=f"/{FRAME}", name="robot: the environment's frames (the newest trial)")
    column = rrb.Vertical(
        rrb.TimeSeriesView(origin="/step_cost", name="cost per step (one colour per trial)",
                           plot_legend=_legend(few, "LeftBottom")),
        rrb.TimeSeriesView(origin="/action", name="action per step", plot_legend=_legend(False)),
        row_shares=[1, 1])
    states = [rrb.TimeSeriesView(
        origin=f"/state/{part(n)}", name=f"{n}: real (bold) vs predicted mean ±2σ (light)", plot_legend=_legend(False),
        axis_y=rrb.ScalarAxis(range=show.ranges[n]) if n in show.ranges else None) for n in names]
    return rrb.Vertical(rrb.Horizontal(robot, column, column_shares=[3, 2]), rrb.Horizontal(*states),
                        row_shares=[3, 2], name="per step (sim_time)")


def _trials_tab(spec: ExperimentSpec) -> rrb.Container:
    """Per trial, as static bar charts (the same on every timeline), the learner's diagnostics, the lab, events."""
    bars = rrb.BarChartView(origin=f"/{TRIALS}/bars", contents=[bars_path("real_cost"), bars_path("successful"),
                                                                 bars_path("predicted")],
                            name="cost per trial: real (blue; green: success) and predicted (grey)",
                            plot_legend=_legend(True))
    best = rrb.BarChartView(origin=bars_path("best_so_far"), name="best cost so far, per trial",
                            plot_legend=_legend(False))
    texts = rrb.Horizontal(
        rrb.TextDocumentView(origin=f"/{DIAGNOSTICS_TABLE}", name="learner diagnostics (latest iterations)"),
        rrb.Vertical(rrb.TextDocumentView(origin=f"/{LAB_STATUS}", name="lab"),
                     rrb.TextLogView(origin=f"/{EVENTS}", name="events", columns=_EVENT_COLUMNS),
                     row_shares=[1, 4]),
        column_shares=[1, 1])
    return rrb.Vertical(rrb.Horizontal(bars, best, column_shares=[3, 2]), texts, row_shares=[2, 3],
                        name="per trial")


_EVENT_COLUMNS = rrb.TextLogColumns(
    timeline_columns=[rrbe.TimelineColumn(TRIAL, visible=True),
                      rrbe.TimelineColumn(SIM_TIME, visible=False),
                      rrbe.TimelineColumn("log_time", visible=True)],
    text_log_columns=[rrbe.TextLogColumn("LogLevel", visible=True),
                      rrbe.TextLogColumn("Body", visible=True),
                      rrbe.TextLogColumn("EntityPath", visible=False)])


def _method_tab(spec: ExperimentSpec) -> rrb.Container | None:
    """The method's own views: BO's posterior slices, GP-MPC's plans, meta-RL's latent embeddings and plans,
    damage recovery's behaviour map (map_elites) and adaptation (ite)."""
    alg = spec.algorithm
    if isinstance(alg, BOConfig):
        slices = [rrb.Spatial2DView(origin=f"/{slice_path(i)}", name=f"p{i}: posterior cost ±2σ, acquisition")
                  for i in range(len(alg.bounds))]
        return rrb.Grid(*slices, name="BO posterior slices")
    if isinstance(alg, MapElitesConfig | IteConfig):
        return _damage_tab(spec, alg)
    views: list[rrb.View] = []
    if isinstance(alg, MetaGPMPCConfig):
        views.append(rrb.Spatial2DView(origin=f"/{LATENTS}", name="latent embeddings q(h_p) ±2σ (green: solved)"))
    if isinstance(alg, GPMPCConfig | MetaGPMPCConfig):
        return _plans_tab(spec, views, "GP-MPC plans" if isinstance(alg, GPMPCConfig) else "meta-RL: latents and plans")
    return None


def _descriptor_names(spec: ExperimentSpec) -> tuple[str, str]:
    """The names of the two descriptor axes a heat map shows (``-`` for a missing second one)."""
    desc = card_for(spec.robot).descriptor
    names = list(desc.names) if desc is not None else ["descriptor 0", "descriptor 1"]
    return names[0], names[1] if len(names) > 1 else "-"


def _damage_tab(spec: ExperimentSpec, alg: MapElitesConfig | IteConfig) -> rrb.Container:
    """Damage recovery's tab: map_elites' archive and progress; ite's prior, posterior and trials."""
    x, y = _descriptor_names(spec)
    axes = f"x: {x}, y: {y}"
    if isinstance(alg, MapElitesConfig):
        archive = rrb.Spatial2DView(origin=f"/{MAP_ARCHIVE}",
                                    name=f"behaviour map: performance per niche ({axes}; grey: empty)")
        curves = rrb.Vertical(rrb.Spatial2DView(origin=f"/{MAP_COVERAGE}", name="coverage against evaluations"),
                              rrb.Spatial2DView(origin=f"/{MAP_QD}", name="QD-score against evaluations"))
        return rrb.Horizontal(archive, curves, column_shares=[3, 2], name="MAP-Elites map")
    prior = rrb.Spatial2DView(origin=f"/{ITE_PRIOR}", name=f"prior: the map ({axes}); niches tried in order")
    post = rrb.Spatial2DView(origin=f"/{ITE_POSTERIOR}", name="posterior mean; tried (white, in order), chosen (red)")
    trials = rrb.Spatial2DView(origin=f"/{ITE_TRIALS}", name="predicted (blue, ±2σ) vs real (black) per trial")
    gait = rrb.TextDocumentView(origin=f"/{ITE_GAIT}", name="the chosen gait")
    return rrb.Vertical(rrb.Horizontal(prior, post), rrb.Horizontal(trials, gait, column_shares=[3, 1]),
                        row_shares=[3, 2], name="ITE adaptation")


def _plans_tab(spec: ExperimentSpec, first: list[rrb.View], name: str) -> rrb.Container:
    """GP-MPC's tab: per state a plot against trial time of the plan made at the cursor's step (mean ±2σ)
    beside the state measured so far and the wall; below, the time per control step (ms)."""
    card = card_for(spec.robot)
    names = card.state_names[:MAX_STATE_PLOTS]
    walled = {w.state for w in card.walls} if spec.task.wall_x is not None else set()
    bounds = plot_bounds(spec.task.duration_s)
    plots = [rrb.Spatial2DView(
        origin=f"/{PLAN}/{part(n)}", visual_bounds=bounds,
        name=f"{n} vs t (s): measured (black), the plan made at the cursor's step, mean ±2σ (blue)"
             + (", the wall (red)" if n in walled else ""))
        for n in names]
    timing = rrb.TimeSeriesView(
        origin=f"/{STEP_MS_ROOT}", plot_legend=_legend(False),
        name="ms per control step: latency (red), compute (orange), plan (blue); the control period (grey)")
    grid = rrb.Grid(*first, *plots, grid_columns=2)
    return rrb.Vertical(grid, timing, row_shares=[3, 1], name=name)


def layout_tabs(spec: ExperimentSpec) -> list[rrb.Container]:
    """The tabs of :func:`default_blueprint`, in order."""
    tabs = [_steps_tab(spec), _trials_tab(spec)]
    method = _method_tab(spec)
    return tabs + ([method] if method is not None else [])


def default_blueprint(spec: ExperimentSpec, *, active_tab: int = 0,
                      play_state: PlayState | None = None) -> rrb.Blueprint:
    """The default layout for one experiment: tabs that each read on the ``sim_time`` timeline it opens on.

    * **per step**: the robot's 3-D view (following the robot; the newest trial's pose, labelled), cost and
      action per step, and a plot per state dimension with each trial's real trajectory (bold) and its
      predicted mean and ±2σ band (the same colour, lighter), y ranges set per robot;
    * **per trial**: static bar charts of each trial's real cost (green when it succeeded) beside the cost
      the learner predicted for it, the best cost so far, the learner's diagnostics as a table, the lab's
      workers and the progress events;
    * the method's own tab where it has one: BO's posterior slices; GP-MPC's plots of the plan made at the
      cursor's step against trial time (axes drawn, mean ±2σ) beside the measured state and the wall, and
      the latency, compute and planning time per control step; meta-RL's latent embeddings and plans;
      map_elites' behaviour map as a heat map (axes named by the card's descriptor, empty niches grey) beside
      coverage and QD-score against evaluations; ite's prior and posterior mean heat maps with the niches
      tried in order and the chosen gait, and predicted against real performance per trial.

    Rerun 0.41 views follow the one global timeline, so nothing here needs the ``trial`` timeline: data per
    trial are static bar charts and documents (the series on ``trial`` are logged too, for a person who
    switches to it).

    Args:
        spec: The submitted spec (robot, algorithm).
        active_tab: The tab that opens first.
        play_state: ``"paused"``, ``"playing"`` or ``"following"`` for the time panel (the viewer's default
            when ``None``).

    Returns:
        The blueprint (time panel on ``sim_time``, side panels collapsed).
    """
    tabs = layout_tabs(spec)
    if not 0 <= active_tab < len(tabs):
        raise ValueError(f"active_tab {active_tab}: this layout has {len(tabs)} tabs")
    return rrb.Blueprint(rrb.Tabs(*tabs, active_tab=active_tab),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(timeline=SIM_TIME, state="collapsed", play_state=play_state),
                         collapse_panels=False)


def tab_blueprints(spec: ExperimentSpec, *, play_state: PlayState | None = None) -> list[tuple[str, rrb.Blueprint]]:
    """``(short name, blueprint)`` with each tab of :func:`default_blueprint` open in turn (for screenshots)."""
    names = ["steps", "trials", spec.algorithm.kind]
    return [(names[i], default_blueprint(spec, active_tab=i, play_state=play_state))
            for i in range(len(layout_tabs(spec)))]
