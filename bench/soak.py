"""Soak the daemon: hours of recording under a polling station, pulls and a hostile peer.

A real ``robotd run --sim`` (camera at 1080p, records at 10 Hz) on loopback with
fresh keys (bench/link.py's ``Robot``) records for --minutes. All along:
- a station polls ``status`` at 5 Hz (its own client; reply times and failures);
- every --pull-every minutes the session is stopped and a new one started at
  once, and the stopped one is pulled (``station.pull.pull_session``, as
  ``station pull`` does) while the next records, checked by ``station verify``'s
  code and read back: records kept (readable in the pulled copy) against the
  records the robot said it wrote and against minutes x rate; then the pulled
  copy and the robot's session are deleted (the disk stays bounded);
- a hostile peer fuzzes the control port: raw TCP connections sending garbage
  bytes (no CurveZMQ handshake), and an *authorized* station sending random
  msgpack: garbage frames, requests for unknown ops, and the read-only ops with
  random arguments (nested at most --fuzz-depth; the state-changing ops are
  left out, or the fuzzer would stop the soak's own session).
Beside the daemon's figures, measured in the same run:
- late ticks: a bare asyncio loop (bench/sampler.py's) sleeping to 10 Hz
  deadlines in its own process for as long, on the same loaded machine;
- memory: robotd's RSS at the start (after --warmup s) and at the end, every
  minute in between (goal: no growth beyond 5 %).

    python bench/soak.py [--minutes 60] [--pull-every 5] [--workdir DIR]
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import zmq
from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "bench")]

from link import ENV, Robot  # noqa: E402

from shared.keys import load_public, load_secret  # noqa: E402
from shared.protocol import PROTOCOL_VERSION  # noqa: E402
from shared.session import SessionReader  # noqa: E402
from station.client import RobotError, RobotTimeout  # noqa: E402
from station.config import load_station_config  # noqa: E402
from station.pull import pull_session  # noqa: E402
from station.verify import verify_session  # noqa: E402

console = Console(width=120)
RATE_HZ = 10.0
READ_ONLY_OPS = ("status", "config", "session_list", "session_info", "pull_chunk", "pull_open")


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


@dataclass
class Poller:
    """A station polling ``status`` at 5 Hz."""

    robot: Robot
    stop: threading.Event
    replies_ms: list[float] = field(default_factory=list)
    failures: int = 0

    def run(self) -> None:
        with self.robot.client() as c:
            next_t = time.monotonic()
            while not self.stop.is_set():
                t0 = time.monotonic()
                try:
                    c.call("status", timeout_s=5.0)
                    self.replies_ms.append((time.monotonic() - t0) * 1e3)
                except (RobotTimeout, RobotError):
                    self.failures += 1
                next_t += 0.2
                self.stop.wait(max(0.0, next_t - time.monotonic()))


def _random_value(rng: random.Random, depth: int) -> Any:
    kind = rng.randrange(9 if depth > 0 else 6)
    if kind == 0:
        return rng.randrange(-(2**63), 2**63)
    if kind == 1:
        return rng.random() * 10 ** rng.randrange(-5, 300)
    if kind == 2:
        return rng.randbytes(rng.randrange(64)).decode("latin-1")
    if kind == 3:
        return rng.randbytes(rng.randrange(256))
    if kind == 4:
        return rng.choice([None, True, False, float("nan"), float("inf")])
    if kind == 5:
        return rng.choice(["", "../../x", "a" * 100, "café", "\x00"])
    if kind in (6, 7):
        return [_random_value(rng, depth - 1) for _ in range(rng.randrange(5))]
    return {
        rng.choice(["id", "offset", "length", "x", str(rng.random())]): _random_value(
            rng, depth - 1
        )
        for _ in range(rng.randrange(5))
    }


@dataclass
class Fuzzer:
    """Garbage to the control port, from a stranger and from an authorized station."""

    robot: Robot
    stop: threading.Event
    depth: int
    rate_hz: float = 50.0
    sent: int = 0
    raw_connections: int = 0
    replies: int = 0
    errors: list[str] = field(default_factory=list)

    def _message(self, rng: random.Random) -> bytes:
        k = rng.randrange(4)
        if k == 0:
            return rng.randbytes(rng.randrange(1, 2000))
        if k == 1:
            return msgspec.msgpack.encode(_random_value(rng, self.depth))
        op = rng.choice(READ_ONLY_OPS) if k == 2 else rng.choice(["nope", "", "x" * 300])
        req: dict[str, Any] = {"v": rng.choice([PROTOCOL_VERSION] * 5 + [0, 99])}
        req["id"] = rng.randrange(2**31)
        req |= {"op": op, "args": _random_value(rng, self.depth) if rng.random() < 0.3 else {}}
        if isinstance(req["args"], dict) and op == "pull_chunk" and rng.random() < 0.5:
            req["args"] = {"id": "x", "offset": rng.randrange(-5, 2**40), "length": 4096}
        return msgspec.msgpack.encode(req)

    def _raw(self, rng: random.Random, port: int) -> None:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1) as s:
                s.sendall(rng.randbytes(rng.randrange(1, 4096)))
            self.raw_connections += 1
        except OSError as e:
            self.errors.append(f"raw connect: {e}")

    def run(self) -> None:
        rng = random.Random(1)
        cfg = load_station_config(self.robot.config, {})
        public, secret = load_secret(cfg.keys_path / "station.key_secret")
        ctx = zmq.Context()
        sock = ctx.socket(zmq.DEALER)
        sock.curve_publickey, sock.curve_secretkey = public, secret
        sock.curve_serverkey = load_public(cfg.robot_key_path)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, 8 << 20)
        sock.connect(f"tcp://127.0.0.1:{cfg.control_port}")
        try:
            while not self.stop.is_set():
                if rng.random() < 0.05:
                    self._raw(rng, cfg.control_port)
                sock.send(self._message(rng))
                self.sent += 1
                while sock.poll(0):
                    sock.recv_multipart()
                    self.replies += 1
                self.stop.wait(1 / self.rate_hz)
        finally:
            sock.close(0)
            ctx.term()


def bare_loop(seconds: float) -> subprocess.Popen[str]:
    """bench/sampler.py's bare asyncio loop at RATE_HZ, in its own process, for ``seconds``."""
    code = (
        "import asyncio, json, sys; sys.path.insert(0, sys.argv[1]); "
        "from sampler import _bare_loop; "
        "print(json.dumps(asyncio.run(_bare_loop(float(sys.argv[2]), float(sys.argv[3])))))"
    )
    return subprocess.Popen(
        [sys.executable, "-c", code, str(REPO / "bench"), str(RATE_HZ), str(seconds)],
        stdout=subprocess.PIPE,
        text=True,
        env=ENV,
    )


