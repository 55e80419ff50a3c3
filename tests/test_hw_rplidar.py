"""The RPLIDAR: protocol, revolution assembly, and the driver over a real pty (emulated A1)."""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from robot.devices.base import Scan
from robot.devices.rplidar import protocol as P
from robot.devices.rplidar.driver import Revolutions, Rplidar
from robot.devices.rplidar.emulator import A1_INFO, RplidarEmulator
from shared.session import SessionReader
from station.lidar.scans import session_scans
from tests.conftest import StallProbe, robotd, wait_for

#: every byte fails the node's sync check (S == !S), so the resync path is deterministic
GARBAGE = b"\xff\x00\x33\xcc\x13\x37\x00\xff\x0f"
BYTE_NS = 10 * 1e9 / 115200


class Collect:
    """Drains a driver into a list, as the sampler would."""

    def __init__(self, dev: Rplidar) -> None:
        self.dev = dev
        self.scans: list[Scan] = []

    def poll(self) -> int:
        self.scans += self.dev.read()
        return len(self.scans)

    def until(self, n: int, timeout: float = 5.0) -> bool:
        return wait_for(lambda: self.poll() >= n, timeout)


def assert_matches_room(emu: RplidarEmulator, scans: list[Scan]) -> None:
    """Every beam with a return lies on the emulated room's walls, within the quantisation
    (1/64 deg in angle, 1/4 mm in range)."""
    for s in scans:
        ok = s.ranges > 0
        expected = np.array([emu.room.range_at(a) for a in s.angles[ok]])
        assert np.abs(s.ranges[ok] - expected).max() < 0.003


# -- protocol ---------------------------------------------------------------------------------


def test_requests_and_descriptors_are_the_documented_bytes() -> None:
    assert P.request(P.CMD_GET_INFO) == b"\xa5\x50"
    assert P.request(P.CMD_SCAN) == b"\xa5\x20"
    # A5 F0 02 94 02 and the XOR of those: the A2's "motor at 660" request
    assert P.motor_pwm_request(660) == b"\xa5\xf0\x02\x94\x02\xc1"
    with pytest.raises(ValueError):
        P.request(P.CMD_STOP, b"\x01")
    assert P.Descriptor(5, P.MODE_MULTI, P.ANS_MEASUREMENT).encode() == P.SCAN_DESCRIPTOR
    assert bytes.fromhex("a55a0500004081") == P.SCAN_DESCRIPTOR
    info = P.Descriptor(20, P.MODE_SINGLE, P.ANS_DEVINFO).encode()
    assert info == bytes.fromhex("a55a1400000004")
    assert P.Descriptor.decode(info) == P.Descriptor(20, 0, 4)
    with pytest.raises(P.RplidarProtocolError):
        P.Descriptor.decode(b"\xa5\x5b\x14\x00\x00\x00\x04")
    assert P.find_descriptor(b"RP LIDAR\r\n\xa5\x5a") == 10


def test_info_and_health_layouts() -> None:
    raw = bytes([0x18, 29, 1, 7]) + bytes(range(16))
    info = P.DeviceInfo.decode(raw)
    assert (info.model, info.firmware, info.hardware) == (0x18, "1.29", 7)
    assert info.family == "A1" and not info.has_motor_pwm
    assert info.encode() == raw
    assert P.DeviceInfo.decode(bytes([0x2C, 0, 1, 5]) + bytes(16)).has_motor_pwm  # an A2
    h = P.DeviceHealth.decode(b"\x02\x34\x12")
    assert (h.status, h.error_code, h.name) == (2, 0x1234, "error")


def test_node_layout_and_check_bits() -> None:
    node = P.Node(start=True, quality=15, angle_q6=90 * 64, distance_q2=4000)
    raw = node.encode()
    # quality 15 << 2 | !S=0 << 1 | S=1; angle 5760 << 1 | C; 4000 quarter-millimetres
    assert raw == b"\x3d\x01\x2d\xa0\x0f"
    assert P.node_error(raw) is None
    back = P.decode_node(raw)
    assert back == node and back.angle_deg == 90.0 and back.distance_m == 1.0
    assert P.node_error(node.encode(check_bit=0)) == "check"
    assert P.node_error(node.encode(inverse_ok=False)) == "sync"
    too_far = bytearray(raw)
    too_far[2] = 200  # angle above 360 deg
    assert P.node_error(too_far) == "angle"


def nodes_bytes(n: int, start_angle: int = 0, first_start: bool = False) -> list[bytes]:
    return [
        P.Node(first_start and i == 0, 20, (start_angle + 64 * i) % P.ANGLE_FULL_Q6, 1000 + i)
        .encode()
        for i in range(n)
    ]  # fmt: skip


