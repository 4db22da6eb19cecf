"""MuJoCo geoms as Rerun shapes: poses equal MuJoCo's for a known state, every geom type, statics once."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest
import rerun as rr

from orchestrator.telemetry.blueprint import ROBOT
from orchestrator.telemetry.monitor import Monitor, recording_files
from robots.cards import default_card
from robots.cartpole.robot import CartPole
from robots.registry import get_robot, robot_names
from schemas.robots import CartPoleConfig
from schemas.specs import TaskConfig
from tests.helpers.rrd import read_rows
from workers.monitoring.sim import GeomScene, TrialStream

ALL_SHAPES = """
<mujoco>
  <asset><mesh name="tet" vertex="0 0 0  1 0 0  0 1 0  0 0 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.1"/>
    <geom name="post" type="cylinder" size="0.05 0.2" pos="1 0 0.2"/>
    <geom name="hidden" type="box" size="0.1 0.1 0.1" group="3"/>
    <body name="link" pos="0 0 1">
      <joint type="ball"/>
      <geom name="box" type="box" size="0.1 0.2 0.3" rgba="1 0 0 1"/>
      <geom name="ball" type="sphere" size="0.1" pos="0 0 0.5"/>
      <geom name="egg" type="ellipsoid" size="0.1 0.2 0.3" pos="0.5 0 0"/>
      <geom name="rod" type="capsule" fromto="0 0 0 0.3 0.3 0.3" size="0.02"/>
      <geom name="tet" type="mesh" mesh="tet"/>
    </body>
  </worldbody>
</mujoco>
"""


def log_scene(tmp_path: Path, model: mujoco.MjModel, data: mujoco.MjData) -> dict:
    """Log a scene's statics and one pose per moving geom, and read the file back."""
    scene = GeomScene(model)
    m = Monitor("t", tmp_path)
    statics = scene.static_poses(data)
    pos, rot = scene.poses(data)
    m.log_once("e", "geometry", lambda rec: scene.log_static(rec, statics))
    m.send("e", lambda: scene.pose_chunks([rr.TimeColumn("trial", sequence=[0])], pos[None], rot[None]))
    m.close()
    return read_rows(*recording_files(tmp_path, "e"))


def transform(rows: list, static: bool) -> tuple[np.ndarray, np.ndarray]:
    r = next(r for r in rows if r.static == static and "Transform3D:translation" in r.values)
    t = np.array(r.values["Transform3D:translation"][0])
    m = np.array(r.values["Transform3D:mat3x3"][0]).reshape(3, 3).T  # stored column-major
    return t, m


def test_cartpole_poses_equal_mujoco_for_a_known_state(tmp_path: Path) -> None:
    robot = CartPole(CartPoleConfig(), TaskConfig(name="swingup"))
    robot.reset(np.random.default_rng(0))
    state = np.array([0.4, 0.0, 2.0, 0.0])  # cart at 0.4 m, pole 2 rad from hanging
    robot.set_state(state)
    stream_monitor = Monitor("worker", tmp_path)
    stream = TrialStream(stream_monitor, "e", 3)
    stream.bind(robot)
    stream.state(7, 0.7, state, robot.data)
    stream.finish()
    stream_monitor.close()
    rows = read_rows(*recording_files(tmp_path, "e"))
    assert {f"/{ROBOT}/cart", f"/{ROBOT}/pole", f"/{ROBOT}/rail"} <= set(rows)
    for name in ("cart", "pole"):
        g = robot.model.geom(name).id
        t, m = transform(rows[f"/{ROBOT}/{name}"], static=False)
        np.testing.assert_allclose(t, robot.data.geom_xpos[g], atol=1e-6)
        np.testing.assert_allclose(m, robot.data.geom_xmat[g].reshape(3, 3), atol=1e-6)
        row = next(r for r in rows[f"/{ROBOT}/{name}"] if not r.static)
        assert row.times == {"trial": 3, "sim_time": 700_000_000}
    # the drawn capsule spans pivot to tip: its two end points (Rerun: translation and translation + length
    # along z, in the geom frame) mapped by the logged pose are the cart's pivot and MuJoCo's tip site
    t, m = transform(rows[f"/{ROBOT}/pole"], static=False)
    cap = next(r for r in rows[f"/{ROBOT}/pole"] if r.static and "Capsules3D:lengths" in r.values).values
    a = np.array(cap["Capsules3D:translations"][0])
    axis = np.array([0.0, 0.0, cap["Capsules3D:lengths"][0]])
    ends = sorted([t + m @ a, t + m @ (a + axis)], key=lambda p: p[2])
    np.testing.assert_allclose(ends[0][[0, 2]], [0.4, 0.0], atol=1e-6)
    np.testing.assert_allclose(ends[1][[0, 2]], robot.data.site("tip").xpos[[0, 2]], atol=1e-6)
    # the rail is welded to the world: one static pose, no per-step rows
    assert all(r.static for r in rows[f"/{ROBOT}/rail"])


def test_every_geom_type_of_any_mjcf(tmp_path: Path) -> None:
    model = mujoco.MjModel.from_xml_string(ALL_SHAPES)
    data = mujoco.MjData(model)
    data.qpos[:] = [np.cos(0.3), np.sin(0.3), 0, 0]  # rotate the ball joint 0.6 rad about x
    mujoco.mj_forward(model, data)
    rows = log_scene(tmp_path, model, data)
    kinds = {path.split("/")[-1]: {k.split(":")[0] for r in rs if r.static for k in r.values}
             for path, rs in rows.items()}
    assert kinds["floor"] >= {"Boxes3D", "Transform3D"} and kinds["post"] >= {"Cylinders3D", "Transform3D"}
    assert kinds["box"] == {"Boxes3D"} and kinds["ball"] == {"Ellipsoids3D"} and kinds["egg"] == {"Ellipsoids3D"}
    assert kinds["rod"] == {"Capsules3D"} and kinds["tet"] == {"Mesh3D"}
    assert "hidden" not in kinds  # group 3: not drawn by MuJoCo's default renderer
    for name in ("box", "ball", "egg", "rod", "tet"):
        t, m = transform(rows[f"/{ROBOT}/{name}"], static=False)
        np.testing.assert_allclose(t, data.geom(name).xpos, atol=1e-6)
        np.testing.assert_allclose(m, data.geom(name).xmat.reshape(3, 3), atol=1e-6)
    box = next(r for r in rows[f"/{ROBOT}/box"] if r.static).values
    np.testing.assert_allclose(box["Boxes3D:half_sizes"][0], [0.1, 0.2, 0.3], rtol=1e-6)
    t, _ = transform(rows[f"/{ROBOT}/post"], static=True)
    np.testing.assert_allclose(t, [1, 0, 0.2], atol=1e-6)


@pytest.mark.parametrize("name", robot_names())
def test_every_registered_robot_has_drawable_geometry(name: str) -> None:
    cls = get_robot(name)
    robot = cls(cls.config_type(), TaskConfig(name=cls.tasks[0]))
    scene = GeomScene(robot.model)
    if robot.model.ngeom == 0:  # a Gymnasium environment that is not MuJoCo's: its frames instead
        robot.reset(np.random.default_rng(0))
        frame = robot.frame()
        assert frame is not None and frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
        assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 1  # a picture, not a blank
    else:
        assert scene.geoms and scene.dynamic
    assert default_card(name).state_names == tuple(robot.state_names)  # one list of facts, read by the layout
