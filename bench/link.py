"""Benchmark the control link on loopback (prints figures, asserts nothing).

It starts a real ``robotd run --sim`` with fresh CurveZMQ keys on free loopback
ports (``odomlab_testkit.robotd``, as the tests do) and measures:

1. archive download throughput of a session of --size-gb through
   ``station.pull.pull_session`` (the code of ``station pull``), against a plain
   TCP socket copy of the same archive bytes on loopback in the same run: a
   sender thread reading them with ``archive_layout(...).read`` in 1 MiB pieces,
   a receiver writing them to a file in the same folder. Runs alternate, each
   after an ``os.sync()`` (outside the timing) so that one run's write-back does
   not land in the next; medians over --repeats. Beside MB/s: the CPU time per
   MB of every process involved (robotd and this one), which does not depend on
   what else the machine runs, and the share of the machine's CPU that other
   processes took meanwhile (on a shared machine a ratio means little without
   it). Then the same pull from a robotd run with ``--insecure``, which tells
   the cost of CurveZMQ from the cost of the rest. The session is a real one
   made by ``robotd simulate`` (camera at JPEG quality 100 and 30 Hz: about
   1 MB a record, so 1 GB takes half a minute to make).
2. drive command to motor set-point latency over --commands commands: the
   ``drive`` reply carries the robot's monotonic time of the set-point, the
   station takes ``time.monotonic_ns()`` just before sending; on one machine
   both are the same clock, so the difference is the one-way latency. Also the
   round trip, and both again while a ``station pull`` runs beside them.
3. deadman stop latency: a station process driving at 20 Hz is killed with
   SIGKILL; from the kill to the robot's first zero motor set-point (``status``
   polled every millisecond; the robot re-sets zero every 20 ms afterwards, so
   the first zero seen is the deadman's own), over --deadman-repeats kills.

    python bench/link.py [--size-gb 1] [--repeats 3] [--commands 1000] [--workdir DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import resource
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from odomlab_testkit.robotd import Robotd  # noqa: E402
from shared.archive import archive_layout  # noqa: E402
from shared.defaults import COMMAND_PERIOD_S  # noqa: E402
from shared.session import read_manifest  # noqa: E402
from station.client import RobotClient  # noqa: E402
from station.config import load_station_config  # noqa: E402
from station.pull import DEFAULT_CHUNK_BYTES, DEFAULT_WINDOW, pull_session  # noqa: E402

ENV = {**os.environ, "PYTHONPATH": str(REPO)}
PIECE = 1 << 20
#: Bytes of session per simulated second with the bench camera config (measured:
#: 1080p JPEG quality 100 of the noisy render is ~1 MB, 30 records a second).
SIM_BYTES_PER_S = 29e6
CAMERA_CONFIG = "[devices.camera]\njpeg_quality = 100\n[session]\nrate_hz = 30.0\n"
TICK = os.sysconf("SC_CLK_TCK")
console = Console()


def run(*args: str) -> subprocess.CompletedProcess[str]:
    r = subprocess.run(args, capture_output=True, text=True, env=ENV)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed: {r.stderr}")
    return r


class Robot(Robotd):
    """robotd on loopback with fresh keys (kept in --workdir), and a station config for it."""

    def __init__(
        self, root: Path, *, insecure: bool = False, ready_timeout_s: float = 60.0
    ) -> None:
        super().__init__(
            root,
            station_settings="timeout_s = 30\n",
            insecure=insecure,
            log_mode="a",
            ready_timeout_s=ready_timeout_s,
        )

    def cpu_s(self) -> float:
        """robotd's CPU time so far, all threads (the ZeroMQ I/O thread that encrypts too)."""
        fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / TICK