def test_stream_splits_nodes_across_reads_and_resyncs_after_garbage() -> None:
    s = P.NodeStream()
    raw = b"".join(nodes_bytes(8))
    got = s.feed(raw[:7])  # one node and two bytes of the next
    assert [(n.distance_q2, end) for n, end in got] == [(1000, 4)]
    assert s.pending == 2
    got = s.feed(raw[7:20])
    assert [(n.distance_q2, end) for n, end in got] == [(1001, 2), (1002, 7), (1003, 12)]
    got = s.feed(GARBAGE + raw[20:])
    assert [n.distance_q2 for n, _ in got] == [1004, 1005, 1006, 1007]
    assert (s.garbage_bytes, s.resyncs, s.bad_nodes) == (len(GARBAGE), 1, 0)
    assert s.locked and s.pending == 0


def test_stream_skips_a_corrupted_node_and_drops_a_partial_one() -> None:
    s = P.NodeStream()
    good = nodes_bytes(6)
    bad = bytearray(good[2])
    bad[1] &= 0xFE  # check bit off
    got = s.feed(b"".join([*good[:2], bytes(bad), *good[3:]]))
    assert [n.distance_q2 for n, _ in got] == [1000, 1001, 1003, 1004, 1005]
    assert (s.bad_nodes, s.garbage_bytes, s.resyncs) == (1, 0, 0)
    assert s.feed(good[0][:3]) == []
    assert s.flush() == 3
    assert s.partial_nodes == 1 and s.pending == 0


def test_command_parser_checks_payload_checksums() -> None:
    c = P.CommandParser()
    bad = bytearray(P.motor_pwm_request(500))
    bad[-1] ^= 1
    cmds = c.feed(b"\x00\x11" + P.request(P.CMD_STOP) + bytes(bad) + P.motor_pwm_request(0))
    assert [(x.cmd, x.payload) for x in cmds] == [(0x25, b""), (0xF0, b"\x00\x00")]
    assert (c.bad_bytes, c.bad_checksums) == (2, 1)


# -- revolutions and capture times (the receive path without a port) --------------------------


def test_revolutions_angles_times_and_tears() -> None:
    r = Revolutions(max_step_q6=130 * 64)
    t = 0
    out = []
    for k in range(3 * 4 + 1):  # three revolutions of four nodes, then the next start
        i = k % 4
        node = P.Node(i == 0, 10, i * 90 * 64, 4 * (1000 + k))  # 0, 90, 180, 270 deg clockwise
        t += 1_000_000
        s = r.add(node, t)
        if s is not None:
            out.append(s)
    assert len(out) == 3
    s = out[0]
    assert (s.t_start_ns, s.t_end_ns) == (1_000_000, 4_000_000)
    # clockwise 0, 90, 180, 270 deg are counter-clockwise 0, 270, 180, 90 deg
    assert np.allclose(s.angles, np.radians([0, 270, 180, 90]))
    assert np.allclose(out[1].ranges, [1.004, 1.005, 1.006, 1.007])
    # nodes lost mid-revolution (the angle jumps) tear it; the next start begins a new one
    r.add(P.Node(False, 10, 90 * 64, 4000), t + 1_000_000)
    r.add(P.Node(False, 10, 300 * 64, 4000), t + 2_000_000)
    assert r.torn == 1
    # a lost start node: a full turn still ends the revolution; jitter round 0 deg does not
    t += 101_000_000
    got = []
    for i, deg in enumerate([0.5, 359.8, 1.0, 60, 120, 180, 240, 300, 60, 120]):  # 0 (S) lost
        t += 1_000_000
        got.append(r.add(P.Node(i == 0, 10, round(deg * 64), 4000), t))
    assert [s is not None for s in got] == [False] * 8 + [True, False]
    s2 = got[8]
    assert s2 is not None and len(s2.angles) == 8 and r.missed_starts == 1


def test_capture_times_are_corrected_by_the_transmission_time(tmp_path: Path) -> None:
    dev = Rplidar(str(tmp_path / "unused"), start=False)
    rx = 10_000_000_000
    dev.feed(b"".join(nodes_bytes(10, first_start=True)), rx)
    dev.feed(b"".join(nodes_bytes(1, first_start=True)), rx + 5_000_000)
    (scan,) = dev.read()
    assert len(scan.angles) == 10
    # the last node's last byte arrived at rx; the first node's 45 bytes earlier
    assert scan.t_end_ns == rx
    assert scan.t_start_ns == rx - int(45 * BYTE_NS)


