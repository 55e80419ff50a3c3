"""The drive arbiter: limits, ramps, e-stop latch, and the deadman on the real clock."""

from __future__ import annotations

import asyncio
import time

import pytest

from robot.arbiter import DriveArbiter, EStopped
from robot.config import DriveConfig
from robot.devices.base import Health


class RecordingMotors:
    """Motors that remember every set-point with the time it arrived."""

    name = "motors"

    def __init__(self) -> None:
        self.calls: list[tuple[int, float, float]] = []

    def set_tracks(self, left: float, right: float) -> None:
        self.calls.append((time.monotonic_ns(), left, right))

    def neutral(self) -> None:
        self.set_tracks(0.0, 0.0)

    def health(self) -> Health:
        return Health()

    def close(self) -> None:
        self.neutral()


def test_speed_limits_and_acceleration_ramp() -> None:
    cfg = DriveConfig(max_linear=0.5, max_angular=2.0, max_linear_accel=1.0, track_width=0.4)
    m = RecordingMotors()
    a = DriveArbiter(cfg, m, 0)
    a.command(3.0, 0.0, 0)  # far above the limit
    assert a.state().cmd_linear == 3.0
    for k in range(1, 101):
        a.update(k * 10_000_000)  # 10 ms steps
        if k * 10_000_000 < 400_000_000:
            a.command(3.0, 0.0, k * 10_000_000)
    s = a.state()
    assert s.linear <= 0.5 + 1e-12
    # 1 m/s^2: after 0.1 s the ramp is at 0.1 m/s, not at the limit
    b = DriveArbiter(cfg, RecordingMotors(), 0)
    b.command(0.5, 0.0, 0)
    b.command(0.5, 0.0, 100_000_000)
    assert abs(b.state().linear - 0.1) < 1e-9
    # mixing: pure rotation drives the tracks in opposite directions
    c = DriveArbiter(cfg, RecordingMotors(), 0)
    for k in range(1, 200):
        c.command(0.0, 5.0, k * 10_000_000)
    st = c.state()
    assert st.angular == 2.0
    assert abs(st.right - 0.4) < 1e-9 and abs(st.left + 0.4) < 1e-9


def test_estop_latches_until_release() -> None:
    m = RecordingMotors()
    a = DriveArbiter(DriveConfig(), m, 0)
    a.command(0.3, 0.0, 0)
    a.command(0.3, 0.0, 50_000_000)
    assert not a.stopped
    a.estop(60_000_000)
    assert a.stopped and m.calls[-1][1:] == (0.0, 0.0)
    with pytest.raises(EStopped):
        a.command(0.3, 0.0, 70_000_000)
    a.update(80_000_000)
    assert a.stopped and a.state().estop
    a.release(90_000_000)
    a.command(0.3, 0.0, 100_000_000)
    a.command(0.3, 0.0, 150_000_000)
    assert not a.stopped


async def _drive_then_go_silent(
    cfg: DriveConfig, m: RecordingMotors
) -> tuple[int, DriveArbiter, list[tuple[int, int]]]:
    """Command at 20 Hz for 0.5 s, then nothing; the arbiter loop as the daemon runs it.

    Returns the last command's time, the arbiter and the loop's (deadline, wake) pairs.
    """
    from robot.daemon import sleep_until_ns

    a = DriveArbiter(cfg, m, time.monotonic_ns())
    wakes: list[tuple[int, int]] = []

    async def loop() -> None:
        while True:
            deadline = a.next_deadline(time.monotonic_ns())
            await sleep_until_ns(deadline)
            wakes.append((deadline, time.monotonic_ns()))
            a.update(time.monotonic_ns())

    task = asyncio.create_task(loop())
    last_cmd = 0
    for _ in range(10):
        last_cmd = time.monotonic_ns()
        a.command(0.4, 0.5, last_cmd)
        await asyncio.sleep(0.05)
    await asyncio.sleep(1.0)
    task.cancel()
    return last_cmd, a, wakes


def test_deadman_stops_within_deadman_time_of_last_command() -> None:
    cfg = DriveConfig(deadman_s=0.5)
    m = RecordingMotors()
    last_cmd, a, wakes = asyncio.run(_drive_then_go_silent(cfg, m))
    after = [c for c in m.calls if c[0] > last_cmd]
    stop = next(c for c in after if c[1] == 0.0 and c[2] == 0.0)
    latency = (stop[0] - last_cmd) / 1e9
    # the arbiter asked to be woken no later than 0.5 s after the last command ...
    deadline, wake = next((d, w) for d, w in wakes if w <= stop[0] <= w + 5_000_000)
    assert deadline - last_cmd <= 0.5e9
    # ... and stopped the motors at that wake-up: within 0.5 s, give or take only
    # how late this (virtual) machine woke the process, which is measured, not assumed
    oversleep = (wake - deadline) / 1e9
    assert 0.45 < latency <= 0.5 + oversleep + 0.002, (latency, oversleep)
    # nothing moved the motors again after the stop
    assert all(c[1] == 0.0 and c[2] == 0.0 for c in after if c[0] >= stop[0])
    assert a.state().deadman and a.deadman_trips == 1


def test_track_limit_at_every_corner_and_through_every_ramp() -> None:
    """(0.5 m/s, 2.5 rad/s) on 0.36 m tracks mixes to 0.95 m/s: above the 0.8 m/s limit."""
    cfg = DriveConfig()  # the defaults the issue measured
    limit = 0.8
    corners = [
        (sv * cfg.max_linear, sw * cfg.max_angular) for sv in (-1, 0, 1) for sw in (-1, 0, 1)
    ]
    for start in corners:
        for target in corners:
            m = RecordingMotors()
            a = DriveArbiter(cfg, m, 0, max_track_speed=limit)
            t = 0
            for _ in range(150):  # reach ``start``, then ramp to ``target`` (axes ramp apart)
                t += 10_000_000
                a.command(*start, t)
            for _ in range(150):
                t += 10_000_000
                a.command(*target, t)
            peak = max(max(abs(left), abs(right)) for _t, left, right in m.calls)
            assert peak <= limit + 1e-9, (start, target, peak)
            if target != (0.0, 0.0):  # scaled along its curvature, not stopped
                s = a.state()
                assert max(abs(s.left), abs(s.right)) == pytest.approx(
                    min(limit, abs(target[0]) + 0.5 * cfg.track_width * abs(target[1]))
                )


def test_deadman_needs_a_stop_before_driving_again() -> None:
    from robot.arbiter import DeadmanStopped

    a = DriveArbiter(DriveConfig(deadman_s=0.5), RecordingMotors(), 0)
    a.command(0.3, 0.0, 0)
    a.update(600_000_000)
    assert a.state().deadman and a.stopped
    with pytest.raises(DeadmanStopped):
        a.command(0.3, 0.0, 610_000_000)  # the stale stream of a station that froze
    assert a.stopped
    a.stop(620_000_000)
    a.command(0.3, 0.0, 630_000_000)
    assert a.state().linear > 0
