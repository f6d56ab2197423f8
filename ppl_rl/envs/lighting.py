"""Lighting presets and in-episode lighting schedules of the tabletop scene.

A *preset* fixes the colour and intensity of the scene lights for a whole episode (``"warm"``,
``"cold"``, ``"dark"``). A *schedule* changes them within the episode: ``"warm->cold"`` blends
linearly from warm to cold over the horizon, ``"warm->cold->dark"`` blends warm to cold over the
first half and cold to dark over the second. A plain preset name is a constant schedule.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LightPreset:
    """Colours of the scene lights.

    Args:
        key: diffuse RGB of the key light.
        fill: diffuse RGB of the fill light.
        ambient: ambient RGB of the headlight.
        head: diffuse RGB of the headlight.
    """

    key: tuple[float, float, float]
    fill: tuple[float, float, float]
    ambient: tuple[float, float, float]
    head: tuple[float, float, float]

    def as_array(self) -> np.ndarray:
        """Returns the preset as a ``[4, 3]`` float64 array (key, fill, ambient, head)."""
        return np.array([self.key, self.fill, self.ambient, self.head], dtype=np.float64)


LIGHT_PRESETS: dict[str, LightPreset] = {
    "warm": LightPreset(key=(0.95, 0.78, 0.55), fill=(0.35, 0.28, 0.2), ambient=(0.3, 0.24, 0.18),
                        head=(0.35, 0.3, 0.22)),
    "cold": LightPreset(key=(0.55, 0.7, 1.0), fill=(0.2, 0.28, 0.4), ambient=(0.16, 0.22, 0.32),
                        head=(0.22, 0.3, 0.42)),
    "dark": LightPreset(key=(0.2, 0.2, 0.24), fill=(0.05, 0.05, 0.06), ambient=(0.05, 0.05, 0.06),
                        head=(0.08, 0.08, 0.09)),
}

#: In-episode schedules: the presets visited, blended linearly over the episode.
LIGHT_SCHEDULES: dict[str, tuple[str, ...]] = {
    "warm": ("warm",),
    "cold": ("cold",),
    "dark": ("dark",),
    "warm->cold": ("warm", "cold"),
    "warm->cold->dark": ("warm", "cold", "dark"),
}


def valid_lighting() -> list[str]:
    """Returns every accepted ``lighting`` value (presets and schedules)."""
    return list(LIGHT_SCHEDULES)


class LightingSchedule:
    """Light colours as a function of the control step within an episode.

    Args:
        name: a preset or schedule name, see :func:`valid_lighting`.
        horizon: number of control steps the schedule spans.

    Raises:
        ValueError: for an unknown name (the message lists the valid ones).

    Example:
        >>> sched = LightingSchedule("warm->cold", horizon=100)
        >>> sched(0).shape
        (4, 3)
    """

    def __init__(self, name: str, horizon: int) -> None:
        if name not in LIGHT_SCHEDULES:
            raise ValueError(f"Unknown lighting {name!r}; valid values are {valid_lighting()}.")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}.")
        self.name = name
        self.horizon = int(horizon)
        self._stops = np.stack([LIGHT_PRESETS[p].as_array() for p in LIGHT_SCHEDULES[name]])
        self.is_static = len(self._stops) == 1

    def __call__(self, step: int) -> np.ndarray:
        """Returns the ``[4, 3]`` light colours at control step ``step``."""
        if self.is_static:
            return self._stops[0]
        # Piecewise-linear blend between consecutive stops over [0, horizon].
        u = min(max(step / self.horizon, 0.0), 1.0) * (len(self._stops) - 1)
        i = min(int(u), len(self._stops) - 2)
        w = u - i
        return (1.0 - w) * self._stops[i] + w * self._stops[i + 1]