# -- the driver over a pty ----------------------------------------------------------------------


@pytest.fixture
def emu(tmp_path: Path) -> Iterator[RplidarEmulator]:
    e = RplidarEmulator(tmp_path / "ttyLIDAR").start()
    yield e
    e.close()


def make_driver(emu: RplidarEmulator, **kw: object) -> Rplidar:
    opts: dict[str, object] = dict(
        rate_hz=emu.rate_hz, spinup_s=0.0, reconnect_s=0.05, retry_s=0.1, reset_wait_s=0.05
    )
    opts.update(kw)
    return Rplidar(emu.path, **opts)  # type: ignore[arg-type]


@pytest.fixture
def lidar(emu: RplidarEmulator) -> Iterator[Rplidar]:
    dev = make_driver(emu)
    yield dev
    dev.close()


def test_info_and_health_are_asked_before_the_scan(emu: RplidarEmulator, lidar: Rplidar) -> None:
    got = Collect(lidar)
    assert got.until(2)
    assert lidar.info == A1_INFO
    assert lidar.device_health == P.DeviceHealth(0, 0)
    assert emu.commands[:4] == [P.CMD_STOP, P.CMD_GET_INFO, P.CMD_GET_HEALTH, P.CMD_SCAN]
    assert emu.pwm == []  # an A1: the motor runs from DTR, not from SET_MOTOR_PWM
    assert not lidar.modem_lines  # a pty: setting DTR failed, and was not an error
    assert lidar.found and lidar.health().state == "ok", lidar.health()


def test_streaming_gives_whole_revolutions_of_the_room(
    emu: RplidarEmulator, lidar: Rplidar
) -> None:
    got = Collect(lidar)
    assert got.until(1)
    first = len(got.scans)
    t0 = time.monotonic()
    assert got.until(first + 8)
    scans = got.scans[first:]
    n = emu.nodes_per_rev
    assert n == 364  # 2000 nodes/s at 5.5 rev/s
    assert all(len(s.angles) == n for s in scans)
    assert 0.8 * emu.rate_hz < (len(scans) - 1) / (time.monotonic() - t0) < 1.3 * emu.rate_hz
    assert abs(lidar.rate_hz() - emu.rate_hz) < 0.5
    assert_matches_room(emu, scans)
    s = scans[0]
    # counter-clockwise: the left wall (2.0 m) is at +90 deg, the right one (0.8 m) at -90
    left = np.argmin(np.abs(np.angle(np.exp(1j * (s.angles - math.pi / 2)))))
    right = np.argmin(np.abs(np.angle(np.exp(1j * (s.angles + math.pi / 2)))))
    assert abs(s.ranges[left] - 2.0) < 0.01 and abs(s.ranges[right] - 0.8) < 0.01
    # the head turns clockwise: in capture order the counter-clockwise angles go down
    steps = np.angle(np.exp(1j * np.diff(s.angles)))
    assert np.all(steps < 0) and abs(steps.mean() + 2 * math.pi / n) < 1e-3
    # every 37th node has no return, as the emulator sends it
    assert 0 < np.count_nonzero(s.ranges == 0) <= n // 37 + 1
    assert lidar.stats.errors == 0 and lidar.health().state == "ok"


def test_capture_times_follow_the_revolutions(emu: RplidarEmulator, lidar: Rplidar) -> None:
    got = Collect(lidar)
    with StallProbe() as probe:
        assert got.until(8)
    scans = got.scans[1:]
    period = 1e9 / emu.rate_hz
    for a, b in itertools.pairwise(scans):
        assert a.t_start_ns < a.t_end_ns < b.t_start_ns
    # the spacing is the emulator's rate (its median: the emulator's own thread may be
    # stalled by the VM for a revolution; each one is held against its truth below)
    spacing = np.diff([s.t_start_ns for s in scans])
    assert abs(float(np.median(spacing)) - period) < 0.02 * period
    for s in scans:
        # each revolution against what the emulator measured when (the same host clock)
        truth = min(emu.revolutions, key=lambda r: abs(r.t_first_ns - s.t_start_ns))
        assert truth.nodes == len(s.angles)
        # 15 ms, plus how late this VM woke processes meanwhile (measured, not assumed)
        allowed = 15e6 + probe.max_late_s * 1e9
        assert abs(s.t_start_ns - truth.t_first_ns) < allowed
        assert abs(s.t_end_ns - truth.t_last_ns) < allowed
        duration = (len(s.angles) - 1) / emu.sample_hz * 1e9
        assert abs((s.t_end_ns - s.t_start_ns) - duration) < 0.1 * duration


