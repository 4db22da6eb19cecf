"""Small Gymnasium environments the gym-robot tests register: a point that drifts with its action, whose
observation turns NaN after a given step, whose action space may be unbounded and whose control period may be
unknown; and a frame-drawing one (a coloured square that moves with the state) for the image stream.

``register_point(id, **kwargs)`` registers ``gplab-test/<id>`` (idempotent) and returns the id.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces


class PointEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """``x' = x + dt u`` on two dimensions, reward ``-|x|^2``.

    Args:
        nan_at: The step whose observation is NaN (``None``: never).
        unbounded: An action space with infinite bounds.
        no_dt: Tell no control period (no ``dt``, no ``render_fps``).
        render_mode: ``"rgb_array"``: :meth:`render` draws a 32 x 32 picture with a square at the point.
    """

    def __init__(self, nan_at: int | None = None, unbounded: bool = False, no_dt: bool = False,
                 render_mode: str | None = None) -> None:
        self.metadata = {"render_modes": ["rgb_array"]} if no_dt else {"render_modes": ["rgb_array"],
                                                                        "render_fps": 20}
        self.render_mode = render_mode
        high = np.inf if unbounded else 1.0
        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = spaces.Box(-high, high, (2,), np.float64)
        self.nan_at = nan_at
        self.x = np.zeros(2)
        self.k = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-0.5, 0.5, 2)
        self.k = 0
        return self.x.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.k += 1
        self.x = self.x + 0.05 * np.asarray(action, dtype=np.float64)
        obs = np.full(2, np.nan) if self.nan_at is not None and self.k >= self.nan_at else self.x.copy()
        return obs, -float(self.x @ self.x), False, False, {}

    def render(self) -> np.ndarray | None:  # type: ignore[override]
        if self.render_mode != "rgb_array":
            return None
        img = np.full((32, 32, 3), 255, dtype=np.uint8)
        i, j = (np.clip((self.x + 1.0) * 16, 2, 29)).astype(int)
        img[i - 2:i + 2, j - 2:j + 2] = (200, 30, 30)
        return img


def register_point(name: str, **kwargs: Any) -> str:
    """Register :class:`PointEnv` with ``kwargs`` as ``gplab-test/<name>-v0`` (idempotent); its id."""
    env_id = f"gplab-test/{name}-v0"
    if env_id not in gymnasium.registry:
        gymnasium.register(id=env_id, entry_point=PointEnv, kwargs=kwargs)
    return env_id
