"""The biped's behaviour descriptor: how it walks, as the duty factor of each foot.

Where it sits in the loop: the sim worker's biped (:class:`robots.biped.robot.Biped`) records after every
simulated control step whether each foot touches the floor (a MuJoCo contact between the foot's sphere and
the floor plane); at the end of the trial the rollout asks it for its descriptor, which it computes here, and
reports it in the trial's result (``TrialResult.descriptor``). A MAP-Elites strategy files the trial's gait
under that cell of its map; it reads the descriptor's names and box from the biped's card
(:data:`robots.biped.card.DESCRIPTOR_NAMES`, ``DESCRIPTOR_LOW``/``HIGH``), never this module.

The descriptor is ``[duty_left, duty_right]``: the fraction of the trial's control steps (while it was up:
a fall ends the trial) in which that foot was on the ground. Its box is ``[0, 1]^2`` a priori. Walking puts
both near 0.5-0.7 with double support in between, running or hopping drops them, limping on one leg makes
them unequal (Cully et al. 2015 used the same for the hexapod, one per leg). See docs/damage.md.

Pure NumPy on per-step contact flags (and, for a trajectory without contacts, on foot heights).
"""

from __future__ import annotations

import numpy as np

from robots.biped.card import DESCRIPTOR_HIGH, DESCRIPTOR_LOW, DESCRIPTOR_NAMES

#: A foot whose lowest point is within this height of the floor touches it (m), for :func:`contacts_from_heights`.
CONTACT_TOLERANCE = 0.005

_FEET = len(DESCRIPTOR_NAMES)


def duty_factors(contacts: np.ndarray) -> np.ndarray:
    """Fraction of the steps in which each foot touched the ground.

    Args:
        contacts: ``(T, 2)`` booleans (or 0/1), column 0 the left foot, column 1 the right, one row per
            simulated control step; ``T >= 1``.

    Returns:
        ``(2,)`` duty factors in ``[0, 1]``.

    Raises:
        ValueError: if ``contacts`` is not ``(T, 2)`` with ``T >= 1`` of booleans or 0/1.
    """
    c = np.asarray(contacts)
    if c.ndim != 2 or c.shape[1] != _FEET or c.shape[0] < 1:
        raise ValueError(f"contacts must be (T, {_FEET}) flags with T >= 1 (one row per step), got shape {c.shape}")
    if c.dtype != np.bool_ and not np.all((c == 0) | (c == 1)):
        raise ValueError("contacts must be booleans or 0/1")
    out: np.ndarray = np.mean(c.astype(np.float64), axis=0)
    return out


def contacts_from_heights(foot_bottoms: np.ndarray, tolerance: float = CONTACT_TOLERANCE) -> np.ndarray:
    """Per-step contact flags from the height of each foot's lowest point above the floor.

    Args:
        foot_bottoms: ``(T, 2)`` heights (m) of the lowest point of the left and right foot (the foot centre's
            height less the foot radius).
        tolerance: A foot within this height of the floor (or below it) touches it.

    Returns:
        ``(T, 2)`` booleans.

    Raises:
        ValueError: on a wrong shape, non-finite heights or a negative tolerance.
    """
    h = np.asarray(foot_bottoms, dtype=np.float64)
    if h.ndim != 2 or h.shape[1] != _FEET:
        raise ValueError(f"foot_bottoms must be (T, {_FEET}) heights, got shape {h.shape}")
    if not np.all(np.isfinite(h)) or not tolerance >= 0:
        raise ValueError("foot_bottoms must be finite and tolerance non-negative")
    out: np.ndarray = h <= tolerance
    return out


def descriptor(contacts: np.ndarray) -> list[float] | None:
    """The behaviour descriptor ``[duty_left, duty_right]`` of a trial's contact flags (``None`` for no step).

    Args:
        contacts: ``(T, 2)`` flags as for :func:`duty_factors`; ``T = 0`` (nothing simulated) gives ``None``.

    Returns:
        The values in :data:`~robots.biped.card.DESCRIPTOR_NAMES` order, within the card's box.
    """
    c = np.asarray(contacts)
    if c.ndim == 2 and c.shape[0] == 0:
        return None
    d = np.clip(duty_factors(c), DESCRIPTOR_LOW, DESCRIPTOR_HIGH)
    return [float(v) for v in d]
