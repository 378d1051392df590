"""Environmental conditions: 7 weathers x 3 daylights, of which the suite uses 16 (as LangAuto).

A :class:`Condition` is a pure description; :mod:`sim.sensors.cameras` turns it into a look (sky and
ground palette, darkness, fog density, rain streaks, wet sheen).
"""

from __future__ import annotations

from dataclasses import dataclass

WEATHERS = ("Clear", "Cloudy", "Wet", "MidRain", "WetCloudy", "HardRain", "SoftRain")
DAYLIGHTS = ("Noon", "Sunset", "Night")

# Per-weather look parameters: (cloudiness 0..1, rain intensity 0..1, wetness 0..1, fog density
# [1/m]). Fog density is the extinction coefficient of exponential fog: alpha = 1 - exp(-k*z).
_WEATHER_LOOK: dict[str, tuple[float, float, float, float]] = {
    "Clear": (0.0, 0.0, 0.0, 0.002),
    "Cloudy": (0.8, 0.0, 0.0, 0.006),
    "Wet": (0.2, 0.0, 0.8, 0.004),
    "MidRain": (0.7, 0.5, 0.9, 0.012),
    "WetCloudy": (0.8, 0.0, 0.9, 0.008),
    "HardRain": (1.0, 1.0, 1.0, 0.022),
    "SoftRain": (0.6, 0.25, 0.6, 0.008),
}


@dataclass(frozen=True)
class Condition:
    """One weather and daylight combination."""

    weather: str
    """One of :data:`WEATHERS`."""
    daylight: str
    """One of :data:`DAYLIGHTS`."""

    def __post_init__(self) -> None:
        if self.weather not in WEATHERS:
            raise ValueError(f"unknown weather {self.weather!r}; known: {', '.join(WEATHERS)}")
        if self.daylight not in DAYLIGHTS:
            raise ValueError(f"unknown daylight {self.daylight!r}; known: {', '.join(DAYLIGHTS)}")

    @property
    def name(self) -> str:
        """``WeatherDaylight``, e.g. ``HardRainNight`` (CARLA preset style)."""
        return f"{self.weather}{self.daylight}"

    @property
    def cloudiness(self) -> float:
        return _WEATHER_LOOK[self.weather][0]

    @property
    def rain(self) -> float:
        return _WEATHER_LOOK[self.weather][1]

    @property
    def wetness(self) -> float:
        return _WEATHER_LOOK[self.weather][2]

    @property
    def fog_density(self) -> float:
        k = _WEATHER_LOOK[self.weather][3]
        return k * (1.6 if self.daylight == "Night" else 1.0)


# The 16 conditions of the suite: all 7 weathers at noon, 5 at sunset and 4 at night.
CONDITIONS: tuple[Condition, ...] = tuple(
    [Condition(w, "Noon") for w in WEATHERS]
    + [Condition(w, "Sunset") for w in ("Clear", "Cloudy", "Wet", "MidRain", "SoftRain")]
    + [Condition(w, "Night") for w in ("Clear", "WetCloudy", "HardRain", "SoftRain")]
)
assert len(CONDITIONS) == 16


def condition_by_name(name: str) -> Condition:
    """Look up one of the 16 suite conditions by its name (e.g. ``ClearNoon``)."""
    for c in CONDITIONS:
        if c.name.lower() == name.lower():
            return c
    raise ValueError(f"unknown condition {name!r}; known: {', '.join(c.name for c in CONDITIONS)}")
