"""``python -m robots.user.preflight``: build a spec's robot once, where the simulator lives, before the spec is sent.

Where it sits: the last check of a submit (:func:`robots.user.loading.preflight`, which the SDK and ``gplab submit``
call after the card checks). The card checks are import-light and cannot know everything: whether MuJoCo compiles
an MJCF text, or what type a joint has when a ``<default>`` class gives it, only MuJoCo says. The SDK and the CLI
belong to the orchestrator package, which never imports MuJoCo (an import-linter contract), so the check runs in
this child process: it reads the spec as JSON on stdin, builds the robot of ``spec.robot`` and of each of its
``robot_variants`` on the spec's task with :func:`robots.registry.make_robot` (what a sim worker does for each
trial) and prints one ``field: message`` line per problem. Exit status 0: every robot builds; 1: the lines say why
not; 2: the input was not a spec.
"""

from __future__ import annotations

import sys

from pydantic import ValidationError

from robots.registry import make_robot
from schemas.errors import SpecError
from schemas.specs import ExperimentSpec


def problems(spec: ExperimentSpec) -> list[str]:
    """What keeps ``spec``'s robots from being built, one ``field: message`` line each (none: they build)."""
    out: list[str] = []
    for variant in (None, *range(len(spec.robot_variants or ()))):
        where = "" if variant is None else f"robot_variants[{variant}]: "
        try:
            robot = make_robot(spec.robot_for(variant), spec.task)
        except SpecError as e:
            out.extend(f"{where}{line}" for line in str(e).splitlines() if line.strip())
        except ValueError as e:  # a config the robot class refuses (pydantic's ValidationError is one too)
            out.append(f"{where}robot: {' '.join(str(e).split())}")
        else:
            close = getattr(robot, "close", None)
            if callable(close):
                close()
    return sorted(set(out), key=out.index)


def main() -> int:
    """Read a spec as JSON on stdin, print its problems; see the module docstring for the exit status."""
    try:
        spec = ExperimentSpec.model_validate_json(sys.stdin.read())
    except ValidationError as e:
        print(f"not a spec: {e}", file=sys.stderr)
        return 2
    lines = problems(spec)
    for line in lines:
        print(line)
    return 1 if lines else 0


if __name__ == "__main__":
    sys.exit(main())
