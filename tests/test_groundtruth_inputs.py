"""Inputs that used to give a wrong ground truth with exit 0: each is now an error or a warning."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from robot.config import load_config
from robot.devices.sim.camera_model import CameraModel
from robot.devices.sim.render import OverheadRenderer
from shared.survey import DEFAULT_SURVEY, load_survey
from station.groundtruth.sources import ImageFolderFrames, SourceError, read_timestamps
from tests.conftest import station

N = 14


@pytest.fixture(scope="module")
def frames(tmp_path_factory: pytest.TempPathFactory) -> list[bytes]:
    cfg = load_config(None)
    cam = CameraModel.from_config(cfg.sim.camera, 1920, 1080)
    r = OverheadRenderer(
        cam,
        load_survey(DEFAULT_SURVEY),
        cfg.sim.robot,
        noise_sigma=2.0,
        exposure_ms=0.0,
        supersample=1,
        jpeg_quality=90,
        rng=np.random.default_rng(3),
    )
    return [r.render_jpeg((0.8 + 0.05 * k, 0.6 + 0.02 * k, 0.1 * k), (0.0, 0.0)) for k in range(N)]


def _folder(tmp: Path, frames: list[bytes], names: list[str] | None = None) -> Path:
    d = tmp / "frames"
    d.mkdir()
    for k, data in enumerate(frames):
        (d / (names[k] if names else f"frame{k}.jpg")).write_bytes(data)
    return d


def _gt(folder: Path, tmp: Path, *extra: str, survey: Path = DEFAULT_SURVEY) -> tuple[int, str]:
    r = station(
        "groundtruth",
        "--video",
        str(folder),
        "--survey",
        str(survey),
        "-o",
        str(tmp / "out.csv"),
        "--workers",
        "1",
        *extra,
        timeout=300,
    )
    assert "Traceback" not in r.stderr, r.stderr
    return r.returncode, r.stderr


def _last(stderr: str) -> str:
    return stderr.strip().splitlines()[-1]


def _csv(tmp: Path, text: str) -> Path:
    p = tmp / "times.csv"
    p.write_text(text)
    return p


def test_timestamps_in_the_wrong_unit_or_order_are_errors(tmp_path: Path) -> None:
    seconds_as_ns = _csv(tmp_path, "t_ns\n" + "".join(f"{k * 0.1:.1f}\n" for k in range(N)))
    with pytest.raises(SourceError, match=r"line 3: t_ns 0\.1 is not whole nanoseconds.*t_s"):
        read_timestamps(seconds_as_ns)
    whole_seconds_as_ns = _csv(tmp_path, "t_ns\n" + "".join(f"{k}\n" for k in range(N)))
    with pytest.raises(
        SourceError, match=r"frame period of 1e-09 s.*look like t_ms or t_s: rename"
    ):
        read_timestamps(whole_seconds_as_ns)
    ms_as_s = _csv(tmp_path, "t\n" + "".join(f"{k * 100}\n" for k in range(N)))
    with pytest.raises(SourceError, match=r"frame period of 100 s.*look like t_ms"):
        read_timestamps(ms_as_s)
    rows = [f"{k * 100_000_000}" for k in range(N)]
    rows[4], rows[5] = rows[5], rows[4]
    swapped = _csv(tmp_path, "t_ns\n" + "\n".join(rows) + "\n")
    with pytest.raises(SourceError, match=r"strictly increase, but do not on line\(s\) 7 \(line 7"):
        read_timestamps(swapped)
    step = [k * 0.1 - (5.0 if k >= 8 else 0.0) for k in range(N)]
    stepped = _csv(tmp_path, "t_s\n" + "".join(f"{v:.3f}\n" for v in step))
    with pytest.raises(SourceError, match=r"line 10 is -4\.9 s after line 9"):
        read_timestamps(stepped)
    ok = _csv(tmp_path, "t_ms,frame\n" + "".join(f"{k * 33.3:.1f},{k}\n" for k in range(N)))
    assert read_timestamps(ok)[2] == 66_600_000


def test_the_command_refuses_bad_timestamps_with_one_line(
    frames: list[bytes], tmp_path: Path
) -> None:
    folder = _folder(tmp_path, frames)
    times = _csv(tmp_path, "t_ns\n" + "".join(f"{k * 0.1:.1f}\n" for k in range(N)))
    code, err = _gt(folder, tmp_path, "--timestamps", str(times))
    assert code == 2
    assert _last(err) == (
        f"station: {times}: line 3: t_ns 0.1 is not whole nanoseconds: if the times are "
        "seconds, name the column t_s"
    )
    assert not (tmp_path / "out.csv").exists()


def test_frames_sort_naturally_and_fps_refuses_missing_frames(
    frames: list[bytes], tmp_path: Path
) -> None:
    folder = _folder(tmp_path, frames[:12], [f"frame{k}.jpg" for k in range(12)])
    src = ImageFolderFrames(folder, None, 10.0)
    assert [p.name for p in src.files][:3] == ["frame0.jpg", "frame1.jpg", "frame2.jpg"]
    assert src.files[10].name == "frame10.jpg"  # not after frame1.jpg as text sorts it
    (folder / "frame5.jpg").unlink()
    (folder / "frame6.jpg").unlink()
    code, err = _gt(folder, tmp_path, "--fps", "10")
    assert code == 2
    assert _last(err) == (
        f"station: {folder}: the frame numbers in the file names skip (2 frames missing, "
        "first between frame4.jpg and frame7.jpg), so --fps would give every later frame the "
        "wrong time: pass --timestamps with each frame's time"
    )


def test_damaged_frames_are_named_and_a_rejected_survey_needs_force(
    frames: list[bytes], tmp_path: Path
) -> None:
    folder = _folder(tmp_path, frames)
    (folder / "frame3.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    ok, buf = cv2.imencode(".jpg", np.zeros((1080, 1920), np.uint8))
    assert ok
    (folder / "frame9.jpg").write_bytes(buf.tobytes())
    survey = tmp_path / "survey.toml"
    # a marker id the dictionary does not have: `station survey check` rejects the file
    survey.write_text(
        DEFAULT_SURVEY.read_text()
        + "\n[[floor_markers]]\nid = 77\nsize = 0.10\ncenter = [1.5, 1.4]\n"
    )
    code, err = _gt(folder, tmp_path, "--fps", "10", survey=survey)
    assert code == 2
    assert re.fullmatch(
        rf"station: {re.escape(str(survey))}: floor_markers\[15\] \(id 77\): id 77 is not in "
        r"DICT_4X4_50 .*; fix the survey \(`station survey check .*` lists every problem\) or "
        r"pass --force",
        _last(err),
    )
    assert not (tmp_path / "out.csv").exists()
    code, err = _gt(folder, tmp_path, "--fps", "10", "--force", survey=survey)
    assert code == 0, err
    flat = " ".join(err.split())
    assert "--force: running on a survey with errors" in flat
    assert "1 frames could not be decoded (no pose for them): frame3.jpg" in flat
    assert "1 frames are blank (no pose for them): frame9.jpg" in flat
    rows = (tmp_path / "out.csv").read_text().splitlines()
    assert rows[4].split(",")[5] == "not_found" and len(rows) == N + 1


def test_a_wrong_robot_marker_id_says_which_ids_were_seen(
    frames: list[bytes], tmp_path: Path
) -> None:
    folder = _folder(tmp_path, frames)
    survey = tmp_path / "survey.toml"
    text = DEFAULT_SURVEY.read_text()
    assert "id = 42\n" in text
    survey.write_text(text.replace("id = 42\n", "id = 33\n", 1))
    code, err = _gt(folder, tmp_path, "--fps", "10", survey=survey)
    assert code == 2
    assert re.fullmatch(
        r"station: robot marker id 33 found in 0 of 14 frames; in the calibration frames the "
        rf"detector saw id 42 in 14 of 14; is robot_marker.id in {re.escape(str(survey))} 42 "
        r"rather than 33\?",
        _last(err),
    )
    assert not (tmp_path / "out.csv").exists()


def test_a_video_whose_fps_disagrees_is_refused(frames: list[bytes], tmp_path: Path) -> None:
    video = tmp_path / "run.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (1920, 1080), False)
    for data in frames[:5]:
        w.write(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE))
    w.release()
    code, err = _gt(video, tmp_path, "--fps", "10")
    assert code == 2
    assert _last(err) == (
        f"station: {video}: --fps 10 but the video says 30 fps (5 frames, 0.2 s): drop --fps, "
        "or pass --timestamps"
    )


def test_the_documented_timestamps_example_reads(tmp_path: Path) -> None:
    doc = (Path(__file__).parents[1] / "docs" / "groundtruth.md").read_text()
    block = doc.split("```csv\n", 1)[1].split("```", 1)[0]
    t = read_timestamps(_csv(tmp_path, block))
    assert len(t) >= 3 and (np.diff(t) > 0).all()


def test_nanoseconds_since_the_epoch_are_kept_exact(tmp_path: Path) -> None:
    t = [1_700_000_000_123_456_789 + k * 33_333_333 for k in range(5)]
    got = read_timestamps(_csv(tmp_path, "t_ns\n" + "".join(f"{v}\n" for v in t)))
    assert got.tolist() == t