def make_session(sessions: Path, size_gb: float) -> str:
    """A closed simulated session of at least size_gb (kept and reused in --workdir)."""
    sid = f"bench-{round(size_gb * 1000)}MB"
    folder = sessions / sid
    if (folder / "manifest.json").exists() and read_manifest(folder).state == "closed":
        return sid
    shutil.rmtree(folder, ignore_errors=True)
    sessions.mkdir(parents=True, exist_ok=True)
    cfg = sessions.parent / "bench-camera.toml"
    cfg.write_text(CAMERA_CONFIG)
    seconds = size_gb * 1e9 / SIM_BYTES_PER_S * 1.03
    console.print(f"making a {size_gb:g} GB session ({seconds:.0f} s simulated)...")
    run(sys.executable, "-m", "robot.cli", "simulate", "--config", str(cfg),
        "--duration", f"{seconds:.1f}", "--out", str(folder), "-q")  # fmt: skip
    return sid


# -- 1. throughput ---------------------------------------------------------------------


def _machine_busy_s() -> float:
    """CPU seconds the whole machine has been busy (steal counted: it is not ours either)."""
    f = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = f[3] + f[4]
    return (sum(f[:8]) - idle) / TICK


def _own_cpu_s() -> float:
    """This process, and the children it reaped (the station pull beside the drive test)."""
    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        u = resource.getrusage(who)
        total += u.ru_utime + u.ru_stime
    return total


class CpuMeter:
    """CPU seconds of our processes (this one, robotd) and of everything else, between marks."""

    def __init__(self, robot: Robot | None) -> None:
        self.robot = robot
        self._start: tuple[float, float, float] | None = None
        self.wall = self.ours = self.others = 0.0

    def _now(self) -> tuple[float, float, float]:
        robot = self.robot.cpu_s() if self.robot is not None else 0.0
        return time.monotonic(), _own_cpu_s() + robot, _machine_busy_s()

    def start(self) -> None:
        self._start = self._now()

    def stop(self) -> None:
        assert self._start is not None
        t, ours, busy = self._now()
        self.wall = t - self._start[0]
        self.ours = ours - self._start[1]
        self.others = max(0.0, (busy - self._start[2]) - self.ours)

    @property
    def others_share(self) -> float:
        return self.others / (self.wall * (os.cpu_count() or 1)) if self.wall > 0 else 0.0


@dataclass
class Run:
    mbps: float
    cpu_ms_per_mb: float
    others_share: float


def tcp_copy(folder: Path, out: Path) -> Run:
    """The same archive bytes over a plain loopback TCP socket into a file."""
    layout = archive_layout(folder)
    srv = socket.create_server(("127.0.0.1", 0))

    def send() -> None:
        conn, _ = srv.accept()
        with conn:
            for offset in range(0, layout.size, PIECE):
                conn.sendall(layout.read(offset, PIECE))

    meter = CpuMeter(None)
    meter.start()
    sender = threading.Thread(target=send)
    sender.start()
    buf = bytearray(PIECE)
    view = memoryview(buf)
    got = 0
    with socket.create_connection(srv.getsockname()) as s, open(out, "wb", buffering=0) as f:
        while n := s.recv_into(buf):
            f.write(view[:n])
            got += n
    meter.stop()
    sender.join()
    srv.close()
    out.unlink()
    mb = got / 1e6
    return Run(mb / meter.wall, meter.ours * 1e3 / mb, meter.others_share)


def pull_run(c: RobotClient, robot: Robot, sid: str, dest: Path, chunk: int, window: int) -> Run:
    """One pull_session; the meter covers the transfer only (first to last byte written)."""
    meter = CpuMeter(robot)

    def progress(done: int, total: int) -> None:
        if done == 0:
            meter.start()
        elif done == total:
            meter.stop()

    r = pull_session(c, sid, dest, chunk_bytes=chunk, window=window, progress=progress)
    shutil.rmtree(r.path)
    mb = r.sent_bytes / 1e6
    return Run(mb / meter.wall, meter.ours * 1e3 / mb, meter.others_share)


