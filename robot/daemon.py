"""The robot daemon: devices, drive arbiter and lockstep recording on asyncio.

Tasks:
- the arbiter loop: updates the drive at its rate and exactly on the deadman;
- the session loop (while recording): ticks on absolute deadlines
  t0 + k / rate (no drift), one record per tick, late ticks recorded as late;
- the autopilot (``--drive``): sends commands at ``COMMAND_HZ``, as the station does;
- the systemd watchdog.
Blocking work (rendering or grabbing a frame, writing and syncing the log)
runs in worker threads so that the loop keeps its deadlines.

The server and telemetry see the daemon through ``robot.facade.DaemonControl``
(a snapshot and commands), which ``Daemon`` implements.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import shutil
import signal
import time
import unicodedata
from collections.abc import Callable, Coroutine
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from robot.clock import MonotonicClock
from robot.config import Config
from robot.devices.base import Frame
from robot.drive_source import DriveSource
from robot.facade import DaemonSnapshot, DriveSnapshot, SensorSnapshot, SessionSnapshot
from robot.frame_phase import FramePhase
from robot.live_pose import LivePose
from robot.pipeline import build_pipeline
from robot.preview import Preview, PreviewSource
from robot.recorder import (
    SessionError,
    SessionRecorder,
    new_session_id,
    recover_interrupted,
)
from robot.rig import Rig
from robot.sampler import Sampler
from robot.sdnotify import Notifier
from shared.atomic import write_atomic
from shared.defaults import COMMAND_PERIOD_S
from shared.records import LidarScan
from shared.session import write_manifest

log = logging.getLogger("robotd")

#: How long a tick may wait for the encoder and IMU samples just after the frame.
STREAM_WAIT_S = 0.02
#: Ticks fall this long after the camera delivers a frame (see ``_first_tick``).
PHASE_MARGIN_NS = 3_000_000
#: In the state dir while the e-stop is latched: a restart (even after kill -9) keeps it.
ESTOP_FILE = "estop-latched"
#: A failed durability step is retried this often (and reported while it fails).
SYNC_RETRY_S = 0.5
#: How often closing a session retries its final manifest before giving up (with SYNC_RETRY_S).
CLOSE_RETRIES = 20


def ascii_slug(label: str) -> str:
    """The label's ASCII letters for the session id ("café" -> "cafe"); the label stays as given."""
    return unicodedata.normalize("NFKD", label).encode("ascii", "ignore").decode()


async def sleep_until_ns(t_ns: int) -> None:
    delay = (t_ns - time.monotonic_ns()) / 1e9
    if delay > 0:
        await asyncio.sleep(delay)


@dataclass
class SessionStats:
    late_ticks: int = 0
    records: int = 0


