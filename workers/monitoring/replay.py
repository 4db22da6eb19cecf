"""``gplab replay TRIAL.mcap``: log a recorded trial to Rerun again, with the live path's code.

Where it sits: after the loop. ``gplab replay`` execs ``python -m workers.monitoring.replay``. The
trial's MCAP file (:mod:`workers.recording`) gives the robot and task configs, the states,
actions and costs; the robot is rebuilt from the configs, put in each recorded state
(``Robot.set_state``, forward kinematics) and fed to the same
:class:`~workers.monitoring.sim.TrialStream` a sim worker uses, so geometry, entity paths and
timelines match the live recording. The recording id is the trial's experiment id: opened with the
experiment's other ``.rrd`` files, or sent to the same viewer, the replay merges into it. A GP-MPC
trial's step scalars (``latency_ms``, ``compute_ms``, ``plan_ms``) and its wall come back too: its tab
shows the measured state beside the wall and the time per step, but no planned tubes (the trial file
keeps the scalars of each step, not its plan). Sim time drives the timelines (the records' ``t``, the files'
publish times); the file's wall-clock start and its robot card (with a model file's hash) are reported, and a
card that differs from the one the robot's config gives today is warned about (the robot changed since).

    gplab replay data/experiments/ID/trials/00003.mcap [--out trial-3.rrd] [--rerun-url URL]

Without ``--out`` or ``--rerun-url`` the recording goes next to the MCAP file (``00003.rrd``).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from orchestrator.client.shell import ExitCode, Settings
from orchestrator.telemetry.monitor import Monitor
from robots.cards import card_for
from robots.registry import make_robot
from schemas.gpmpc import GPMPCPolicySpec
from workers.monitoring.sim import TrialStream
from workers.recording import RecordedTrial, read_trial_mcap
from workers.sim.policies import StepInfo
from workers.sim.service import constraint_lines

log = logging.getLogger("gplab.replay")


def replay_trial(source: bytes | str | os.PathLike[str], monitor: Monitor, *, pose_every: int = 1) -> RecordedTrial:
    """Log one recorded trial through ``monitor``.

    Args:
        source: The MCAP file's bytes or path.
        monitor: Where the recording goes (its file and/or live sink).
        pose_every: Geometry decimation, as in the live path.

    Returns:
        The trial's data as read from the file.

    Raises:
        ValueError: if the file has no (valid) ``gplab`` metadata, so the robot cannot be rebuilt.
    """
    recorded = read_trial_mcap(source)
    info, data = recorded.info, recorded.trajectory
    if info is None:
        raise ValueError("the MCAP file has no valid gplab metadata record (robot, task); cannot replay it")
    if recorded.card is not None and recorded.card != card_for(info.robot):
        log.warning("%s trial %d: the recorded robot card differs from the one %s's config gives now (the robot "
                    "changed since the trial ran); replaying with today's", info.experiment_id, info.trial_index,
                    info.robot.name)
    robot = make_robot(info.robot, info.task)
    stream = TrialStream(monitor, info.experiment_id, info.trial_index, pose_every=pose_every)
    if isinstance(info.trial.policy, GPMPCPolicySpec):
        stream.set_limits(constraint_lines(info.trial.policy, info.state_names))
    steps = len(data.times)
    for k in range(steps):
        robot.set_state(data.states[k])
        if k == 0:
            stream.bind(robot)
            stream.set_duration(robot)
        if k < len(data.actions):
            stream.action(float(data.times[k]), data.actions[k])
        if 1 <= k <= len(data.costs):  # a summary file (record: summary) has sampled states, no costs
            stream.cost(float(data.times[k]), float(data.costs[k - 1]))
        stream.state(k, float(data.times[k]), data.states[k], robot.data)
        if data.step_info is not None and k < len(data.step_info):
            stream.on_info(k, StepInfo(dict(data.step_info[k])))
    stream.finish()
    return recorded


def recorded_line(recorded: RecordedTrial) -> str:
    """One line on when and on which robot a trial ran, as its file recorded it."""
    start = recorded.wall_start_ns
    when = (time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(start / 1e9)) if start is not None
            else "an unknown time (a file from before wall-clock log times)")
    card = recorded.card
    robot = (f"{card.name} (states {', '.join(card.state_names)}; actions {', '.join(card.action_names)})"
             if card is not None else "a robot whose card the file does not hold")
    sha = f", model sha256 {recorded.model_sha256}" if recorded.model_sha256 else ""
    return f"ran {when} on {robot}{sha}"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="gplab replay", description="log a recorded trial (MCAP) to Rerun")
    ap.add_argument("mcap", type=Path, help="a trial file, e.g. data/experiments/ID/trials/00003.mcap")
    ap.add_argument("--out", type=Path, default=None, help="write the recording to this .rrd file")
    Settings.add_flags(ap, "rerun_url", help={"rerun_url": "stream it to this Rerun gRPC server (default "
                                              "$GPLAB_RERUN_URL)"})
    ap.add_argument("--pose-every", type=int, default=1, help="log the geometry every n-th step")
    Settings.add_flags(ap, "log_level", log_level="WARNING")
    args = ap.parse_args(argv)
    settings = Settings.from_args(args)
    settings.configure_logging()
    try:
        url = settings.live_url()
    except ValueError as e:
        print(f"gplab replay: {e}", file=sys.stderr)
        return ExitCode.REFUSED
    if not args.mcap.is_file():
        print(f"gplab replay: no such file {args.mcap}", file=sys.stderr)
        return ExitCode.REFUSED
    out: Path | None = args.out
    if out is None and url is None:
        out = args.mcap.with_suffix(".rrd")
    monitor = Monitor("replay", url=url, file_for=lambda _exp: out)
    try:
        data = replay_trial(args.mcap, monitor, pose_every=args.pose_every)
    except ValueError as e:
        print(f"gplab replay: {e}", file=sys.stderr)
        return ExitCode.REFUSED
    finally:
        monitor.close(timeout=60.0, live_timeout=5.0)
    assert data.info is not None
    where = ", ".join(([str(out)] if out else []) + ([url] if url else []))
    print(f"replayed {data.info.experiment_id} trial {data.info.trial_index} ({len(data.trajectory.times)} steps) "
          f"to {where}")
    print(recorded_line(data))
    return ExitCode.OK


if __name__ == "__main__":
    sys.exit(main())
