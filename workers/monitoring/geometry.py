"""MuJoCo geometry as Rerun shapes, generic for any MJCF (the robot 3-D view of step 4 of the loop).

Where it sits: the sim worker's trial stream (:mod:`workers.monitoring.sim`) builds a
:class:`GeomScene` from a robot's ``mujoco.MjModel``. Every visible geom becomes one entity
``world/robot/<geom>`` holding its shape in the geom's own frame — boxes as ``Boxes3D``, spheres and
ellipsoids as ``Ellipsoids3D``, capsules as ``Capsules3D``, cylinders as ``Cylinders3D``, planes as
thin boxes, meshes as ``Mesh3D`` — logged once as static data, and its pose as a ``Transform3D``
(``translation = data.geom_xpos``, ``mat3x3 = data.geom_xmat``; the entity tree above is the
identity, so these are world poses). Geoms welded to the world are posed once, statically; the
others get one pose per logged step, sent as columns. Height fields and SDFs are not drawn.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import rerun as rr
from rerun.chunk import Chunk

from orchestrator.client.blueprint import geom_path

#: MuJoCo's default renderer shows geom groups 0-2; higher groups are usually collision-only.
VISIBLE_GROUPS = 3
#: Half extent used for an infinite plane (MJCF ``size="0 0 ..."``), m.
INFINITE_PLANE = 5.0
_PLANE_HALF_THICKNESS = 1e-3

_G = mujoco.mjtGeom
DRAWN = {int(_G.mjGEOM_PLANE), int(_G.mjGEOM_SPHERE), int(_G.mjGEOM_CAPSULE), int(_G.mjGEOM_ELLIPSOID),
         int(_G.mjGEOM_CYLINDER), int(_G.mjGEOM_BOX), int(_G.mjGEOM_MESH)}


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


def shape(model: mujoco.MjModel, g: int) -> rr.AsComponents:
    """The Rerun archetype drawing geom ``g`` in its own frame (centred on the geom's origin).

    Raises:
        ValueError: for a geom type that is not drawn (height field, SDF).
    """
    t = int(model.geom_type[g])
    size = np.asarray(model.geom_size[g], dtype=np.float64)
    color = [_rgba(model, g)]
    solid = rr.components.FillMode.Solid
    if t == _G.mjGEOM_BOX:
        return rr.Boxes3D(half_sizes=[size], colors=color, fill_mode=solid)
    if t == _G.mjGEOM_PLANE:
        hx = size[0] if size[0] > 0 else INFINITE_PLANE
        hy = size[1] if size[1] > 0 else INFINITE_PLANE
        return rr.Boxes3D(half_sizes=[[hx, hy, _PLANE_HALF_THICKNESS]], centers=[[0, 0, -_PLANE_HALF_THICKNESS]],
                          colors=color, fill_mode=solid)
    if t == _G.mjGEOM_SPHERE:
        return rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], colors=color, fill_mode=solid)
    if t == _G.mjGEOM_ELLIPSOID:
        return rr.Ellipsoids3D(half_sizes=[size], colors=color, fill_mode=solid)
    if t == _G.mjGEOM_CAPSULE:  # MuJoCo: radius size[0], half length size[1] along z, centred
        return rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]], translations=[[0, 0, -size[1]]], colors=color)
    if t == _G.mjGEOM_CYLINDER:
        return rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], colors=color, fill_mode=solid)
    if t == _G.mjGEOM_MESH:
        m = int(model.geom_dataid[g])
        v0, nv = int(model.mesh_vertadr[m]), int(model.mesh_vertnum[m])
        f0, nf = int(model.mesh_faceadr[m]), int(model.mesh_facenum[m])
        return rr.Mesh3D(vertex_positions=np.asarray(model.mesh_vert[v0:v0 + nv], dtype=np.float32),
                         triangle_indices=np.asarray(model.mesh_face[f0:f0 + nf], dtype=np.uint32),
                         albedo_factor=color[0])
    raise ValueError(f"geom {g} of type {t} is not drawn")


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
        self.dynamic = [gm for gm in geoms if not gm.static]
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
        for gm in self.geoms:
            rec.log(gm.path, shape(self.model, gm.index), static=True)
            if gm.index in static_poses:
                pos, rot = static_poses[gm.index]
                rec.log(gm.path, rr.Transform3D(translation=pos, mat3x3=rot), static=True)

    def pose_chunks(self, indexes: list[rr.TimeColumn], positions: np.ndarray, rotations: np.ndarray) -> list[Chunk]:
        """Chunks holding ``(T, G, 3)`` positions and ``(T, G, 3, 3)`` rotations of the moving geoms.

        Args:
            indexes: Time columns of length ``T``.
            positions: World positions per step and moving geom.
            rotations: Row-major rotation matrices per step and moving geom.

        Returns:
            One chunk per moving geom (send with ``RecordingStream.send_chunks``).
        """
        return [Chunk.from_columns(gm.path, indexes=indexes,
                                   columns=rr.Transform3D.columns(translation=positions[:, j], mat3x3=rotations[:, j]))
                for j, gm in enumerate(self.dynamic)]
