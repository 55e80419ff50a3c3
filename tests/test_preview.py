"""The camera preview: small, rate-bounded, off the sampler's path, over the real link."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from robot.devices.base import Frame
from robot.preview import PreviewSource, make_preview
from tests.conftest import RobotLink


def _frame(seq: int, width: int = 1920, height: int = 1080) -> Frame:
    img = np.zeros((height, width, 3), np.uint8)
    cv2.rectangle(img, (width // 4, height // 4), (width // 2, height // 2), (255, 255, 255), -1)
    ok, jpeg = cv2.imencode(".jpg", img)
    assert ok
    return Frame(t_ns=seq * 33_000_000, seq=seq, width=width, height=height, jpeg=jpeg.tobytes())


def test_preview_is_downscaled_and_keeps_the_picture() -> None:
    pic = make_preview(_frame(1), 480)
    assert pic is not None
    assert (pic.width, pic.height) == (480, 270)
    img = cv2.imdecode(np.frombuffer(pic.jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (270, 480)
    # the white rectangle is where it was, at a quarter of the size
    assert img[100, 180] > 200 and img[30, 30] < 50


def test_preview_of_an_undecodable_frame_is_none() -> None:
    broken = Frame(t_ns=0, seq=0, width=1920, height=1080, jpeg=b"\xff\xd8 not a jpeg")
    assert make_preview(broken, 480) is None


def test_new_pictures_are_bounded_by_the_rate_whatever_is_asked() -> None:
    now = [0]
    frames = iter(range(1, 10_000))
    src = PreviewSource(lambda: _frame(next(frames)), lambda: now[0], max_hz=5.0)
    seqs = set()
    for _ in range(100):  # 100 requests over one second: 10 ms apart
        for width in (480, 320):  # a narrower ask inside the period shrinks the last picture
            pic = src.get(width)
            assert pic is not None and pic.width <= width
            seqs.add(pic.seq)
        now[0] += 10_000_000
    assert src.made == 5
    assert len(seqs) == 5


def test_no_camera_frame_means_no_preview() -> None:
    src = PreviewSource(lambda: None, lambda: 0)
    assert src.get(480) is None


def test_preview_over_the_link(tmp_path: Path) -> None:
    from station.client import RobotError

    link = RobotLink(tmp_path)
    try:
        with link.client() as client:  # type: ignore[attr-defined]
            deadline = time.monotonic() + 20
            while True:
                try:
                    res = client.call("preview", max_width=320)
                    break
                except RobotError as e:
                    assert e.code == "no_frame"
                    assert time.monotonic() < deadline, "the camera never gave a frame"
                    time.sleep(0.2)
            img = cv2.imdecode(np.frombuffer(res["jpeg"], np.uint8), cv2.IMREAD_COLOR)
            assert img.shape[1] == res["width"] <= 320 and img.shape[0] == res["height"]
            assert res["seq"] >= 0 and res["t_ns"] > 0
            with pytest.raises(RobotError) as err:
                client.call("preview", max_width=0)
            assert err.value.code == "invalid_args"
    finally:
        link.stop()


def test_preview_without_a_camera_says_no_frame(tmp_path: Path, nocam_config: Path) -> None:
    from station.client import RobotError

    link = RobotLink(tmp_path, ("--config", str(nocam_config)))
    try:
        with link.client() as client:  # type: ignore[attr-defined]
            with pytest.raises(RobotError) as err:
                client.call("preview")
            assert err.value.code == "no_frame"
            assert client.call("status")["session"]["state"] == "idle"
    finally:
        link.stop()
