"""Scripted driving: segments of (linear speed, angular speed, duration).

Built-in patterns are open loop, as a scripted run on a real robot is: on a
tracked robot the turns come out short (track slip), which is exactly what the
odometry comparison is about. Scripts are TOML files::

    # one table per segment, driven in order
    [[segments]]
    linear = 0.3     # m/s, positive forward
    angular = 0.0    # rad/s, positive counter-clockwise
    duration = 2.0   # s
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from shared.errors import UserError
from shared.textfile import read_user_text


@dataclass(frozen=True)
class Segment:
    linear: float
    angular: float
    duration: float


class ScriptError(UserError, ValueError):
    pass


def _square(side: float, speed: float, turn_rate: float, clockwise: bool) -> list[Segment]:
    turn = Segment(0.0, -turn_rate if clockwise else turn_rate, (math.pi / 2) / turn_rate)
    straight = Segment(speed, 0.0, side / speed)
    pause = Segment(0.0, 0.0, 0.5)
    return [straight, pause, turn, pause] * 4


def _figure_eight(radius: float, speed: float) -> list[Segment]:
    w = speed / radius
    lap = 2 * math.pi / w
    return [Segment(speed, w, lap), Segment(speed, -w, lap)]


#: name -> (segments, a start pose in the simulated arena that keeps the pattern inside)
PATTERNS: dict[str, tuple[list[Segment], tuple[float, float, float]]] = {
    "square": (_square(0.8, 0.3, 1.0, clockwise=False), (1.1, 0.35, 0.0)),
    # a left loop up, then a right loop; with the simulated slip neither closes and the
    # eight drifts left: from here it stays >= 0.25 m from the walls (x 0.79-2.22 m,
    # y 0.26-1.25 m measured)
    "figure8": (_figure_eight(0.3, 0.25), (1.85, 0.5, 0.0)),
    "umbmark_cw": (_square(0.9, 0.25, 0.8, clockwise=True), (1.05, 1.2, 0.0)),
    "umbmark_ccw": (_square(0.9, 0.25, 0.8, clockwise=False), (1.05, 0.3, 0.0)),
}


def pattern(name: str) -> list[Segment]:
    if name not in PATTERNS:
        raise ScriptError(f"unknown drive pattern {name!r} (one of {', '.join(PATTERNS)})")
    return PATTERNS[name][0]


def load_script(path: Path) -> list[Segment]:
    text = read_user_text(Path(path), "drive script", ScriptError)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScriptError(f"{path}: not valid TOML: {e}") from None
    raw = data.get("segments")
    if not isinstance(raw, list) or not raw:
        raise ScriptError(f"{path}: segments: expected one or more [[segments]] tables")
    out = []
    for i, seg in enumerate(raw):
        where = f"{path}: segments[{i}]"
        if not isinstance(seg, dict):
            raise ScriptError(f"{where}: expected a table")
        for key in seg:
            if key not in ("linear", "angular", "duration"):
                raise ScriptError(f"{where}.{key}: unknown key (linear, angular, duration)")
        vals = []
        for key in ("linear", "angular", "duration"):
            v = seg.get(key, 0.0)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ScriptError(f"{where}.{key}: expected a number, got {v!r}")
            vals.append(float(v))
        if vals[2] <= 0:
            raise ScriptError(f"{where}.duration: must be > 0 s, got {vals[2]}")
        out.append(Segment(*vals))
    return out


class SegmentPlayer:
    """The command (linear, angular) at time t since the start, looping over the segments."""

    def __init__(self, segments: list[Segment], loop: bool = True) -> None:
        if not segments:
            raise ScriptError("no segments to drive")
        self.segments = segments
        self.loop = loop
        self.total = sum(s.duration for s in segments)

    def command(self, t: float) -> tuple[float, float] | None:
        """None once a non-looping script has ended."""
        if t >= self.total:
            if not self.loop:
                return None
            t = math.fmod(t, self.total)
        for s in self.segments:
            if t < s.duration:
                return s.linear, s.angular
            t -= s.duration
        return 0.0, 0.0
