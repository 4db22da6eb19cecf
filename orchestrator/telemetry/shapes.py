"""Robot geometry as Rerun shapes, from plain arrays (the robot 3-D view of step 4 of the loop).

Where it sits: the sim worker's MuJoCo side (:mod:`workers.monitoring.sim`) reads every visible
geom of a model into a :class:`GeomShape` (its kind, size, colour and, for a mesh, its vertices and
faces) and the geoms' world poses into arrays; this module turns them into what the recording holds,
without MuJoCo. Each geom is one entity ``world/robot/<geom>`` (:func:`orchestrator.telemetry.blueprint.geom_path`)
holding its shape in the geom's own frame — boxes as ``Boxes3D``, spheres and ellipsoids as
``Ellipsoids3D``, capsules as ``Capsules3D``, cylinders as ``Cylinders3D``, planes as thin boxes, meshes
as ``Mesh3D`` — logged once as static data, and its pose as a ``Transform3D`` (world poses: the entity
tree above is the identity). Geoms welded to the world are posed once, statically; the others get one
pose per logged step, sent as columns.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import rerun as rr
from rerun.chunk import Chunk

#: Half extent used for an infinite plane (MJCF ``size="0 0 ..."``), m.
INFINITE_PLANE = 5.0
_PLANE_HALF_THICKNESS = 1e-3

ShapeKind = Literal["plane", "sphere", "capsule", "ellipsoid", "cylinder", "box", "mesh"]
#: World pose of one geom: position ``(3,)`` and row-major rotation ``(3, 3)``.
Pose = tuple[np.ndarray, np.ndarray]


@dataclass(frozen=True)
class GeomShape:
    """One drawn geom, as data.

    Attributes:
        path: Its entity path.
        kind: What is drawn.
        size: MuJoCo's ``geom_size`` (half sizes; for a capsule or cylinder radius and half length), ``(3,)``.
        rgba: Colour, ``(4,)`` uint8.
        static: Whether it is welded to the world (its pose never changes).
        vertices: A mesh's vertex positions, ``(V, 3)`` float32 (``None`` for the other kinds).
        faces: A mesh's triangles, ``(F, 3)`` uint32 (``None`` for the other kinds).
    """

    path: str
    kind: ShapeKind
    size: np.ndarray
    rgba: np.ndarray
    static: bool
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None


def archetype(geom: GeomShape) -> rr.AsComponents:
    """The Rerun archetype drawing ``geom`` in its own frame (centred on the geom's origin)."""
    size = np.asarray(geom.size, dtype=np.float64)
    color = [geom.rgba]
    solid = rr.components.FillMode.Solid
    if geom.kind == "box":
        return rr.Boxes3D(half_sizes=[size], colors=color, fill_mode=solid)
    if geom.kind == "plane":
        hx = size[0] if size[0] > 0 else INFINITE_PLANE
        hy = size[1] if size[1] > 0 else INFINITE_PLANE
        return rr.Boxes3D(half_sizes=[[hx, hy, _PLANE_HALF_THICKNESS]], centers=[[0, 0, -_PLANE_HALF_THICKNESS]],
                          colors=color, fill_mode=solid)
    if geom.kind == "sphere":
        return rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], colors=color, fill_mode=solid)
    if geom.kind == "ellipsoid":
        return rr.Ellipsoids3D(half_sizes=[size], colors=color, fill_mode=solid)
    if geom.kind == "capsule":  # MuJoCo: radius size[0], half length size[1] along z, centred
        return rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]], translations=[[0, 0, -size[1]]], colors=color)
    if geom.kind == "cylinder":
        return rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], colors=color, fill_mode=solid)
    if geom.vertices is None or geom.faces is None:
        raise ValueError(f"mesh geom {geom.path} comes without its vertices and faces")
    return rr.Mesh3D(vertex_positions=geom.vertices, triangle_indices=geom.faces, albedo_factor=color[0])


class ShapeScene:
    """The drawn geoms of one robot: their shapes, static poses and per-step pose columns.

    Args:
        shapes: Every drawn geom, in model order.
    """

    def __init__(self, shapes: Sequence[GeomShape]) -> None:
        self.shapes = list(shapes)
        self.dynamic = [s for s in self.shapes if not s.static]

    def log_static(self, rec: rr.RecordingStream, static_poses: Mapping[str, Pose]) -> None:
        """Log every geom's shape, and the poses of the geoms welded to the world, as static data.

        Args:
            rec: The stream.
            static_poses: ``{entity path: pose}`` of the geoms welded to the world.
        """
        for geom in self.shapes:
            rec.log(geom.path, archetype(geom), static=True)
            if geom.path in static_poses:
                pos, rot = static_poses[geom.path]
                rec.log(geom.path, rr.Transform3D(translation=pos, mat3x3=rot), static=True)

    def pose_chunks(self, indexes: list[rr.TimeColumn], positions: np.ndarray, rotations: np.ndarray) -> list[Chunk]:
        """Chunks holding ``(T, G, 3)`` positions and ``(T, G, 3, 3)`` rotations of the moving geoms.

        Args:
            indexes: Time columns of length ``T``.
            positions: World positions per step and moving geom (in the order of :attr:`dynamic`).
            rotations: Row-major rotation matrices per step and moving geom.

        Returns:
            One chunk per moving geom (send with ``RecordingStream.send_chunks``).
        """
        return [Chunk.from_columns(geom.path, indexes=indexes,
                                   columns=rr.Transform3D.columns(translation=positions[:, j], mat3x3=rotations[:, j]))
                for j, geom in enumerate(self.dynamic)]
