"""The live pose's one-slot mailbox: a pose slower than the camera skips frames, never queues."""

from __future__ import annotations

import threading
import time

from robot.devices.base import Frame
from robot.live_pose import LivePose
from shared.survey import parse_survey
from tests.conftest import wait_for

SURVEY = {
    "arena": {"width": 2.0, "height": 2.0},
    "robot_marker": {"id": 0, "size": 0.1, "height": 0.2},
}


class SlowPose(LivePose):
    """The real mailbox and worker, with a pose that takes 20 ms a frame (a Pi at 30 Hz)."""

    def __init__(self) -> None:
        super().__init__(parse_survey(SURVEY, "test"))
        self.seen: list[int] = []
        self.in_flight = 0
        self.max_in_flight = 0
        self._lock = threading.Lock()

    def _feed(self, frame: Frame) -> None:
        with self._lock:
            self.in_flight += 1
            self.max_in_flight = max(self.max_in_flight, self.in_flight)
        time.sleep(0.02)
        self.seen.append(frame.seq)
        with self._lock:
            self.in_flight -= 1


def test_newest_frame_replaces_an_unread_one() -> None:
    pose = SlowPose()
    try:
        for seq in range(300):  # far faster than the pose: 300 frames in a few ms
            pose.submit(Frame(t_ns=seq, seq=seq, width=4, height=4, jpeg=b"x" * 250_000))
        assert wait_for(lambda: pose.seen and pose.seen[-1] == 299, 5.0), pose.seen[-5:]
        time.sleep(0.1)
        # every frame was either processed or replaced in the mailbox: none waits anywhere else
        assert len(pose.seen) + pose.replaced == 300, (len(pose.seen), pose.replaced)
        assert len(pose.seen) < 30 and pose.seen == sorted(pose.seen)
        assert pose.max_in_flight == 1
    finally:
        pose.close()