class Daemon:
    def __init__(self, cfg: Config, rig: Rig) -> None:
        self.cfg = cfg
        self.rig = rig
        self.clock = MonotonicClock()
        # session data is private unless the config opens it to the group
        os.umask(0o027 if cfg.session.group_readable else 0o077)
        self.sessions_dir = Path(cfg.state_dir) / "sessions"
        self.sessions_dir.mkdir(parents=True, exist_ok=True)
        self.sessions_dir.chmod(0o750 if cfg.session.group_readable else 0o700)
        # One sampler for the daemon's life: while idle the monitor drains it,
        # so sensor rates and health are known before a session starts.
        self.pipeline = build_pipeline(cfg, rig, self.clock.now_ns())
        self.arbiter = self.pipeline.arbiter
        self.sampler = self.pipeline.sampler
        self._estop_file = Path(cfg.state_dir) / ESTOP_FILE
        if self._estop_file.exists():
            self.arbiter.estop(self.clock.now_ns())
            log.warning("the e-stop is still latched (%s): release it to drive", self._estop_file)
        #: why the daemon cannot do its job (e.g. the control link cannot be served);
        #: while set, the systemd watchdog is no longer fed, so systemd restarts the daemon
        self.fault = ""
        self.notifier = Notifier()
        self._io = ThreadPoolExecutor(max_workers=1, thread_name_prefix="disk")
        self._grab = ThreadPoolExecutor(max_workers=1, thread_name_prefix="camera")
        self._sync = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sync")
        self._write_error: BaseException | None = None
        self.recorder: SessionRecorder | None = None
        self._session_task: asyncio.Task[None] | None = None
        self._stop = asyncio.Event()
        self._exit_code = 0
        self.stats = SessionStats()
        self.last_error = ""
        self.durability_error = ""  # while set, records are written but not yet made durable
        self.rates: dict[str, float] = {}
        self._camera_seq: tuple[int, int] | None = None  # (time, newest frame seq)
        self.last_command_ns: int | None = None
        self.live_pose: LivePose | None = None
        if rig.camera is not None and cfg.devices.camera.live_pose:
            self.live_pose = LivePose(rig.survey)
        self._preview: PreviewSource | None = None
        # the preview shows the newest frame the daemon itself took (sampler or monitor),
        # never asking the camera: the simulated camera renders on demand under its lock,
        # and a preview that rendered frames of its own made every recorded tick late
        self._last_frame: Frame | None = None
        if rig.camera is not None:
            self._preview = PreviewSource(lambda: self._last_frame, self.clock.now_ns)

    def _feed_pose(self, frame: Frame) -> None:
        """Keep the frame for the preview; hand it to the live pose without waiting (its
        mailbox holds the newest one)."""
        self._last_frame = frame
        if self.live_pose is not None:
            self.live_pose.submit(frame)

    def preview(self, max_width: int) -> Preview | None:
        """A small picture of the camera's newest frame (blocking: call it off the loop)."""
        return self._preview.get(max_width) if self._preview is not None else None

    @property
    def recording(self) -> bool:
        return self._session_task is not None and not self._session_task.done()

    # -- sessions -----------------------------------------------------------------

    def recover(self) -> None:
        for report in recover_interrupted(self.sessions_dir):
            log.warning("%s", report)

    def start_session(self, label: str) -> str:
        if self.recorder is not None and not self.recorder.closed:
            raise SessionError(f"session {self.recorder.manifest.id} is already recording")
        folder = self.sessions_dir / new_session_id(ascii_slug(label))
        try:
            recorder = self._create_recorder(folder, label)
        except BaseException:
            # a brand-new folder (the id is unique) holds nothing worth keeping
            shutil.rmtree(folder, ignore_errors=True)
            raise
        self.recorder = recorder
        self.stats = SessionStats()
        self._session_task = asyncio.get_running_loop().create_task(self._session_loop(recorder))
        log.info("session %s started", recorder.manifest.id)
        return recorder.manifest.id

    def _create_recorder(self, folder: Path, label: str) -> SessionRecorder:
        # the daemon syncs on its own thread and schedule (``_sync_loop``)
        return self.pipeline.new_recorder(
            folder, label=label, start_ns=self.clock.now_ns(), auto_sync=False
        )

    async def stop_session(self, reason: str = "requested") -> str | None:
        task, recorder = self._session_task, self.recorder
        if task is None or recorder is None:
            return None
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        self._session_task = None
        loop = asyncio.get_running_loop()
        try:
            await loop.run_in_executor(self._io, recorder.close, reason, self.clock.now_ns())
        except OSError as e:  # e.g. EMFILE: the log is closed, the final manifest must follow
            log.error("closing session %s: %s (retrying the manifest)", recorder.manifest.id, e)
            await self._retry_manifest(recorder)
        log.info(
            "session %s closed (%s): %d records",
            recorder.manifest.id,
            reason,
            recorder.counts.records,
        )
        return recorder.manifest.id

    async def _retry_manifest(self, recorder: SessionRecorder) -> None:
        """Write a closed recorder's final manifest, retrying for a while (then raise)."""
        loop = asyncio.get_running_loop()
        for attempt in range(CLOSE_RETRIES):
            await asyncio.sleep(SYNC_RETRY_S)
            try:
                await loop.run_in_executor(
                    self._io, write_manifest, recorder.folder, recorder.manifest
                )
                return
            except OSError:
                if attempt == CLOSE_RETRIES - 1:
                    raise

    async def _session_loop(self, recorder: SessionRecorder) -> None:
        sampler = self.sampler
        period_ns = round(1e9 / self.cfg.session.rate_hz)
        t0, frame_offset = await self._first_tick()
        sampler.discard_until(t0 - period_ns)
        self._write_error = None
        sync_task = asyncio.get_running_loop().create_task(self._sync_loop(recorder))
        try:
            await self._ticks(recorder, sampler, t0, period_ns, frame_offset)
        finally:
            sync_task.cancel()

    async def _ticks(
        self,
        recorder: SessionRecorder,
        sampler: Sampler,
        t0: int,
        period_ns: int,
        frame_offset: int,
    ) -> None:
        late_ns = round(self.cfg.session.late_fraction * period_ns)
        phase = FramePhase(frame_offset, period_ns)
        last_seq = -1
        last_t = -1
        k = 0
        while True:
            tick = t0 + k * period_ns
            await sleep_until_ns(tick)
            wake = self.clock.now_ns()
            expected = phase.expected(tick)
            frame, newest = await self._frame_for_tick(
                last_seq, expected, period_ns, tick + late_ns
            )
            if newest is not None and wake - tick <= late_ns:
                old = phase.observe(tick, newest)
                if old is not None:
                    log.info(
                        "camera delivery delay changed from %.0f to %.0f ms: ticks re-locked",
                        old / 1e6,
                        phase.offset_ns / 1e6,
                    )
            if frame is not None:
                last_seq = frame.seq
                self._camera_seq = (self.clock.now_ns(), frame.seq)
                self._feed_pose(frame)
            # a re-lock to a longer delay moves the expected time back: times stay increasing
            t_rec = frame.t_ns if frame is not None else max(expected, last_t + 1)
            last_t = t_rec
            reached = await self._streams_at(sampler, t_rec)
            missed = self.rig.camera is not None and frame is None
            late = wake - tick > late_ns or missed or not reached
            record = sampler.build(
                seq=k, t_ns=t_rec, tick_ns=tick, wake_ns=wake, frame=frame, late=late
            )
            self.stats.records += 1
            self.stats.late_ticks += int(late)
            if self._write_error is not None:
                self.last_error = str(self._write_error)
                log.warning("recording stopped: %s", self._write_error)
                self._session_task = None
                return
            # not awaited: the disk thread writes in order while the next tick is prepared
            self._io.submit(recorder.append, record).add_done_callback(self._write_done)
            k += 1

    async def _first_tick(self) -> tuple[int, int]:
        """(first tick time, tick time - capture time of the frame that tick gets).

        Ticks are phase-locked to the camera: they fall just after it delivers a
        frame, so each tick finds a frame it has not used yet instead of waiting
        up to a camera period for one (which at 30 Hz would make every tick late).
        """
        camera = self.rig.camera
        if camera is None:
            return self.clock.now_ns() + PHASE_MARGIN_NS, 0
        loop = asyncio.get_running_loop()
        first = await loop.run_in_executor(self._grab, camera.latest)
        give_up = self.clock.now_ns() + 3 * camera.period_ns
        frame = first
        while self.clock.now_ns() < give_up:
            frame = await loop.run_in_executor(self._grab, camera.latest)
            if frame is not None and (first is None or frame.seq != first.seq):
                break
            await asyncio.sleep(0.001)
        t0 = self.clock.now_ns() + PHASE_MARGIN_NS
        return t0, (t0 - frame.t_ns) if frame is not None else 0

    async def _frame_for_tick(
        self, last_seq: int, expected_ns: int, period_ns: int, wait_until_ns: int
    ) -> tuple[Frame | None, int | None]:
        """(the camera frame that belongs to this tick or None, the newest frame's capture time).

        A frame belongs to the tick whose expected capture time is nearest; a
        newer one (the loop fell behind) is left for a later tick, so record
        times stay strictly increasing. If the frame is not there yet, wait for
        it until the tick would count as late.
        """
        camera = self.rig.camera
        if camera is None:
            return None, None
        loop = asyncio.get_running_loop()
        newest: int | None = None
        while True:
            frame = await loop.run_in_executor(self._grab, camera.latest)
            if frame is not None:
                newest = frame.t_ns
            if frame is not None and frame.seq != last_seq:
                if frame.t_ns > expected_ns + period_ns // 2:
                    return None, newest  # belongs to a later tick: this one missed its frame
                return frame, newest
            if self.clock.now_ns() >= wait_until_ns:
                return None, newest
            await asyncio.sleep(0.002)

    async def _streams_at(self, sampler: Sampler, t_ns: int) -> bool:
        """Poll the streams until each has a sample at or after t_ns (or give up)."""
        give_up = self.clock.now_ns() + round(STREAM_WAIT_S * 1e9)
        sampler.poll()
        while not sampler.streams_reached(t_ns):
            if self.clock.now_ns() >= give_up:
                return False
            await asyncio.sleep(0.001)
            sampler.poll()
        return True

    def _write_done(self, fut: Future[None]) -> None:
        exc = None if fut.cancelled() else fut.exception()
        if exc is not None and self._write_error is None:
            self._write_error = exc

    async def _sync_loop(self, recorder: SessionRecorder) -> None:
        """fdatasync on its own thread and schedule, so a slow disk never delays a tick."""
        loop = asyncio.get_running_loop()
        delay = self.cfg.session.durable_interval_s
        failing = False
        while not recorder.closed:
            await asyncio.sleep(delay)
            try:
                await loop.run_in_executor(self._sync, recorder.sync)
            except OSError as e:  # e.g. EMFILE: report it and try again soon, never give up
                if not failing:
                    log.error("durability step failed (retrying every %g s): %s", SYNC_RETRY_S, e)
                failing, delay = True, SYNC_RETRY_S
                self.durability_error = str(e)
                continue
            if failing:
                log.warning("durability step works again")
                self.durability_error = ""
            failing, delay = False, self.cfg.session.durable_interval_s

    # -- drive ------------------------------------------------------------------------

    def latch_estop(self) -> DriveSnapshot:
        """The operator's e-stop: latched now and across restarts until ``release_estop``."""
        self.arbiter.estop(self.clock.now_ns())
        stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        try:
            write_atomic(self._estop_file, f"latched by the station at {stamp}\n".encode())
        except OSError as e:  # latched all the same; only a restart would forget it
            log.error("e-stop latched, but not kept across a restart: %s: %s", self._estop_file, e)
        log.warning("e-stop latched by the station")
        return self.drive_snapshot()

    def release_estop(self) -> DriveSnapshot:
        self._estop_file.unlink(missing_ok=True)
        self.arbiter.release(self.clock.now_ns())
        log.info("e-stop released")
        return self.drive_snapshot()

    def drive(self, linear: float, angular: float) -> DriveSnapshot:
        now = self.clock.now_ns()
        self.arbiter.command(linear, angular, now)  # raises EStopped, DeadmanStopped
        self.last_command_ns = now
        return self.drive_snapshot()

    def stop_drive(self) -> DriveSnapshot:
        self.arbiter.stop(self.clock.now_ns())
        return self.drive_snapshot()

    # -- the facade's views (robot.facade) ------------------------------------------------

    def drive_snapshot(self) -> DriveSnapshot:
        return DriveSnapshot(self.arbiter.state(), self.clock.now_ns(), self.last_command_ns)

    def recording_id(self) -> str | None:
        rec = self.recorder
        return rec.manifest.id if rec is not None and self.recording else None

    def latest_scan(self) -> LidarScan | None:
        return self.sampler.latest_scan

    def _session_snapshot(self) -> SessionSnapshot | None:
        rec = self.recorder
        if rec is None or not self.recording:
            return None
        m = rec.manifest
        return SessionSnapshot(m.id, m.label, m.start_ns, self.stats.records, self.stats.late_ticks)

    def snapshot(self) -> DaemonSnapshot:
        sensors = {
            dev.name: SensorSnapshot(str(dev.health()), self.rates.get(dev.name, 0.0))
            for dev in self.sampler.devices
        }
        lp = self.live_pose
        return DaemonSnapshot(
            t_ns=self.clock.now_ns(),
            drive=self.drive_snapshot(),
            session=self._session_snapshot(),
            last_error=self.last_error,
            durability_error=self.durability_error,
            sensors=sensors,
            disk_free_mb=shutil.disk_usage(self.sessions_dir).free / 1e6,
            pose=lp.latest if lp is not None else None,
            pose_warnings=tuple(lp.warnings()) if lp is not None else (),
        )

    # -- monitoring -----------------------------------------------------------------------

    async def _monitor(self) -> None:
        """While idle: drain the sensors, look at the camera (5 Hz, for rates and the live
        pose). Always: each sensor's achieved rate over 1 s windows."""
        loop = asyncio.get_running_loop()
        last_counts = dict(self.sampler.sample_counts)
        last_t = self.clock.now_ns()
        last_seq = self._camera_seq
        next_rates = last_t + 1_000_000_000
        while True:
            await asyncio.sleep(0.2)
            if not self.recording:
                self.sampler.discard_until(self.clock.now_ns())
                if self.rig.camera is not None:
                    frame = await loop.run_in_executor(self._grab, self.rig.camera.latest)
                    if frame is not None:
                        self._camera_seq = (self.clock.now_ns(), frame.seq)
                        self._feed_pose(frame)
            now = self.clock.now_ns()
            if now < next_rates:
                continue
            dt = (now - last_t) / 1e9
            counts = dict(self.sampler.sample_counts)
            rates = {k: (counts[k] - last_counts[k]) / dt for k in counts}
            if self._camera_seq is not None and last_seq is not None:
                frames = self._camera_seq[1] - last_seq[1]
                span = (self._camera_seq[0] - last_seq[0]) / 1e9
                rates["camera"] = frames / span if span > 0 else 0.0
            self.rates = rates
            last_counts, last_t, last_seq = counts, now, self._camera_seq
            next_rates = now + 1_000_000_000

    # -- loops ------------------------------------------------------------------------

    async def _arbiter_loop(self) -> None:
        while True:
            await sleep_until_ns(self.arbiter.next_deadline(self.clock.now_ns()))
            self.arbiter.update(self.clock.now_ns())

    async def _autopilot(self, drive: DriveSource) -> None:
        while True:
            cmd = drive(self.clock.now_ns())
            if cmd is None:
                self.arbiter.stop(self.clock.now_ns())
                return
            if not self.arbiter.estopped:
                if self.arbiter.rearm_needed:  # the robot drives itself: a stall, not a station
                    self.arbiter.stop(self.clock.now_ns())
                self.arbiter.command(cmd[0], cmd[1], self.clock.now_ns())
            await asyncio.sleep(COMMAND_PERIOD_S)

    async def _watchdog(self, interval: float) -> None:
        while True:
            if not self.fault:  # a daemon that cannot do its job is left for systemd to restart
                self.notifier.watchdog()
            await asyncio.sleep(interval)

    def set_fault(self, why: str) -> None:
        """The daemon cannot do its job: stop feeding the watchdog (or, without one, stop)."""
        self.fault = why
        if self.notifier.watchdog_interval_s:
            log.critical("%s: no longer feeding the watchdog, so systemd restarts robotd", why)
        else:
            log.critical("%s: stopping (no watchdog to restart robotd)", why)
            self._exit_code = 1
            self.request_stop()

    def request_stop(self) -> None:
        self._stop.set()

    async def run(
        self,
        *,
        record_label: str | None = None,
        duration_s: float | None = None,
        drive: DriveSource | None = None,
        extra: list[Callable[[], Coroutine[None, None, None]]] | None = None,
    ) -> int:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self.request_stop)
        self.recover()
        tasks = [asyncio.create_task(self._arbiter_loop()), asyncio.create_task(self._monitor())]
        if self.notifier.watchdog_interval_s:
            tasks.append(asyncio.create_task(self._watchdog(self.notifier.watchdog_interval_s)))
        for start in extra or []:
            tasks.append(asyncio.create_task(start()))
        try:
            if record_label is not None:
                sid = self.start_session(record_label)
                print(f"recording session {sid}", flush=True)
            if drive is not None:
                tasks.append(asyncio.create_task(self._autopilot(drive)))
            self.notifier.ready("recording" if record_label is not None else "idle")
            if duration_s is not None:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._stop.wait(), duration_s)
            else:
                await self._stop.wait()
            self.notifier.stopping()
            self.arbiter.estop(self.clock.now_ns())
            await self.stop_session("duration" if not self._stop.is_set() else "shutdown")
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            self.rig.close()
            self._io.shutdown(wait=True)
            self._grab.shutdown(wait=True)
            self._sync.shutdown(wait=True)
            if self.live_pose is not None:
                self.live_pose.close()
        return self._exit_code