@dataclass
class Segment:
    id: str
    robot_records: int  # what the robot said at stop
    expected: int  # seconds recorded x rate
    kept: int = 0  # readable in the pulled, verified copy
    framed: int = 0  # of those, records that carry their camera frame
    missing: int = 0
    late_ticks: int = 0
    verified: bool = False
    pull_s: float = 0.0
    note: str = ""


def pull_and_check(robot: Robot, seg: Segment, dest: Path) -> None:
    t0 = time.monotonic()
    try:
        with robot.client() as c:
            r = pull_session(c, seg.id, dest)
            seg.pull_s = time.monotonic() - t0
            v = verify_session(Path(r.path))
            reader = SessionReader(Path(r.path))
            seg.verified = v.ok
            seg.kept = reader.damage.records
            seg.framed = sum(e.camera for e in reader.index())
            seg.missing = reader.damage.missing
            seg.late_ticks = reader.manifest.counts.late_ticks
            c.call("session_delete", id=seg.id)
        shutil.rmtree(r.path)
    except (RobotError, RobotTimeout, OSError, ValueError) as e:
        seg.note = f"{type(e).__name__}: {e}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--pull-every", type=float, default=5.0, metavar="MIN")
    ap.add_argument("--warmup", type=float, default=30.0, metavar="S", help="before RSS at start")
    ap.add_argument("--fuzz-depth", type=int, default=6, help="nesting of the random msgpack")
    ap.add_argument("--fuzz-rate", type=float, default=50.0, help="messages/s (0: no fuzzing)")
    ap.add_argument("--workdir", type=Path, help="keep everything here (default: a temp dir)")
    ap.add_argument("--json", type=Path, help="also write the figures as JSON")
    args = ap.parse_args()
    root = args.workdir or Path(tempfile.mkdtemp(prefix="odomlab-soak-"))
    root.mkdir(parents=True, exist_ok=True)
    total_s = args.minutes * 60
    robot = Robot(root, ready_timeout_s=180)  # a loaded machine starts it slowly
    stop = threading.Event()
    poller = Poller(robot, stop)
    fuzzer = Fuzzer(robot, stop, args.fuzz_depth, args.fuzz_rate)
    baseline = bare_loop(total_s)
    workers = (poller, fuzzer) if args.fuzz_rate > 0 else (poller,)
    threads = [threading.Thread(target=x.run, daemon=True) for x in workers]
    segments: list[Segment] = []
    pulls: list[threading.Thread] = []
    rss: list[tuple[float, float]] = []
    try:
        with robot.client() as c:
            sid = c.call("session_start", label="soak")["id"]
            seg_t0 = t0 = time.monotonic()
            for t in threads:
                t.start()
            next_rss = t0 + args.warmup
            while (now := time.monotonic()) < t0 + total_s:
                if now >= next_rss:
                    rss.append((now - t0, rss_mb(robot.proc.pid)))
                    next_rss += 60
                last = now >= t0 + total_s - 1
                if now - seg_t0 >= args.pull_every * 60 or last:
                    summary = c.call("session_stop")
                    seg = Segment(sid, summary["records"], round((now - seg_t0) * RATE_HZ))
                    segments.append(seg)
                    if not last:
                        sid = c.call("session_start", label="soak")["id"]
                        seg_t0 = time.monotonic()
                    th = threading.Thread(target=pull_and_check, args=(robot, seg, root / "data"))
                    th.start()
                    pulls.append(th)
                    console.print(
                        f"{(now - t0) / 60:5.1f} min: segment {seg.id}: {seg.robot_records} "
                        f"records; RSS {rss_mb(robot.proc.pid):.0f} MB; fuzzer sent "
                        f"{fuzzer.sent}; status polls {len(poller.replies_ms)} "
                        f"({poller.failures} failed)"
                    )
                    if last:
                        break
                time.sleep(0.5)
            rss.append((time.monotonic() - t0, rss_mb(robot.proc.pid)))
        stop.set()
        for th in [*threads, *pulls]:
            th.join()
        base_out, _ = baseline.communicate(timeout=total_s + 60)
        alive = robot.proc.poll() is None
    finally:
        stop.set()
        robot.stop()
    base = [float(x) for x in json.loads(base_out)]
    report(args, segments, rss, poller, fuzzer, base, alive)


