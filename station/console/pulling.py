"""A pull started from the page: ``station.pull`` in a worker thread, progress back on the loop.

The download is the same pipelined, resumable, verified one as ``station
pull``, on its own connection (its chunk replies must not mix with the
console's drive traffic), into the station's data folder.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from station.client import RobotClient
from station.config import StationConfig
from station.pull import PullResult, pull_session

#: Progress messages to the pages at most this often (a chunk can take a millisecond).
PROGRESS_S = 0.1


async def pull_in_thread(
    cfg: StationConfig, insecure: bool, session_id: str, progress: Callable[[int, int], None]
) -> PullResult:
    loop = asyncio.get_running_loop()
    last = [0.0]

    def report(done: int, total: int) -> None:
        now = loop.time()
        if done == total or now - last[0] >= PROGRESS_S:
            last[0] = now
            loop.call_soon_threadsafe(progress, done, total)

    def run() -> PullResult:
        with RobotClient(cfg, insecure=insecure) as client:
            return pull_session(client, session_id, cfg.data_path, progress=report)

    return await asyncio.to_thread(run)
