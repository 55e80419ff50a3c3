"""Ticks stay locked to the camera when its delivery delay changes (a stale phase lost every frame).

Found by the hour-long soak on a loaded machine: the simulated camera's first
frames came 120 ms late, the offset measured then was kept, and when frames
later came 30 ms after capture every tick rejected them as belonging to a
later tick: whole sessions without a picture, every record marked late.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

from robot.clock import MonotonicClock
from robot.config import load_config
from robot.daemon import Daemon
from robot.frame_phase import RELOCK_TICKS, FramePhase
from robot.rig import build_rig
from shared.session import SessionReader

MS = 1_000_000
PERIOD = 100 * MS


def test_the_offset_is_relocked_only_after_several_ticks_off() -> None:
    phase = FramePhase(offset_ns=120 * MS, period_ns=PERIOD)
    # newest frames within a quarter period of the offset: nothing changes
    for k in range(20):
        assert phase.observe(k * PERIOD, k * PERIOD - 130 * MS) is None
    # one tick off (a hiccup) then back: still nothing
    assert phase.observe(20 * PERIOD, 20 * PERIOD - 30 * MS) is None
    assert phase.observe(21 * PERIOD, 21 * PERIOD - 118 * MS) is None
    assert phase.offset_ns == 120 * MS and phase.relocks == 0
    # the delay drops to ~33 ms for good: re-locked after RELOCK_TICKS ticks, to their median
    ages = [31, 35, 33, 34, 32]
    results = [
        phase.observe((30 + i) * PERIOD, (30 + i) * PERIOD - age * MS)
        for i, age in enumerate(ages[:RELOCK_TICKS])
    ]
    assert results[:-1] == [None] * (RELOCK_TICKS - 1)
    assert results[-1] == 120 * MS
    assert phase.offset_ns == 33 * MS and phase.relocks == 1
    assert phase.expected(50 * PERIOD) == 50 * PERIOD - 33 * MS


def test_a_session_keeps_its_frames_when_the_camera_delay_drops(tmp_path: Path) -> None:
    """A real daemon (in process, simulated rig): the camera's delay goes from 150 ms to 30 ms."""
    cfg = load_config(
        None,
        overrides={
            "state_dir": str(tmp_path),
            "devices": {"camera": {"width": 320, "height": 240}, "lidar": {"backend": "none"}},
        },
    )
    rig = build_rig(cfg, MonotonicClock())
    camera = rig.camera
    assert camera is not None
    camera._latency_ns = 150 * MS  # type: ignore[attr-defined]
    daemon = Daemon(cfg, rig)

    async def faster_camera() -> None:
        await asyncio.sleep(1.5)
        camera._latency_ns = 30 * MS  # type: ignore[attr-defined]

    asyncio.run(daemon.run(record_label="phase", duration_s=5.0, extra=[faster_camera]))
    (session,) = (tmp_path / "sessions").iterdir()
    records = SessionReader(session).records()
    times = [r.t_ns for r in records]
    assert times == sorted(times) and len(set(times)) == len(times)
    tail = records[len(records) // 2 :]  # from about 2.5 s: well after the change and re-lock
    with_frame = sum(r.camera is not None for r in tail)
    assert with_frame >= 0.8 * len(tail), f"{with_frame} of {len(tail)} late records had a frame"
