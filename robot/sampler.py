"""The lockstep sampler: one record per camera frame, every sensor at the frame's time.

The sampler drains each stream into a buffer, and for a record at time t it
interpolates the encoder counts and the IMU reading at t from the two raw
samples around it, and hands over the raw samples captured since the
previous record, (t_prev, t]. It knows devices and records, nothing about
clocks, files or sockets: the daemon (real time) and the offline simulation
(virtual time) both drive it.

A reading is only given for t when a raw sample lies within ``shared.reading_at.MAX_HOLD_NS``
of it: while a device is lost (a cable pulled) its last value is not carried
on into later records, which instead have no reading for it (and its health
in the record says why).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
import numpy.typing as npt

from robot.devices.base import Camera, Device, Encoders, Frame, Imu, Lidar, Probe
from shared.reading_at import reading_at
from shared.records import (
    CameraFrame,
    DeviceSamples,
    DriveState,
    EncoderReading,
    ImuReading,
    LidarScan,
    RawEncoder,
    RawImu,
    Record,
    pack_f4,
    pack_f8,
    pack_i8,
)


class _Stream:
    """Samples of one stream not yet handed to a record, plus the last one that was."""

    def __init__(self, width: int) -> None:
        self.t = np.zeros(0, dtype=np.int64)
        self.v = np.zeros((0, width))
        self._prev_t: int | None = None
        self._prev_v: npt.NDArray[np.float64] | None = None

    def add(self, t: npt.NDArray[np.int64], v: npt.NDArray[np.float64]) -> None:
        if len(t):
            self.t = np.concatenate([self.t, t])
            self.v = np.concatenate([self.v, v.reshape(len(t), -1)])

    def latest_t(self) -> int | None:
        if len(self.t):
            return int(self.t[-1])
        return self._prev_t

    def value_at(self, t: int) -> tuple[int, list[float]] | None:
        """(capture time of the nearest raw sample, value interpolated at t)."""
        ts, vs = self.t, self.v
        # the last sample handed over is needed only up to the first one not yet handed
        # over (at it too: interpolating there is not bit for bit the sample itself)
        if self._prev_t is not None and self._prev_v is not None and not (len(ts) and t > ts[0]):
            ts = np.concatenate([[self._prev_t], ts])
            vs = np.concatenate([self._prev_v[None, :], vs])
        return reading_at(ts, vs, t)

    def take_until(self, t: int) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
        """Remove and return the samples captured at or before t."""
        n = int(np.searchsorted(self.t, t, side="right"))
        taken_t, taken_v = self.t[:n], self.v[:n]
        if n:
            self._prev_t, self._prev_v = int(taken_t[-1]), taken_v[-1].copy()
        self.t, self.v = self.t[n:], self.v[n:]
        return taken_t, taken_v


class Sampler:
    def __init__(
        self,
        *,
        encoders: Encoders | None,
        imu: Imu | None,
        camera: Camera | None,
        lidar: Lidar | None,
        drive_state: Callable[[], DriveState | None],
        extras: Mapping[str, Probe] | None = None,
    ) -> None:
        self.encoders = encoders
        self.imu = imu
        self.camera = camera
        self.lidar = lidar
        self._drive_state = drive_state
        n_channels = len(encoders.channels) if encoders else 0
        self._enc = _Stream(n_channels)
        self._imu = _Stream(6)
        self._scans: list[LidarScan] = []
        #: the newest revolution, whether recording or not (the `scan` op shows it)
        self.latest_scan: LidarScan | None = None
        #: samples seen per stream since start, for the achieved rates in telemetry
        self.sample_counts = {"encoders": 0, "imu": 0, "lidar": 0}
        #: device kinds beyond the five, each a stream kept raw in the records' ``extras``
        self.extras = dict(extras or {})
        self._extra = {k: _Stream(len(d.fields)) for k, d in self.extras.items()}
        self.sample_counts.update({k: 0 for k in self.extras})
        self.devices: list[Device] = [d for d in (encoders, imu, camera, lidar) if d is not None]
        self.devices += self.extras.values()

    def poll(self) -> None:
        """Drain every stream into the sampler's buffers."""
        if self.encoders is not None:
            b = self.encoders.read()
            self._enc.add(b.t_ns, b.counts.astype(np.float64))
            self.sample_counts["encoders"] += len(b.t_ns)
        if self.imu is not None:
            i = self.imu.read()
            self._imu.add(i.t_ns, np.hstack([i.gyro, i.accel]))
            self.sample_counts["imu"] += len(i.t_ns)
        if self.lidar is not None:
            for s in self.lidar.read():
                self.sample_counts["lidar"] += 1
                self.latest_scan = LidarScan(
                    t_start_ns=s.t_start_ns,
                    t_end_ns=s.t_end_ns,
                    angles=pack_f4(s.angles),
                    ranges=pack_f4(s.ranges),
                )
                self._scans.append(self.latest_scan)
        for kind, dev in self.extras.items():
            x = dev.read()
            self._extra[kind].add(x.t_ns, x.values)
            self.sample_counts[kind] += len(x.t_ns)

    def discard_until(self, t_ns: int) -> None:
        """Forget samples up to t_ns (before a session's first record)."""
        self.poll()
        self._enc.take_until(t_ns)
        self._imu.take_until(t_ns)
        for stream in self._extra.values():
            stream.take_until(t_ns)
        self._scans = [s for s in self._scans if s.t_end_ns > t_ns]

    def streams_reached(self, t_ns: int) -> bool:
        """True once every stream has a sample at or after t_ns (interpolation possible)."""
        for dev, stream in ((self.encoders, self._enc), (self.imu, self._imu)):
            if dev is None:
                continue
            last = stream.latest_t()
            if last is None or last < t_ns:
                return False
        return True

    def build(
        self,
        *,
        seq: int,
        t_ns: int,
        tick_ns: int,
        wake_ns: int,
        frame: Frame | None,
        late: bool,
    ) -> Record:
        """Make the record at time t_ns (the frame's capture time) from what has been polled."""
        t = t_ns
        encoders = raw_encoders = None
        if self.encoders is not None:
            at = self._enc.value_at(t)
            if at is not None:
                encoders = EncoderReading(t_ns=at[0], counts=at[1])
            et, ev = self._enc.take_until(t)
            raw_encoders = RawEncoder(t_ns=pack_i8(et), counts=pack_i8(np.rint(ev)))
        imu = raw_imu = None
        if self.imu is not None:
            at = self._imu.value_at(t)
            if at is not None:
                imu = ImuReading(t_ns=at[0], gyro=at[1][:3], accel=at[1][3:])
            it, iv = self._imu.take_until(t)
            raw_imu = RawImu(t_ns=pack_i8(it), gyro=pack_f4(iv[:, :3]), accel=pack_f4(iv[:, 3:]))
        scans = [s for s in self._scans if s.t_end_ns <= t]
        self._scans = [s for s in self._scans if s.t_end_ns > t]
        camera = None
        if frame is not None:
            camera = CameraFrame(
                t_ns=frame.t_ns,
                seq=frame.seq,
                width=frame.width,
                height=frame.height,
                encoding="jpeg",
                data=frame.jpeg,
            )
        return Record(
            seq=seq,
            t_ns=t,
            tick_ns=tick_ns,
            wake_ns=wake_ns,
            late=late,
            camera=camera,
            encoders=encoders,
            imu=imu,
            raw_encoders=raw_encoders,
            raw_imu=raw_imu,
            lidar=scans,
            drive=self._drive_state(),
            health={d.name: str(d.health()) for d in self.devices},
            extras=self._take_extras(t),
        )

    def _take_extras(self, t_ns: int) -> dict[str, DeviceSamples]:
        """The extra kinds' raw samples captured at or before t_ns, not yet in a record."""
        out = {}
        for kind, stream in self._extra.items():
            xt, xv = stream.take_until(t_ns)
            fields = list(self.extras[kind].fields)
            out[kind] = DeviceSamples(fields=fields, t_ns=pack_i8(xt), values=pack_f8(xv))
        return out