def median_run(runs: list[Run]) -> Run:
    return Run(
        statistics.median(r.mbps for r in runs),
        statistics.median(r.cpu_ms_per_mb for r in runs),
        statistics.median(r.others_share for r in runs),
    )


def throughput(
    robot: Robot, sid: str, repeats: int, chunk: int, window: int, *, with_tcp: bool = True
) -> dict[str, Any]:
    dest = robot.state.parent / "pulled"
    folder = robot.state / "sessions" / sid
    pulls: list[Run] = []
    tcps: list[Run] = []
    with robot.client() as c:
        t0 = time.monotonic()
        info = c.call("pull_open", id=sid, timeout_s=600)  # the first open may hash it all
        open_s = time.monotonic() - t0
        for k in range(repeats):
            line = f"  run {k + 1}:"
            if with_tcp:
                os.sync()
                tcps.append(tcp_copy(folder, robot.state.parent / "tcp-copy.tar"))
                line += f" tcp {tcps[-1].mbps:.0f} MB/s,"
            os.sync()
            pulls.append(pull_run(c, robot, sid, dest, chunk, window))
            line += (
                f" pull {pulls[-1].mbps:.0f} MB/s (others used "
                f"{max(pulls[-1].others_share, tcps[-1].others_share if tcps else 0):.0%})"
            )
            console.print(line)
        # the whole command's pace once: pull_open (digest cached now), verify, unpack
        os.sync()
        t0 = time.monotonic()
        r = pull_session(c, sid, dest, chunk_bytes=chunk, window=window)
        e2e = r.bytes / (time.monotonic() - t0) / 1e6
        shutil.rmtree(r.path)
    return {
        "bytes": info["size"],
        "open_s": open_s,
        "pull": median_run(pulls),
        "tcp": median_run(tcps) if tcps else None,
        "e2e_mbps": e2e,
    }


# -- 2. drive latency ---------------------------------------------------------------------


@dataclass
class Latency:
    one_way_ms: np.ndarray
    rtt_ms: np.ndarray
    others_share: float


def drive_latency(
    robot: Robot, n: int, hz: float, while_running: subprocess.Popen[bytes] | None = None
) -> Latency:
    """n drive commands paced at hz (or until the process ends)."""
    one_way, rtt = [], []
    period = 1.0 / hz
    meter = CpuMeter(robot)
    with robot.client() as c:
        meter.start()
        next_t = time.monotonic()
        for k in range(n):
            if while_running is not None and while_running.poll() is not None:
                break
            t_send = time.monotonic_ns()
            r = c.call("drive", linear=0.1 if k % 2 else 0.12, angular=0.0)
            t_recv = time.monotonic_ns()
            one_way.append((r["motors_set_ns"] - t_send) / 1e6)
            rtt.append((t_recv - t_send) / 1e6)
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
        meter.stop()
        c.call("stop")
    # during a pull, the pulling station process is "others" too: count it out
    return Latency(np.array(one_way), np.array(rtt), meter.others_share)


