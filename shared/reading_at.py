"""A stream's reading at a given time, as the robot's sampler takes it for a record.

One rule for the robot (the lockstep sampler) and for the station (a ROS bag
imported as a session), so that an imported session's records carry the
readings the robot would have recorded.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

#: The farthest a record's reading may be from a raw sample (a lost device's last value
#: is not a reading of a later time). Far above a stream's sample period (5 ms at 200 Hz)
#: and a VM's scheduling stalls (< 0.1 s), far below what a human would call "still live".
MAX_HOLD_NS = 250_000_000


def reading_at(
    ts: npt.NDArray[np.int64], vs: Any, t: int, max_hold_ns: int = MAX_HOLD_NS
) -> tuple[int, list[float]] | None:
    """(capture time of the raw sample nearest t, the value interpolated at t), or None.

    ``ts`` ascending capture times, ``vs`` their values (rows). Between two samples the
    value is interpolated; before the first or after the last it is held, but only
    from a sample within ``max_hold_ns`` of t.
    """
    if len(ts) == 0:
        return None
    i = int(np.searchsorted(ts, t, side="left"))
    if i == 0 or i >= len(ts):
        j = 0 if i == 0 else len(ts) - 1
        if abs(int(ts[j]) - t) > max_hold_ns:
            return None
        return int(ts[j]), vs[j].tolist()
    t0, t1 = int(ts[i - 1]), int(ts[i])
    f = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
    value = vs[i - 1] + f * (vs[i] - vs[i - 1])
    return (t0 if t - t0 <= t1 - t else t1), value.tolist()