def report(
    args: argparse.Namespace,
    segments: list[Segment],
    rss: list[tuple[float, float]],
    poller: Poller,
    fuzzer: Fuzzer,
    base: list[float],
    alive: bool,
) -> None:
    t = Table(title=f"soak: {args.minutes:g} min at {RATE_HZ:g} Hz with the camera")
    cols = ["segment", "expected", "robot wrote", "kept", "with frame", "missing", "late"]
    cols.append("verified")
    for col in cols:
        t.add_column(col)
    for s in segments:
        t.add_row(
            s.id[-22:],
            str(s.expected),
            str(s.robot_records),
            str(s.kept),
            str(s.framed),
            str(s.missing),
            str(s.late_ticks),
            "yes" if s.verified else f"NO {s.note}",
        )
    console.print(t)
    expected = sum(s.expected for s in segments)
    wrote = sum(s.robot_records for s in segments)
    kept = sum(s.kept for s in segments)
    late = sum(s.late_ticks for s in segments)
    base_late = sum(x > 0.5 * 1e3 / RATE_HZ for x in base)
    growth = (rss[-1][1] / rss[0][1] - 1) * 100 if len(rss) > 1 else float("nan")
    polls = sorted(poller.replies_ms)
    p99 = polls[min(len(polls) - 1, int(0.99 * len(polls)))] if polls else float("nan")
    f = Table(title="figures", show_header=False)
    f.add_column("what", style="bold")
    f.add_column("value")
    f.add_row("records kept / robot wrote / expected", f"{kept} / {wrote} / {expected}")
    framed = sum(s.framed for s in segments)
    f.add_row("kept records with their frame", f"{framed} of {kept} ({framed / max(kept, 1):.2%})")
    f.add_row("robotd alive at the end", "yes" if alive else "NO")
    f.add_row(
        "late ticks: robotd vs bare loop",
        f"{late} of {wrote} ({late / max(wrote, 1):.2%}) vs {base_late} of {len(base)} "
        f"({base_late / max(len(base), 1):.2%})",
    )
    f.add_row(
        "robotd RSS start -> end",
        f"{rss[0][1]:.0f} -> {rss[-1][1]:.0f} MB ({growth:+.1f} %, goal <= +5 %)" if rss else "-",
    )
    f.add_row("RSS every minute (MB)", " ".join(f"{m:.0f}" for _t, m in rss))
    f.add_row(
        "status polls at 5 Hz",
        f"{len(polls)} answered, {poller.failures} failed; median "
        f"{statistics.median(polls) if polls else float('nan'):.1f} ms, p99 {p99:.1f} ms",
    )
    f.add_row(
        "hostile peer",
        f"{fuzzer.sent} random messages ({fuzzer.replies} answered), "
        f"{fuzzer.raw_connections} raw garbage connections, {len(fuzzer.errors)} connect errors",
    )
    console.print(f)
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "segments": [s.__dict__ for s in segments],
                    "rss_mb": rss,
                    "polls": len(polls),
                    "poll_failures": poller.failures,
                    "poll_p99_ms": p99,
                    "fuzz_sent": fuzzer.sent,
                    "fuzz_replies": fuzzer.replies,
                    "raw_connections": fuzzer.raw_connections,
                    "baseline_late": base_late,
                    "baseline_ticks": len(base),
                    "alive": alive,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
