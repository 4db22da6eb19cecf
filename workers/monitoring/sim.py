"""One trial's per-step stream to Rerun, bound to a MuJoCo robot (step 4 of the loop).

Where it sits: the sim worker (:mod:`workers.sim.service`) makes a :class:`TrialStream` per rollout
job and passes :meth:`~orchestrator.telemetry.trial.TrialStream.on_step` to
:func:`workers.sim.rollout.run_rollout`; ``gplab replay`` (:mod:`workers.monitoring.replay`) feeds the
same class from a recorded MCAP file. What is buffered and logged is the telemetry layer's
(:class:`orchestrator.telemetry.trial.TrialStream`); this class adds the one step that needs MuJoCo:
reading the robot's geoms into shapes, its static poses and the moving geoms' poses of each ``MjData``
(:class:`~workers.monitoring.geometry.GeomScene`).
"""

from __future__ import annotations

from orchestrator.telemetry import trial
from robots.base import Robot
from workers.monitoring.geometry import GeomScene


class TrialStream(trial.TrialStream):
    """A trial stream that binds itself to the MuJoCo robot of the first step it sees.

    Args:
        monitor: The process's sinks.
        experiment_id: The recording.
        trial_index: The ``trial`` timeline value of every row.
        pose_every: Log the geometry every this many steps.
        flush_s: Longest wall time a step waits before it is handed over.
    """

    def bind(self, robot: Robot) -> None:
        """Take the geometry and the names from a robot and log the statics."""
        scene = GeomScene(robot.model)
        statics = {scene.geoms_by_index[g].path: pose for g, pose in scene.static_poses(robot.data).items()}
        self.bind_scene(scene.shapes, statics, robot.state_names, robot.action_names,
                        str(getattr(robot, "name", "")), scene.poses)
