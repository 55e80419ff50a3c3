"""The drive arbiter: the only way to the motors.

Commands (linear m/s, angular rad/s) are clamped to the speed limits, ramped
by the acceleration limits, mixed into track speeds and sent to the motors.
No fresh command for ``deadman_s`` means stop, at once (no ramp): a robot whose
station has died must not coast. After a deadman stop, motion resumes only on
a new command sequence: drive commands are refused (``DeadmanStopped``) until
a stop (or a zero drive) comes first, so a station that froze and woke up
again cannot restart the motors from its stale key state. An e-stop latches
until ``release``. With ``max_track_speed``, a (linear, angular) pair whose
mix would drive a track faster is scaled down along its own curvature, so the
limit holds at every corner of the (linear, angular) envelope.

The arbiter is stepped by whoever owns the time: the daemon's asyncio loop
(``next_deadline`` says when it must be woken, so the deadman fires on time
rather than on the next 50 Hz tick) or the offline simulation's virtual loop.
"""

from __future__ import annotations

from dataclasses import dataclass

from robot.config import DriveConfig
from robot.devices.base import Motors
from shared.errors import UserError
from shared.records import DriveState

#: The deadman timer fires this much early to absorb the event loop's wake-up
#: latency, so the motors are stopped no later than deadman_s after the last command.
DEADMAN_SLACK_NS = 5_000_000


class EStopped(UserError, RuntimeError):
    pass


class DeadmanStopped(UserError, RuntimeError):
    """A drive command after a deadman stop, before the stop that starts a new sequence."""


@dataclass
class _Cmd:
    linear: float = 0.0
    angular: float = 0.0


def _clamp(v: float, limit: float) -> float:
    return max(-limit, min(limit, v))


def _approach(current: float, target: float, max_step: float) -> float:
    if target > current:
        return min(target, current + max_step)
    return max(target, current - max_step)


class DriveArbiter:
    def __init__(
        self,
        cfg: DriveConfig,
        motors: Motors,
        now_ns: int,
        *,
        max_track_speed: float | None = None,
    ) -> None:
        self.cfg = cfg
        self.motors = motors
        self.max_track_speed = max_track_speed
        self._period_ns = round(1e9 / cfg.update_hz)
        self._deadman_ns = round(cfg.deadman_s * 1e9)
        self._requested = _Cmd()
        self._target = _Cmd()
        self._current = _Cmd()
        self._left = self._right = 0.0
        self._last_cmd_ns: int | None = None
        self._last_update_ns = now_ns
        self._last_set_ns = now_ns
        self.estopped = False
        self.deadman_tripped = False
        self.deadman_trips = 0
        self.rearm_needed = False
        self.motors.neutral()

    # -- inputs ---------------------------------------------------------------

    def command(self, linear: float, angular: float, now_ns: int) -> None:
        """A drive command; applied at once (no waiting for the next update)."""
        if self.estopped:
            raise EStopped("e-stop is latched: release it first")
        if linear == 0.0 and angular == 0.0:
            self.rearm_needed = False
        elif self.rearm_needed:
            raise DeadmanStopped(
                "the deadman stopped the robot: send a stop, then drive again (a fresh key press)"
            )
        self._requested = _Cmd(linear, angular)
        self._target = self._within_tracks(
            _Cmd(_clamp(linear, self.cfg.max_linear), _clamp(angular, self.cfg.max_angular))
        )
        self._last_cmd_ns = now_ns
        self.deadman_tripped = False
        self.update(now_ns)

    def stop(self, now_ns: int) -> None:
        """Ramp down to standstill (a normal stop); it also starts a new command sequence."""
        self.rearm_needed = False
        self._requested = _Cmd()
        self._target = _Cmd()
        self._last_cmd_ns = now_ns
        self.update(now_ns)

    def estop(self, now_ns: int) -> None:
        self.estopped = True
        self._halt(now_ns)

    def release(self, now_ns: int) -> None:
        self.estopped = False
        self._last_cmd_ns = None
        self._last_update_ns = now_ns

    # -- time -------------------------------------------------------------------

    def next_deadline(self, now_ns: int) -> int:
        """When update() must next run: the next control period, or the deadman."""
        t = self._last_update_ns + self._period_ns
        if self._last_cmd_ns is not None and not self.deadman_tripped and self._moving():
            t = min(t, self._last_cmd_ns + self._deadman_ns - DEADMAN_SLACK_NS)
        return max(t, now_ns)

    def _moving(self) -> bool:
        t, c = self._target, self._current
        return any(v != 0.0 for v in (t.linear, t.angular, c.linear, c.angular))

    def update(self, now_ns: int) -> None:
        if self.estopped:
            self._halt(now_ns)
            return
        if (
            self._last_cmd_ns is not None
            and now_ns - self._last_cmd_ns >= self._deadman_ns - DEADMAN_SLACK_NS
            and self._moving()
        ):
            self.deadman_tripped = True
            self.deadman_trips += 1
            self.rearm_needed = True
            self._halt(now_ns)
            return
        dt = max(0.0, (now_ns - self._last_update_ns) / 1e9)
        self._last_update_ns = now_ns
        c = self.cfg
        # each axis ramps on its own, so a point between two safe ones may not be safe
        self._current = self._within_tracks(
            _Cmd(
                _approach(self._current.linear, self._target.linear, c.max_linear_accel * dt),
                _approach(self._current.angular, self._target.angular, c.max_angular_accel * dt),
            )
        )
        half = 0.5 * c.track_width * self._current.angular
        self._set(self._current.linear - half, self._current.linear + half, now_ns)

    def _within_tracks(self, cmd: _Cmd) -> _Cmd:
        """``cmd`` scaled down (same curvature) so that neither track exceeds its limit."""
        if self.max_track_speed is None:
            return cmd
        fastest = abs(cmd.linear) + 0.5 * self.cfg.track_width * abs(cmd.angular)
        if fastest <= self.max_track_speed:
            return cmd
        k = self.max_track_speed / fastest
        return _Cmd(cmd.linear * k, cmd.angular * k)

    def _halt(self, now_ns: int) -> None:
        self._requested = _Cmd()
        self._target = _Cmd()
        self._current = _Cmd()
        self._last_update_ns = now_ns
        self.motors.neutral()
        self._left = self._right = 0.0
        self._last_set_ns = now_ns

    def _set(self, left: float, right: float, now_ns: int) -> None:
        self.motors.set_tracks(left, right)
        self._left, self._right = left, right
        self._last_set_ns = now_ns

    # -- state --------------------------------------------------------------------

    @property
    def stopped(self) -> bool:
        return self._left == 0.0 and self._right == 0.0

    def state(self) -> DriveState:
        return DriveState(
            t_ns=self._last_set_ns,
            cmd_linear=self._requested.linear,
            cmd_angular=self._requested.angular,
            linear=self._current.linear,
            angular=self._current.angular,
            left=self._left,
            right=self._right,
            estop=self.estopped,
            deadman=self.deadman_tripped,
        )