def test_garbage_and_bad_check_bits_are_counted_and_skipped(
    emu: RplidarEmulator, lidar: Rplidar
) -> None:
    got = Collect(lidar)
    assert got.until(2)
    emu.inject(GARBAGE)
    assert wait_for(lambda: lidar.stats.extra["resyncs"] == 1)
    emu.corrupt(2, "check")
    assert wait_for(lambda: lidar.stats.extra["bad_nodes"] == 2)
    emu.corrupt(1, "sync")
    assert wait_for(lambda: lidar.stats.extra["bad_nodes"] == 3)
    assert lidar.health().state == "degraded"
    assert "stream errors" in lidar.health().reason
    before = got.poll()
    assert got.until(before + 3)
    assert lidar.stats.extra["garbage_bytes"] == len(GARBAGE)
    # one resync, three bad nodes (and a missed start if one of those was a start node)
    assert lidar.stats.errors == 4 + lidar.stats.extra["missed_starts"]
    n = emu.nodes_per_rev
    # the skipped nodes are missing from their revolutions; nothing else is
    assert sum(n - len(s.angles) for s in got.scans) == 3
    assert len(got.scans[-1].angles) == n
    assert_matches_room(emu, got.scans)
    assert lidar._thread.is_alive()


def test_a_partial_node_at_the_end_is_not_a_beam(emu: RplidarEmulator, lidar: Rplidar) -> None:
    got = Collect(lidar)
    assert got.until(2)
    emu.send_partial(3)
    assert wait_for(lambda: lidar.stats.extra["partial_nodes"] == 1)
    assert lidar.stats.extra["torn_revolutions"] == 1  # the revolution it was part of
    got.poll()
    assert wait_for(lambda: lidar.health().state == "lost")
    assert "no revolution" in lidar.health().reason
    assert lidar.read() == []
    emu.resume()
    before = len(got.scans)
    assert got.until(before + 2)
    assert all(len(s.angles) == emu.nodes_per_rev for s in got.scans)
    assert_matches_room(emu, got.scans)
    assert lidar.stats.extra["garbage_bytes"] == 3 and lidar.stats.extra["bad_nodes"] == 0


def test_health_error_is_lost_with_its_code_until_it_clears(emu: RplidarEmulator) -> None:
    emu.set_health(P.STATUS_ERROR, 0x1234)
    dev = make_driver(emu)
    try:
        assert wait_for(lambda: dev.stats.extra["resets"] >= 1)
        assert wait_for(lambda: "0x1234" in dev.health().reason)
        h = dev.health()
        assert h.state == "lost" and "health error" in h.reason
        assert P.CMD_RESET in emu.commands and P.CMD_SCAN not in emu.commands
        assert dev.read() == []
        emu.set_health(P.STATUS_GOOD)
        got = Collect(dev)
        assert got.until(2)
        # ok once the rate window holds the new scan's revolutions (and not lost meanwhile)
        assert wait_for(lambda: dev.health().state == "ok"), dev.health()
    finally:
        dev.close()


def test_health_warning_is_degraded_but_scans(emu: RplidarEmulator) -> None:
    emu.set_health(P.STATUS_WARNING, 0x0042)
    dev = make_driver(emu)
    try:
        got = Collect(dev)
        assert got.until(2)
        h = dev.health()
        assert h.state == "degraded" and "warning" in h.reason and "0x0042" in h.reason
        assert P.CMD_RESET not in emu.commands
    finally:
        dev.close()


def test_device_vanishes_and_comes_back(emu: RplidarEmulator, lidar: Rplidar) -> None:
    got = Collect(lidar)
    assert got.until(2)
    t_vanish = time.monotonic_ns()
    emu.vanish()
    assert wait_for(lambda: lidar.health().state == "lost")
    h = lidar.health()
    assert "vanished" in h.reason and emu.path in h.reason
    got.poll()
    assert all(s.t_end_ns < t_vanish for s in got.scans)  # nothing captured after it
    time.sleep(0.3)
    assert lidar.read() == []  # nothing while lost: no stale revolutions
    assert lidar.stats.extra["disconnects"] == 1
    emu.reappear()  # the unit comes back idle, as a power-cycled one does
    assert wait_for(lambda: lidar.stats.extra["connects"] == 2)
    before = len(got.scans)
    assert got.until(before + 2)
    assert lidar.stats.extra["scan_starts"] == 2
    assert lidar.health().state == "ok"
    assert_matches_room(emu, got.scans[before:])


