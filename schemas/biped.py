"""The planar biped's config as the contract knows it, with its damage fields (per-motor strength, per-side
lengths, locked joints, a torso load; docs/damage.md). :mod:`schemas.robots` holds it in the robot union and
re-exports it; the biped's card and simulation are in ``robots/biped/``.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, model_validator

from schemas.base import Model

#: The biped's actuated joints, in action order (the damage fields name them: ``strength_<joint>``, ``lock_<joint>``).
BIPED_JOINTS = ("hip_left", "knee_left", "hip_right", "knee_right")
#: The biped's sides (``thigh_length_<side>``, ``shank_length_<side>``).
BIPED_SIDES = ("left", "right")
#: Largest motor strength scale (a motor a little stronger than nominal).
MAX_STRENGTH = 1.5
#: Angles (rad) a hip / knee may be locked at: the joint's range in the MJCF model (robots/biped/model.py).
HIP_LOCK_RANGE = (-1.2, 1.6)
KNEE_LOCK_RANGE = (0.0, 2.4)


class BipedConfig(Model):
    """Planar biped held in its plane as by a boom: torso, two legs of thigh and shank, ground contact.
    Four actuators: left/right hip and knee. The damage fields (per-motor strength, per-side lengths, locked
    joints, a torso load) change the physical robot; their defaults are the undamaged one."""

    name: Literal["biped"] = "biped"
    torso_mass: float = Field(4.0, gt=0, le=100)
    thigh_mass: float = Field(1.0, gt=0, le=100)
    shank_mass: float = Field(0.5, gt=0, le=100)
    thigh_length: float = Field(0.4, gt=0.05, le=2)
    shank_length: float = Field(0.4, gt=0.05, le=2)
    max_torque: float = Field(40.0, gt=0, le=1000, description="N m per joint")
    friction: float = Field(1.0, gt=0, le=5, description="ground sliding friction")
    dt: float = Field(0.02, gt=0.001, le=0.2, description="control period, s")
    substeps: int = Field(10, ge=1, le=1000)
    noise_std: float = Field(0.0, ge=0, le=1.0)
    start_perturbation: float = Field(0.05, ge=0, le=1.0, description="std of the random start (rad, m/s)")
    # Damage (docs/damage.md): the physical robot only; the defaults are the undamaged robot. The gait controller
    # is not told: it models the robot from the symmetric fields above.
    strength_hip_left: float = Field(1.0, ge=0, le=MAX_STRENGTH, description="motor strength scale (0: dead)")
    strength_knee_left: float = Field(1.0, ge=0, le=MAX_STRENGTH, description="motor strength scale (0: dead)")
    strength_hip_right: float = Field(1.0, ge=0, le=MAX_STRENGTH, description="motor strength scale (0: dead)")
    strength_knee_right: float = Field(1.0, ge=0, le=MAX_STRENGTH, description="motor strength scale (0: dead)")
    thigh_length_left: float | None = Field(None, gt=0.05, le=2, description="m; None: thigh_length")
    thigh_length_right: float | None = Field(None, gt=0.05, le=2, description="m; None: thigh_length")
    shank_length_left: float | None = Field(None, gt=0.05, le=2, description="m; None: shank_length")
    shank_length_right: float | None = Field(None, gt=0.05, le=2, description="m; None: shank_length")
    lock_hip_left: float | None = Field(None, ge=HIP_LOCK_RANGE[0], le=HIP_LOCK_RANGE[1],
                                        description="rad: the joint is locked at this angle; None: free")
    lock_knee_left: float | None = Field(None, ge=KNEE_LOCK_RANGE[0], le=KNEE_LOCK_RANGE[1],
                                         description="rad: the joint is locked at this angle; None: free")
    lock_hip_right: float | None = Field(None, ge=HIP_LOCK_RANGE[0], le=HIP_LOCK_RANGE[1],
                                         description="rad: the joint is locked at this angle; None: free")
    lock_knee_right: float | None = Field(None, ge=KNEE_LOCK_RANGE[0], le=KNEE_LOCK_RANGE[1],
                                          description="rad: the joint is locked at this angle; None: free")
    extra_torso_mass: float = Field(0.0, ge=0, le=100, description="kg of load at the torso's centre of mass")

    @model_validator(mode="before")
    @classmethod
    def _damage_names(cls, data: Any) -> Any:
        if isinstance(data, dict):  # a damage field of a joint or side the biped does not have: say which exist
            for key in data:
                for prefix, names in (("strength_", BIPED_JOINTS), ("lock_", BIPED_JOINTS),
                                      ("thigh_length_", BIPED_SIDES), ("shank_length_", BIPED_SIDES)):
                    part = key.removeprefix(prefix) if isinstance(key, str) else ""
                    if part != key and part not in names:
                        raise ValueError(f"{key}: the biped has no {'joint' if names is BIPED_JOINTS else 'side'} "
                                         f"{part!r}; expected {prefix}<{'|'.join(names)}>")
        return data

    def leg(self, side: str) -> tuple[float, float]:
        """``(thigh, shank)`` lengths (m) of the ``side`` leg as built (its override, else the symmetric length)."""
        thigh, shank = getattr(self, f"thigh_length_{side}"), getattr(self, f"shank_length_{side}")
        return (float(self.thigh_length if thigh is None else thigh),
                float(self.shank_length if shank is None else shank))

    def strength(self, joint: str) -> float:
        """Strength scale of the motor of ``joint`` (one of :data:`BIPED_JOINTS`)."""
        return float(getattr(self, f"strength_{joint}"))

    def locks(self) -> dict[str, float]:
        """The locked joints and their angles (rad), in :data:`BIPED_JOINTS` order."""
        return {j: float(v) for j in BIPED_JOINTS if (v := getattr(self, f"lock_{j}")) is not None}
