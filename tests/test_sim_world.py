"""The simulated world's physics and pose history (what the simulated sensors read)."""

from __future__ import annotations

import numpy as np

from robot.config import SimConfig
from robot.devices.sim.world import World

START_NS = 1_000_000_000
STEP_NS = 5_000_000  # 200 Hz physics


def _drive(world: World, cuts: list[int]) -> np.ndarray:
    """Set-points every 50 ms for 20 s, the world advanced at the given step counts."""
    rng = np.random.default_rng(5)
    t = START_NS
    stops = iter(sorted(cuts))
    nxt = next(stops, None)
    for k in range(400):
        t = START_NS + k * 50_000_000
        world.set_tracks(t, float(rng.uniform(-0.6, 0.6)), float(rng.uniform(-0.6, 0.6)))
        while nxt is not None and START_NS + nxt * STEP_NS <= t:
            world.advance_to(START_NS + nxt * STEP_NS)
            nxt = next(stops, None)
    world.advance_to(t)
    return world.poses_at(t - 1_000_000_000 + np.arange(360, dtype=np.int64) * 2_777_777)


def test_the_same_steps_however_the_world_is_advanced() -> None:
    """Blocks of any length (a sensor may look at any time) give the same poses, to the bit."""
    a = _drive(World(SimConfig(), START_NS), [])
    b = _drive(World(SimConfig(), START_NS), [1, 2, 3, 7, 500, 501, 1234, 2000, 3999])
    assert a.shape == (360, 3) and np.array_equal(a, b)


def test_poses_outside_the_kept_history_hold_its_ends() -> None:
    """A LiDAR revolution long past (a daemon that polls late) gets the oldest kept pose."""
    world = World(SimConfig(), START_NS)
    world.set_tracks(START_NS, 0.3, 0.4)
    world.advance_to(START_NS + 20_000_000_000)  # 20 s: the history keeps the last few
    old = world.poses_at(START_NS + np.arange(360, dtype=np.int64) * 100_000)
    assert old.shape == (360, 3) and np.isfinite(old).all()
    assert (old == old[0]).all()  # all held at the first kept row
    late = world.poses_at(START_NS + 30_000_000_000 + np.arange(3, dtype=np.int64))
    assert np.isfinite(late).all()