def test_a_unit_that_goes_quiet_gets_its_scan_restarted(emu: RplidarEmulator) -> None:
    dev = make_driver(emu, restart_s=0.3)
    try:
        got = Collect(dev)
        assert got.until(2)
        emu.reboot()  # a brown-out: the unit restarts idle and prints its banner
        assert wait_for(lambda: dev.stats.extra["scan_restarts"] == 1)
        before = len(got.scans)
        assert got.until(before + 2)
        assert dev.stats.extra["scan_starts"] == 2 and dev.stats.extra["connects"] == 1
    finally:
        dev.close()


def test_close_stops_the_scan_and_an_a2s_motor(tmp_path: Path) -> None:
    a2 = P.DeviceInfo(0x2C, 1, 24, 5, bytes(16))
    emu = RplidarEmulator(tmp_path / "ttyA2", info=a2).start()
    try:
        dev = make_driver(emu)
        assert Collect(dev).until(1)
        dev.close()
        assert wait_for(lambda: not emu.scanning)
        assert emu.commands[-1] == P.CMD_SET_MOTOR_PWM and emu.commands[-2] == P.CMD_STOP
        assert emu.pwm == [P.DEFAULT_MOTOR_PWM, 0] and not emu.motor_on
    finally:
        emu.close()


def test_absent_port_is_lost_with_a_reason(tmp_path: Path) -> None:
    dev = Rplidar(str(tmp_path / "ttyUSB9"), reconnect_s=0.05)
    try:
        assert wait_for(lambda: "no such port" in dev.health().reason)
        h = dev.health()
        assert h.state == "lost" and h.reason.startswith(f"no device at {tmp_path / 'ttyUSB9'}")
        assert not dev.found and dev.read() == []
    finally:
        dev.close()


# -- robotd against the emulated lidar ------------------------------------------------------------


def lidar_config(tmp_path: Path, port: str) -> Path:
    p = tmp_path / "robot.toml"
    p.write_text(
        f'state_dir = "{tmp_path / "state"}"\n'
        f'[devices.lidar]\nbackend = "rplidar"\nport = "{port}"\nrate_hz = 5.5\n'
        '[devices.camera]\nbackend = "none"\n'
    )
    return p


def test_check_against_the_emulated_lidar(tmp_path: Path, emu: RplidarEmulator) -> None:
    r = robotd("check", "--config", str(lidar_config(tmp_path, emu.path)), "--seconds", "2")
    assert r.returncode == 0, r.stdout + r.stderr
    line = next(x for x in r.stdout.splitlines() if x.startswith("lidar"))
    assert emu.path in line and " yes " in line and " ok " in line
    rate = float(line.split(" ok ")[1].split("Hz")[0])
    assert 2 <= rate <= 7  # 5.5 rev/s, less the start of the scan
    assert "Traceback" not in r.stderr
    assert wait_for(lambda: not emu.scanning) and emu.commands[-1] == P.CMD_STOP


def test_check_names_an_absent_lidar_and_fails(tmp_path: Path) -> None:
    r = robotd("check", "--config", str(lidar_config(tmp_path, "/dev/ttyUSB97")), "--seconds", "1")
    assert r.returncode == 1, r.stdout + r.stderr
    row = next(x for x in r.stdout.splitlines() if x.startswith("lidar"))
    assert " NO " in row and " lost " in row
    assert "no device at /dev/ttyUSB97: is the RPLIDAR's USB adapter plugged in?" in row
    assert "Traceback" not in r.stderr + r.stdout


def test_daemon_records_the_lidar_revolutions(tmp_path: Path, emu: RplidarEmulator) -> None:
    cfg = lidar_config(tmp_path, emu.path)
    r = robotd(
        "run", "--config", str(cfg), "--no-server", "--record", "x", "--duration", "3",
        timeout=90,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    (session,) = list((tmp_path / "state" / "sessions").iterdir())
    records = SessionReader(session).records()
    recorded = [s for rec in records for s in rec.lidar]
    assert len(recorded) >= 8  # 5.5 rev/s for 3 s, less the start
    for s in recorded:
        angles, ranges = s.as_arrays()
        assert len(angles) == emu.nodes_per_rev
        ok = ranges > 0
        expected = np.array([emu.room.range_at(a) for a in angles[ok]])
        assert np.abs(ranges[ok] - expected).max() < 0.003  # float32 in the record
    starts = [s.t_start_ns for s in recorded]
    assert starts == sorted(starts)
    later = records[len(records) // 2 :]
    assert all(rec.health["lidar"] == "ok" for rec in later), [rec.health for rec in later]
    scans = session_scans(session)
    assert len(scans) == len(recorded) and scans[0].points().shape[1] == 2
    assert wait_for(lambda: not emu.scanning) and emu.commands[-1] == P.CMD_STOP
