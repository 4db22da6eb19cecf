"""What a spec's robot section needs from the lab's own files before it is sent: the MJCF model read into the spec.

Where it sits: the first step of loading a spec (:func:`robots.cards.load_spec`, :func:`~robots.cards.parse_spec`,
:func:`~robots.cards.spec_from_data`, which the SDK and ``gplab submit`` use), before the schema sees the data.
:func:`complete_robot` runs the per-robot step of :data:`COMPLETERS` on the raw ``robot`` mapping:

* ``mjcf`` (:func:`read_mjcf`): ``robot: {name: mjcf, model: PATH}`` without ``xml`` gets the file's text as
  ``xml`` (``model`` stays as written, the schema hashes the text into ``sha256``). ``PATH`` is relative to the
  spec file's folder (the current directory for a spec given as text or data). Refused, with a
  ``robot.model:`` line: a file that is not there (with the path it was looked for at), one over
  :data:`~schemas.user_robots.MAX_MJCF_CHARS` bytes (from its size, before it is read), one that is not UTF-8.
* ``gym`` (:func:`read_gym`): ``robot: {name: gym, env_id: ...}`` that leaves out ``states``, ``actions``, ``dt``
  or ``frames`` gets them from the environment, made once here (:mod:`robots.user.gym_facts`); an environment
  that cannot be made, or has a space that is not a one-dimensional ``Box``, is refused with the reason.

So the spec on the wire carries the model; a worker on another host needs no copy, and checks the text against its
hash when it parses the job. ``robot_variants`` override numbers only (``dt``, ``noise_std``, ...), never the
model, so they need nothing here. Like :mod:`robots.cards` this imports only the standard library (pathlib) and
the schemas.

:func:`preflight` is the submit's last check, for robots whose simulator alone can judge a card (:data:`PREFLIGHT`:
``mjcf``, whose text only MuJoCo compiles): it builds the robot in a child process
(``python -m robots.user.preflight``), so the SDK and the CLI, which import no MuJoCo, refuse a model that does not
compile before anything is stored. Where MuJoCo is not installed it checks nothing (the worker refuses such a trial:
failed, not retried, with MuJoCo's reason).
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from schemas.errors import SpecError
from schemas.specs import ExperimentSpec
from schemas.user_robots import MAX_MJCF_CHARS

#: ``complete(robot, base) -> robot``: a robot section (raw data) with what the lab's files or environment add.
Completer = Callable[[dict[str, Any], Path], dict[str, Any]]


def read_mjcf(robot: dict[str, Any], base: Path) -> dict[str, Any]:
    """``robot`` with the text of its ``model`` file as ``xml`` (unchanged when it has ``xml`` or no ``model``).

    Args:
        robot: The spec's ``robot`` mapping (``name: mjcf``).
        base: The folder a relative ``model`` path is relative to.

    Raises:
        SpecError: ``robot.model: ...``: no such file, not a file, too large, unreadable or not UTF-8.
    """
    model = robot.get("model")
    if "xml" in robot or not isinstance(model, str):
        return robot
    path = Path(model).expanduser()
    path = (path if path.is_absolute() else base / path).resolve()
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise SpecError(f"robot.model: no MJCF file at {path} (model: {model!r}, relative to {base.resolve()})"
                        ) from None
    except OSError as e:
        raise SpecError(f"robot.model: cannot read {path}: {e.strerror}") from None
    if not path.is_file():
        raise SpecError(f"robot.model: {path} is not a file")
    if size > MAX_MJCF_CHARS:
        raise SpecError(f"robot.model: {path} has {size} bytes; a model travels with the spec, at most "
                        f"{MAX_MJCF_CHARS} bytes (inline no meshes; use primitive geoms)")
    try:
        with path.open("rb") as f:
            raw = f.read(MAX_MJCF_CHARS + 1)
    except OSError as e:
        raise SpecError(f"robot.model: cannot read {path}: {e.strerror}") from None
    if len(raw) > MAX_MJCF_CHARS:  # it grew since it was measured
        raise SpecError(f"robot.model: {path} has more than {MAX_MJCF_CHARS} bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise SpecError(f"robot.model: {path} is not UTF-8 text (byte {e.start}: {e.reason})") from None
    return {**robot, "xml": text}


def read_gym(robot: dict[str, Any], base: Path) -> dict[str, Any]:
    """``robot`` (``name: gym``) with the facts it leaves out (states, actions, dt, frames) read from its
    environment (:func:`robots.user.gym_facts.complete_robot_data`). Gymnasium is imported by name, and only for a
    gym robot that leaves a fact out, so this module and the cards stay import-light.

    Raises:
        SpecError: the environment cannot be made or cannot give the facts (one line each, naming the field).
    """
    facts = importlib.import_module("robots.user.gym_facts")
    out: dict[str, Any] = facts.complete_robot_data(robot, base)
    return out


#: The per-robot completion step by robot name: the one place a robot's section gets what lies outside the spec.
COMPLETERS: dict[str, Completer] = {
    "mjcf": read_mjcf,
    "gym": read_gym,
}


def complete_robot(data: Any, base: str | Path | None = None) -> Any:
    """``data`` (a spec's raw mapping) with its ``robot`` section completed by its robot's :data:`COMPLETERS` step.

    Anything that is not a mapping with a known robot is returned as it is (the schema then says what is wrong).

    Args:
        data: The spec as parsed YAML/JSON.
        base: The folder relative paths in the robot section are relative to (``None``: the current directory).

    Raises:
        SpecError: the completion step refused (one line, naming the field).
    """
    robot = data.get("robot") if isinstance(data, dict) else None
    name = robot.get("name") if isinstance(robot, dict) else None
    step = COMPLETERS.get(name) if isinstance(name, str) else None
    if step is None or not isinstance(robot, dict):
        return data
    return {**data, "robot": step(robot, Path.cwd() if base is None else Path(base))}


#: Robots whose simulator must build the robot at submit (:func:`preflight`), and the module that has it.
PREFLIGHT: dict[str, str] = {"mjcf": "mujoco"}
#: Longest a pre-flight build may take (s): importing the simulator and compiling a model of a few hundred bodies.
PREFLIGHT_TIMEOUT_S = 60.0


def preflight(spec: ExperimentSpec, timeout: float = PREFLIGHT_TIMEOUT_S) -> ExperimentSpec:
    """Refuse ``spec`` unless its robots build (see the module docstring); other robots pass unchecked.

    Returns:
        ``spec``, unchanged.

    Raises:
        SpecError: ``invalid experiment spec:`` and one line per problem (MuJoCo's compile error, a joint of the
            wrong type, bounds outside ``ctrlrange``), or the check itself failed or took longer than ``timeout``.
    """
    needs = PREFLIGHT.get(spec.robot.name)
    if needs is None or importlib.util.find_spec(needs) is None:
        return spec
    root = str(Path(__file__).resolve().parents[2])  # the folder holding robots/: the child imports this code
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)}
    try:
        done = subprocess.run([sys.executable, "-m", "robots.user.preflight"], input=spec.model_dump_json(),
                              capture_output=True, text=True, timeout=timeout, env=env, check=False)
    except subprocess.TimeoutExpired:
        raise SpecError(f"invalid experiment spec:\nrobot: building the {spec.robot.name} robot took over "
                        f"{timeout:.0f} s") from None
    if done.returncode == 0:
        return spec
    lines = done.stdout.strip().splitlines() if done.returncode == 1 else []
    if not lines:
        tail = " ".join((done.stderr or done.stdout).split()[-40:])
        lines = [f"robot: the {spec.robot.name} robot could not be built (exit {done.returncode}): {tail}"]
    raise SpecError("invalid experiment spec:\n" + "\n".join(lines))