def drive_during_pull(robot: Robot, sid: str) -> Latency:
    dest = robot.state.parent / "pulled-bg"
    proc = subprocess.Popen(
        [sys.executable, "-m", "station.cli", "pull", sid, "--config", str(robot.config),
         "--dest", str(dest)],
        env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        return drive_latency(robot, 1_000_000, 200.0, while_running=proc)
    finally:
        proc.wait()
        shutil.rmtree(dest, ignore_errors=True)


# -- 3. deadman -----------------------------------------------------------------------


def drive_child(config: Path) -> None:
    """The station that dies: drive at 20 Hz, a line on stdout after every accepted command."""
    with RobotClient(load_station_config(config, {})) as c:
        while True:
            c.call("drive", linear=0.2, angular=0.0)
            print("drove", flush=True)
            time.sleep(COMMAND_PERIOD_S)


def deadman(robot: Robot, repeats: int) -> tuple[list[float], list[float]]:
    """(ms from SIGKILL, ms from the last command) to the first zero motor set-point."""
    from_kill, from_cmd = [], []
    with robot.client() as c:
        for _ in range(repeats):
            child = subprocess.Popen(
                [sys.executable, __file__, "--drive-child", str(robot.config)],
                env=ENV, stdout=subprocess.PIPE, text=True,
            )  # fmt: skip
            assert child.stdout is not None
            for _line in range(10):  # half a second of driving, confirmed command by command
                child.stdout.readline()
            time.sleep(random.uniform(0.0, COMMAND_PERIOD_S))  # a random phase between two commands
            t_kill = time.monotonic_ns()
            child.send_signal(signal.SIGKILL)
            while True:
                t = c.call("status")
                d = t["drive"]
                if d["left"] == 0.0 and d["right"] == 0.0 and d["motors_set_ns"] > t_kill:
                    break
                time.sleep(0.001)
            last_cmd_ns = t["t_ns"] - d["last_command_age_s"] * 1e9
            from_kill.append((d["motors_set_ns"] - t_kill) / 1e6)
            from_cmd.append((d["motors_set_ns"] - last_cmd_ns) / 1e6)
            child.wait()
    return from_kill, from_cmd


# -- report -----------------------------------------------------------------------------


@contextmanager
def workdir(path: Path | None) -> Iterator[Path]:
    if path is not None:
        path.mkdir(parents=True, exist_ok=True)
        yield path
        return
    tmp = Path(tempfile.mkdtemp(prefix="odomlab-bench-link-"))
    try:
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if len(a) else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--size-gb", type=float, default=1.0, help="session size for the throughput")
    ap.add_argument("--repeats", type=int, default=3, help="throughput runs (median)")
    ap.add_argument("--commands", type=int, default=1000, help="drive commands for the latency")
    ap.add_argument("--deadman-repeats", type=int, default=5)
    ap.add_argument("--chunk-kib", type=int, default=DEFAULT_CHUNK_BYTES >> 10)
    ap.add_argument("--window", type=int, default=DEFAULT_WINDOW)
    ap.add_argument(
        "--workdir", type=Path, help="robot state, session and downloads here (kept, reused)"
    )
    ap.add_argument("--json", action="store_true", help="also print the figures as JSON")
    ap.add_argument("--drive-child", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.drive_child is not None:
        drive_child(args.drive_child)
        return

    chunk = args.chunk_kib << 10
    load0 = os.getloadavg()[0]
    with workdir(args.workdir) as root:
        console.print(f"work folder {root} (load average {load0:.2f})")
        sid = make_session(root / "robot" / "sessions", args.size_gb)
        robot = Robot(root)
        try:
            console.print(
                f"1. throughput: {args.repeats} runs, chunk {args.chunk_kib} KiB, "
                f"window {args.window}"
            )
            tp = throughput(robot, sid, args.repeats, chunk, args.window)
            console.print(f"2. drive latency: {args.commands} commands at 100 Hz, then in a pull")
            idle = drive_latency(robot, args.commands, 100.0)
            busy = drive_during_pull(robot, sid)
            console.print(f"3. deadman: {args.deadman_repeats} kills")
            dm_kill, dm_cmd = deadman(robot, args.deadman_repeats)
        finally:
            robot.stop()
        console.print("1b. throughput without CurveZMQ (robotd --insecure)")
        robot = Robot(root, insecure=True)
        try:
            tp_plain = throughput(robot, sid, args.repeats, chunk, args.window, with_tcp=False)
        finally:
            robot.stop()

    pull, tcp, plain = tp["pull"], tp["tcp"], tp_plain["pull"]
    ratio = pull.mbps / tcp.mbps
    t = Table(
        title=f"control link on loopback ({os.cpu_count()} CPUs, load average "
        f"{load0:.2f} -> {os.getloadavg()[0]:.2f})",
        caption="others' CPU: the share of the machine other processes used meanwhile",
    )
    for col in ("figure", "measured", "baseline / goal", "goal met", "others' CPU"):
        t.add_column(col)

    def yes(ok: bool) -> str:
        return "[green]yes[/]" if ok else "[red]no[/]"

    def share(x: float) -> str:
        return f"{x:.0%}"

    size = f"{tp['bytes'] / 1e9:.2f} GB"
    t.add_row(f"pull_open, first (robot hashes {size})", f"{tp['open_s']:.2f} s", "", "", "")
    t.add_row(
        f"plain TCP copy, {size}",
        f"{tcp.mbps:.0f} MB/s, {tcp.cpu_ms_per_mb:.2f} ms CPU/MB",
        "baseline",
        "",
        share(tcp.others_share),
    )
    t.add_row(
        "station pull, CurveZMQ (transfer)",
        f"{pull.mbps:.0f} MB/s ({ratio:.0%}), {pull.cpu_ms_per_mb:.2f} ms CPU/MB",
        ">= 80 % of TCP",
        yes(ratio >= 0.8),
        share(pull.others_share),
    )
    t.add_row(
        "station pull, --insecure (transfer)",
        f"{plain.mbps:.0f} MB/s ({plain.mbps / tcp.mbps:.0%}), {plain.cpu_ms_per_mb:.2f} ms CPU/MB",
        "(tells what CurveZMQ costs)",
        "",
        share(plain.others_share),
    )
    t.add_row(
        "station pull, whole call", f"{tp['e2e_mbps']:.0f} MB/s", "(+ verify, unpack)", "", ""
    )
    for name, lat in (("", idle), (" during a pull", busy)):
        ow, rtt = lat.one_way_ms, lat.rtt_ms
        t.add_row(
            f"drive -> motors set{name}, p50 / p99 (n={len(ow)})",
            f"{pct(ow, 50):.2f} / {pct(ow, 99):.2f} ms",
            "p99 <= 5 ms",
            yes(pct(ow, 99) <= 5.0),
            share(lat.others_share),
        )
        t.add_row(
            f"drive round trip{name}, p50 / p99",
            f"{pct(rtt, 50):.2f} / {pct(rtt, 99):.2f} ms",
            "",
            "",
            "",
        )
    t.add_row(
        f"deadman: SIGKILL -> motors 0, median / max (n={len(dm_kill)})",
        f"{statistics.median(dm_kill):.0f} / {max(dm_kill):.0f} ms",
        "<= 500 ms",
        yes(max(dm_kill) <= 500.0),
        "",
    )
    t.add_row(
        "deadman: last command -> motors 0, median / max",
        f"{statistics.median(dm_cmd):.0f} / {max(dm_cmd):.0f} ms",
        "deadman_s = 500 ms",
        "",
        "",
    )
    console.print(t)
    if args.json:

        def lat_json(lat: Latency) -> dict[str, float]:
            return {
                "p50_ms": pct(lat.one_way_ms, 50),
                "p99_ms": pct(lat.one_way_ms, 99),
                "rtt_p50_ms": pct(lat.rtt_ms, 50),
                "rtt_p99_ms": pct(lat.rtt_ms, 99),
                "others_share": lat.others_share,
            }

        figures = {
            "throughput": {
                "bytes": tp["bytes"],
                "open_s": tp["open_s"],
                "tcp": asdict(tcp),
                "pull": asdict(pull),
                "pull_insecure": asdict(plain),
                "whole_call_mbps": tp["e2e_mbps"],
            },
            "drive": lat_json(idle),
            "drive_during_pull": lat_json(busy),
            "deadman_from_kill_ms": dm_kill,
            "deadman_from_last_command_ms": dm_cmd,
        }
        print(json.dumps(figures, indent=2))


if __name__ == "__main__":
    main()
