"""One trial's stream to Rerun bound to a MuJoCo robot: its geoms and poses read into arrays (step 4 of the loop).

Where it sits: the sim worker (:mod:`workers.sim.service`) makes a :class:`TrialStream` per rollout
job and passes :meth:`~orchestrator.telemetry.trial.TrialStream.on_step` to
:func:`workers.sim.rollout.run_rollout`; ``gplab replay`` (:mod:`workers.monitoring.replay`) feeds the
same class from a recorded MCAP file. What is buffered and logged is the telemetry layer's
(:class:`orchestrator.telemetry.trial.TrialStream`); this module is the MuJoCo side only. A
:class:`GeomScene` picks a model's visible geoms (groups 0-2, not transparent; height fields and SDFs
are not drawn), reads each one's kind, size, colour and mesh into a
:class:`~orchestrator.telemetry.shapes.GeomShape` once, and reads the geoms' world poses
(``data.geom_xpos``, ``data.geom_xmat``) from an ``MjData`` as arrays; drawing them as Rerun shapes and
pose columns is :class:`orchestrator.telemetry.shapes.ShapeScene`'s.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import rerun as rr
from rerun.chunk import Chunk

from orchestrator.telemetry import trial
from orchestrator.telemetry.blueprint import geom_path
from orchestrator.telemetry.shapes import GeomShape, ShapeKind, ShapeScene
from robots.base import Robot

#: MuJoCo's default renderer shows geom groups 0-2; higher groups are usually collision-only.
VISIBLE_GROUPS = 3
_G = mujoco.mjtGeom
#: The drawn geom types and their kind of shape.
DRAWN: dict[int, ShapeKind] = {int(_G.mjGEOM_PLANE): "plane", int(_G.mjGEOM_SPHERE): "sphere",
                               int(_G.mjGEOM_CAPSULE): "capsule", int(_G.mjGEOM_ELLIPSOID): "ellipsoid",
                               int(_G.mjGEOM_CYLINDER): "cylinder", int(_G.mjGEOM_BOX): "box",
                               int(_G.mjGEOM_MESH): "mesh"}


@dataclass(frozen=True)
class Geom:
    """One drawn geom.

    Attributes:
        index: Geom id in the model.
        path: Its entity path.
        type: ``mjtGeom`` value.
        static: Whether it is welded to the world (its pose never changes).
    """

    index: int
    path: str
    type: int
    static: bool


def _rgba(model: mujoco.MjModel, g: int) -> np.ndarray:
    mat = int(model.geom_matid[g])
    rgba = model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[g]
    out: np.ndarray = np.clip(np.round(np.asarray(rgba) * 255), 0, 255).astype(np.uint8)
    return out


def geom_shape(model: mujoco.MjModel, g: int, path: str, static: bool) -> GeomShape:
    """Geom ``g`` of ``model`` as data: kind, size, colour and, for a mesh, its vertices and faces.

    Raises:
        ValueError: for a geom type that is not drawn (height field, SDF).
    """
    t = int(model.geom_type[g])
    if t not in DRAWN:
        raise ValueError(f"geom {g} of type {t} is not drawn")
    vertices = faces = None
    if t == _G.mjGEOM_MESH:
        m = int(model.geom_dataid[g])
        v0, nv = int(model.mesh_vertadr[m]), int(model.mesh_vertnum[m])
        f0, nf = int(model.mesh_faceadr[m]), int(model.mesh_facenum[m])
        vertices = np.asarray(model.mesh_vert[v0:v0 + nv], dtype=np.float32)
        faces = np.asarray(model.mesh_face[f0:f0 + nf], dtype=np.uint32)
    return GeomShape(path, DRAWN[t], np.array(model.geom_size[g], dtype=np.float64), _rgba(model, g), static,
                     vertices, faces)


class GeomScene:
    """The drawn geoms of one model, and their poses from an ``MjData``.

    Args:
        model: The compiled model.
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        geoms: list[Geom] = []
        used: set[str] = set()
        for g in range(model.ngeom):
            t = int(model.geom_type[g])
            if t not in DRAWN or int(model.geom_group[g]) >= VISIBLE_GROUPS or _rgba(model, g)[3] == 0:
                continue
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom_{g}"
            if geom_path(name) in used:
                name = f"{name}_{g}"
            path = geom_path(name)
            used.add(path)
            static = int(model.body_weldid[int(model.geom_bodyid[g])]) == 0
            geoms.append(Geom(g, path, t, static))
        self.geoms = geoms
        self.shapes = ShapeScene([geom_shape(model, gm.index, gm.path, gm.static) for gm in geoms])
        self.dynamic = [gm for gm in geoms if not gm.static]
        self.geoms_by_index = {gm.index: gm for gm in geoms}
        self._dyn = np.array([gm.index for gm in self.dynamic], dtype=np.int64)

    @property
    def paths(self) -> list[str]:
        """Entity paths of all drawn geoms."""
        return [gm.path for gm in self.geoms]

    def poses(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """World poses of the moving geoms now: ``(G, 3)`` positions and ``(G, 3, 3)`` rotations (copies)."""
        return data.geom_xpos[self._dyn].copy(), data.geom_xmat[self._dyn].reshape(-1, 3, 3).copy()

    def static_poses(self, data: mujoco.MjData) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Poses (copies) of the geoms welded to the world: ``{geom: (position (3,), rotation (3, 3))}``."""
        return {gm.index: (data.geom_xpos[gm.index].copy(), data.geom_xmat[gm.index].reshape(3, 3).copy())
                for gm in self.geoms if gm.static}

    def log_static(self, rec: rr.RecordingStream, static_poses: dict[int, tuple[np.ndarray, np.ndarray]]) -> None:
        """Log every geom's shape, and the poses of the geoms welded to the world, as static data.

        Args:
            rec: The stream.
            static_poses: From :meth:`static_poses` (taken when the caller had the data).
        """
        self.shapes.log_static(rec, {self.geoms_by_index[g].path: pose for g, pose in static_poses.items()})

    def pose_chunks(self, indexes: list[rr.TimeColumn], positions: np.ndarray, rotations: np.ndarray) -> list[Chunk]:
        """Chunks holding ``(T, G, 3)`` positions and ``(T, G, 3, 3)`` rotations of the moving geoms.

        Args:
            indexes: Time columns of length ``T``.
            positions: World positions per step and moving geom.
            rotations: Row-major rotation matrices per step and moving geom.

        Returns:
            One chunk per moving geom (send with ``RecordingStream.send_chunks``).
        """
        return self.shapes.pose_chunks(indexes, positions, rotations)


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
