"""Host driver for a Slamtec RPLIDAR A1/A2 (protocol: ``protocol.py``), over pyserial.

The device runtime (``robot.devices.runtime``) owns the port and its reader
thread, as for the encoder board: it opens it (and reopens it after the unit
vanishes, e.g. the USB adapter pulled and replugged); this driver asks for the
device info and health, starts the motor and a standard scan, splits the
stream into nodes and assembles whole revolutions for ``read()``. Nothing the
wire delivers raises out of the thread: garbage, nodes with bad check bits and
a node cut short are counted and skipped. A unit that goes quiet mid-scan (a
brown-out reset) gets the scan restarted; one that reports a health error gets
a RESET, and stays ``lost`` with the error code while the error persists.
While the unit is lost no scans are produced (the sampler's records then carry
``lost`` in their health) - never stale revolutions with fresh times.

Frame: the RPLIDAR reports angles in degrees, clockwise seen from above,
from its own 0 mark. Scans carry them counter-clockwise in radians from the
robot's x axis, assuming the unit is mounted with its 0 mark facing the
robot's forward direction (mount it so).
Beams stay in capture order, so within a revolution the angles decrease.

Capture times: the unit sends no timestamps. Each node gets the host time
at which the read returned its bytes, less the serial transmission time of
the bytes after it in that read (10 bits a byte at the baud rate), i.e. the
time its last byte arrived if the line ran at full rate. A revolution runs
from a node with the start flag S = 1 to the node before the next one.
Not modelled: the unit's own measurement-to-send delay and USB latency
(both roughly constant), and idle time on the line (an A1's 2 kHz standard
scan fills ~87 % of 115200 baud), which compresses times within one read.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import serial

from robot.config import LidarConfig
from robot.devices.base import CheckHints, Health, Scan
from robot.devices.rplidar.protocol import (
    ANGLE_FULL_Q6,
    ANS_DEVHEALTH,
    ANS_DEVINFO,
    ANS_MEASUREMENT,
    CMD_GET_HEALTH,
    CMD_GET_INFO,
    CMD_RESET,
    CMD_SCAN,
    CMD_STOP,
    DEFAULT_MOTOR_PWM,
    DESCRIPTOR_LEN,
    HEALTH_LEN,
    INFO_LEN,
    MODE_MULTI,
    MODE_SINGLE,
    NODE_LEN,
    STATUS_ERROR,
    STATUS_WARNING,
    Descriptor,
    DeviceHealth,
    DeviceInfo,
    Node,
    NodeStream,
    ProtocolError,
    find_descriptor,
    motor_pwm_request,
    request,
    signed_step_q6,
)
from robot.devices.serial_device import SerialDevice, SerialFactory

if TYPE_CHECKING:
    from robot.devices.backends import BuildContext

log = logging.getLogger(__name__)

BITS_PER_BYTE = 10  # 8N1: start bit, 8 data bits, stop bit
RATE_WINDOW_S = 2.0


class _NoAnswer(Exception):
    """The unit did not answer a request in time (not an RPLIDAR, wrong baud rate, booting)."""


class _DeviceFault(Exception):
    """GET_HEALTH reports an error (the unit is in protection stop)."""


class Revolutions:
    """Nodes with capture times -> whole revolutions (``Scan``), in capture order.

    A revolution is only given out whole: from a start node (S = 1) to the
    node before the next one. If nodes went missing mid-revolution - the
    angle jumps by more than ``max_step_q6`` - it is dropped (``torn``): its
    beams would no longer be evenly spaced in time, which the ``Scan``
    contract assumes. The angle tells, not the host clock: the head keeps
    turning through a stall on the line, while the host's receive times
    jump whenever its reader thread is not scheduled.
    A lost start node (a corrupted one) is noticed by the angle having gone
    a full turn (``missed_starts``), so two revolutions never merge into one;
    the turn is summed from signed steps, so angles jittering back a little,
    or round 0 deg at the start, do not end a revolution.
    """

    def __init__(self, max_step_q6: int) -> None:
        self._max_step = max_step_q6
        self._t: list[int] = []
        self._angle: list[int] = []
        self._dist: list[int] = []
        self._turned = 0  # q6, clockwise since the revolution's first node
        self.torn = 0
        self.missed_starts = 0

    def reset(self, *, count: bool = True) -> None:
        if self._t and count:
            self.torn += 1
        self._t, self._angle, self._dist = [], [], []
        self._turned = 0

    def add(self, node: Node, t_ns: int) -> Scan | None:
        done = None
        if self._t:
            step = signed_step_q6(self._angle[-1], node.angle_q6)
            if abs(step) > self._max_step:
                self.reset()
            elif node.start or self._turned + step >= ANGLE_FULL_Q6:
                if not node.start:
                    self.missed_starts += 1
                done = self._finish()
            else:
                self._turned += step
        if self._t or node.start or done is not None:
            self._t.append(t_ns)
            self._angle.append(node.angle_q6)
            self._dist.append(node.distance_q2)
        return done

    def _finish(self) -> Scan | None:
        t, angle, dist = self._t, self._angle, self._dist
        self._t, self._angle, self._dist = [], [], []
        self._turned = 0
        if len(t) < 2:
            self.torn += 1
            return None
        cw_deg = np.array(angle, dtype=np.float64) / 64.0
        return Scan(
            t_start_ns=t[0],
            t_end_ns=t[-1],
            angles=np.deg2rad((-cw_deg) % 360.0),  # clockwise degrees -> counter-clockwise rad
            ranges=np.array(dist, dtype=np.float64) / 4000.0,  # 1/4 mm -> m; 0 stays 0
        )


class Rplidar(SerialDevice):
    """The ``Lidar`` interface for an RPLIDAR A1/A2 on a serial port (standard scan)."""

    name = "lidar"
    noun = "revolution"
    hints = CheckHints("is the RPLIDAR's USB adapter plugged in?", "dialout")
    error_noun = "stream errors"
    rate_unit = "rev/s"
    min_rate_fraction = 0.75
    stat_keys = (
        "garbage_bytes",
        "bad_nodes",
        "resyncs",
        "partial_nodes",
        "torn_revolutions",
        "missed_starts",
        "discarded_bytes",
        "scan_starts",
        "scan_restarts",
        "resets",
        "no_answer",
    )

    def __init__(
        self,
        port: str,
        baudrate: int = 115200,
        *,
        rate_hz: float = 7.0,
        stale_s: float = 0.5,
        reconnect_s: float = 0.25,
        retry_s: float = 1.0,
        restart_s: float = 1.0,
        answer_timeout_s: float = 1.0,
        reset_wait_s: float = 2.0,
        spinup_s: float = 0.5,
        max_step_deg: float = 20.0,
        flush_s: float = 0.2,
        error_window_s: float = 2.0,
        motor_pwm: int = DEFAULT_MOTOR_PWM,
        serial_factory: SerialFactory = serial.Serial,
        now_ns: Callable[[], int] = time.monotonic_ns,
        start: bool = True,
    ) -> None:
        super().__init__(
            port,
            baudrate,
            serial_factory=serial_factory,
            now_ns=now_ns,
            reconnect_s=reconnect_s,
            stale_s=stale_s,
            error_window_s=error_window_s,
            rate_window_s=RATE_WINDOW_S,
            rate_maxlen=256,  # revolutions, by their end
            expected_hz=rate_hz,
            join_s=3.0,
        )
        self._retry_s = retry_s
        self._restart_ns = int(restart_s * 1e9)
        self._answer_timeout_ns = int(answer_timeout_s * 1e9)
        self._reset_wait_s = reset_wait_s
        self._spinup_s = spinup_s
        self._motor_pwm = motor_pwm
        self._byte_ns = BITS_PER_BYTE * 1e9 / baudrate
        self.info: DeviceInfo | None = None
        self.device_health: DeviceHealth | None = None
        #: False once setting DTR failed: a pty (the emulator) or an adapter without modem lines
        self.modem_lines = True
        self._stream = NodeStream()
        self._revs = Revolutions(round(max_step_deg * 64))
        self._flush_ns = int(flush_s * 1e9)
        self._scans: list[Scan] = []
        self._scanning = False
        self._fault = ""  # why the unit is lost although its port is open
        self._last_node_t = 0
        self._counted = 0
        if start:
            self.start()

    @classmethod
    def from_config(cls, cfg: LidarConfig, ctx: BuildContext | None = None, **kw: Any) -> Rplidar:
        if ctx is not None:
            kw.setdefault("now_ns", ctx.clock.now_ns)
        return cls(cfg.port, cfg.baudrate, rate_hz=cfg.rate_hz, **kw)

    # -- the Lidar interface ------------------------------------------------------------------

    def read(self) -> list[Scan]:
        with self._lock:
            scans, self._scans = self._scans, []
        return scans

    def connected_health(self, now_ns: int) -> Health | None:
        with self._lock:
            if self._fault:
                return Health("lost", self._fault)
            if self._last_rx_ns is None:  # say which step it is at (the staleness rule would not)
                what = "scan starting" if not self._scanning else "motor spinning up?"
                return Health("lost", f"no revolution from {self.port} yet ({what})")
        return None

    def problems(self, now_ns: int) -> list[str]:
        dev = self.device_health
        if dev is not None and dev.status == STATUS_WARNING:
            return [f"RPLIDAR health warning (error code 0x{dev.error_code:04x})"]
        return []

    # -- the receive path (public so tests can drive it without a port) -----------------------

    def feed(self, data: bytes, rx_ns: int) -> None:
        """Scan bytes from the port, the read having returned at rx_ns."""
        n = len(data)
        done: list[Scan] = []
        for node, end in self._stream.feed(data):
            t = rx_ns - int((n - 1 - end) * self._byte_ns)
            if t <= self._last_node_t:
                t = self._last_node_t + 1  # keep capture times strictly increasing
            self._last_node_t = t
            scan = self._revs.add(node, t)
            if scan is not None:
                done.append(scan)
        with self._lock:
            if done:
                self._scans += done
                self.stats.samples += len(done)
                self.received(rx_ns, [s.t_end_ns for s in done])
            self._count_errors_locked(rx_ns)

    def quiet(self, silent_ns: int, now_ns: int) -> None:
        """Nothing has come for silent_ns: a node still incomplete will not be completed.

        (Waiting flush_s, not just one empty read, keeps a host hiccup from
        flushing nodes held for the stream's look-ahead.)
        """
        if self._stream.pending and silent_ns >= self._flush_ns:
            self._stream.flush()
            self._revs.reset()
            with self._lock:
                self._count_errors_locked(now_ns)

    def _count_errors_locked(self, now_ns: int) -> None:
        s, r, x = self._stream, self._revs, self.stats.extra
        x["garbage_bytes"] = s.garbage_bytes
        x["bad_nodes"] = s.bad_nodes
        x["resyncs"] = s.resyncs
        x["partial_nodes"] = s.partial_nodes
        x["torn_revolutions"] = r.torn
        x["missed_starts"] = r.missed_starts
        total = s.bad_nodes + s.resyncs + s.partial_nodes + r.torn + r.missed_starts
        if total > self._counted:
            self.flag_errors(now_ns, total - self._counted)
            self._counted = total

    # -- the runtime's hooks ------------------------------------------------------------------

    def on_connect(self, handle: Any) -> None:
        with self._lock:
            self._fault = ""

    def release(self, handle: Any) -> None:
        self._shutdown(handle)
        self._revs.reset(count=False)  # the loss is the disconnect, not a torn revolution
        with self._lock:
            self._scanning = False

    def serve(self, handle: Any) -> str:
        """Start a scan and stream it; start again when the unit goes quiet. Raises on port loss."""
        ser = handle
        while not self.stopping:
            try:
                rest = self._start_scan(ser)
            except (_NoAnswer, _DeviceFault, ProtocolError) as e:
                if isinstance(e, _NoAnswer):
                    self.stats.extra["no_answer"] += 1
                log.warning("RPLIDAR on %s: %s", self.port, e)
                with self._lock:
                    self._fault = str(e)
                self.sleep(self._retry_s)
                continue
            self._stream_scan(ser, rest)
        return "closed"

    def _start_scan(self, ser: Any) -> bytes:
        """STOP, GET_INFO, GET_HEALTH (RESET on an error), motor on, SCAN; returns bytes after
        the SCAN descriptor (the first nodes)."""
        ser.write(request(CMD_STOP))
        self._discard(ser, 0.05)  # a unit still scanning keeps sending until the STOP lands
        self.info = DeviceInfo.decode(self._query(ser, CMD_GET_INFO, ANS_DEVINFO, INFO_LEN))
        health = DeviceHealth.decode(self._query(ser, CMD_GET_HEALTH, ANS_DEVHEALTH, HEALTH_LEN))
        if health.status == STATUS_ERROR:
            # protection stop: the SDK's advice is a RESET; a fault that outlives it is reported
            log.warning(
                "RPLIDAR on %s: health error 0x%04x, resetting", self.port, health.error_code
            )
            ser.write(request(CMD_RESET))
            self.stats.extra["resets"] += 1
            self.sleep(self._reset_wait_s)
            self._discard(ser, 0.05)  # the boot banner
            health = DeviceHealth.decode(
                self._query(ser, CMD_GET_HEALTH, ANS_DEVHEALTH, HEALTH_LEN)
            )
        self.device_health = health
        if health.status == STATUS_ERROR:
            raise _DeviceFault(
                f"RPLIDAR on {self.port} reports health error (error code "
                f"0x{health.error_code:04x}) after a reset: power-cycle it, check the motor"
            )
        self._motor(ser, on=True)
        if self._spinup_s:
            self.sleep(self._spinup_s)  # the SDK waits 500 ms after starting the motor
        ser.write(request(CMD_SCAN))
        desc, rest = self._descriptor(ser, "SCAN")
        if (desc.size, desc.mode, desc.type) != (NODE_LEN, MODE_MULTI, ANS_MEASUREMENT):
            raise ProtocolError(f"SCAN answered with {desc}, not a node stream")
        self._stream.reset(locked=True)
        self._revs.reset(count=False)
        with self._lock:
            self._scanning = True
            self._fault = ""
            self.reset_rate()  # the rate is of this scan, not across the gap before it
            self.stats.extra["scan_starts"] += 1
        log.info("%s on %s: scanning", self.info, self.port)
        return rest

    def _stream_scan(self, ser: Any, rest: bytes) -> None:
        """Read nodes until closed, or until the unit has been quiet for restart_s."""
        if rest:
            self.feed(rest, self.now_ns())
        last_data = self.now_ns()
        while not self.stopping:
            data = ser.read(max(1, ser.in_waiting))
            now = self.now_ns()
            if data:
                self.feed(data, now)
                last_data = now
                continue
            self.quiet(now - last_data, now)
            if now - last_data > self._restart_ns:
                quiet_s = (now - last_data) / 1e9
                log.warning(
                    "RPLIDAR on %s quiet for %.1f s: restarting the scan", self.port, quiet_s
                )
                with self._lock:
                    self._scanning = False
                    self.stats.extra["scan_restarts"] += 1
                return

    def _query(self, ser: Any, cmd: int, answer_type: int, size: int) -> bytes:
        name = {CMD_GET_INFO: "GET_INFO", CMD_GET_HEALTH: "GET_HEALTH"}.get(cmd, f"0x{cmd:02x}")
        ser.write(request(cmd))
        desc, data = self._descriptor(ser, name)
        if (desc.type, desc.size, desc.mode) != (answer_type, size, MODE_SINGLE):
            raise ProtocolError(f"{name} answered with {desc}")
        deadline = self.now_ns() + self._answer_timeout_ns
        while len(data) < size:
            if self.now_ns() > deadline:
                raise _NoAnswer(f"{name} answer from {self.port} cut short")
            data += ser.read(size - len(data))
        return data[:size]

    def _descriptor(self, ser: Any, name: str) -> tuple[Descriptor, bytes]:
        """Wait for an answer descriptor; returns it and whatever came after it."""
        deadline = self.now_ns() + self._answer_timeout_ns
        buf = b""
        while self.now_ns() < deadline and not self.stopping:
            buf += ser.read(max(1, ser.in_waiting))
            k = find_descriptor(buf)
            if k < 0:
                keep = 1 if buf.endswith(b"\xa5") else 0  # maybe the first sync byte
                self.stats.extra["discarded_bytes"] += len(buf) - keep
                buf = buf[len(buf) - keep :]
                continue
            if len(buf) >= k + DESCRIPTOR_LEN:
                self.stats.extra["discarded_bytes"] += k
                return Descriptor.decode(buf[k:]), buf[k + DESCRIPTOR_LEN :]
        raise _NoAnswer(
            f"no answer to {name} from {self.port} (an RPLIDAR at {self.baudrate} baud?)"
        )

    def _discard(self, ser: Any, seconds: float) -> None:
        deadline = self.now_ns() + int(seconds * 1e9)
        while self.now_ns() < deadline:
            self.stats.extra["discarded_bytes"] += len(ser.read(max(1, ser.in_waiting)))

    def _motor(self, ser: Any, *, on: bool) -> None:
        """A1: the USB adapter switches the motor from DTR, running it while DTR is cleared
        (the SDK 1.x's startMotor calls clearDTR; the rplidar package sets DTR False).
        A2/A3: SET_MOTOR_PWM to the accessory board as well, as the SDK does for them.
        """
        try:
            ser.dtr = not on
        except OSError as e:
            # A pty has no modem lines (ENOTTY/EINVAL): the emulator cannot see DTR and runs
            # its motor on SCAN instead. Remember it and go on; any other error is a real one.
            if e.errno not in (errno.ENOTTY, errno.EINVAL):
                raise
            self.modem_lines = False
        if self.info is not None and self.info.has_motor_pwm:
            ser.write(motor_pwm_request(self._motor_pwm if on else 0))

    def _shutdown(self, ser: Any) -> None:
        """STOP, motor off, close: best effort (after a vanished port every write fails)."""
        with contextlib.suppress(Exception):
            if ser.is_open:
                ser.write(request(CMD_STOP))
                self._motor(ser, on=False)
                ser.flush()
        with contextlib.suppress(Exception):
            ser.close()
