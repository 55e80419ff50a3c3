"""The main job: the whole loop on the simulated rig, over the real control link.

1. fresh CurveZMQ keys for a robot and a station (the robot authorizes the station);
2. ``robotd`` on the simulated rig, bound to loopback;
3. ``station drive --script examples/demo-path.toml --record demo``: about a
   minute of scripted driving while the robot records a session;
   (after a figure eight, the session the kinematics are calibrated on);
4. ``station pull --all``: the archives are downloaded, verified (SHA-256) and unpacked;
5. ``station inspect`` on the local copies;
6. ``station process``: ground truth from the overhead camera, every odometry
   method, the evaluation, and ``report.html``.

Every process it starts is stopped on exit, Ctrl-C included.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class Demo:
    def __init__(self, root: Path) -> None:
        self.root = root
        self.robot_state = root / "robot"
        self.station_keys = root / "station-keys"
        self.data = root / "station-data"
        self.procs: list[subprocess.Popen[bytes]] = []
        self.env = {**os.environ, "PYTHONPATH": str(REPO)}
        self.env["ODOMLAB_STATION_CONFIG"] = str(root / "station.toml")

    def run(self, *cmd: str, capture: bool = False) -> str:
        print(f"$ {' '.join(cmd)}", flush=True)
        r = subprocess.run(
            [sys.executable, "-m", *cmd],
            env=self.env,
            check=True,
            stdout=subprocess.PIPE if capture else None,
            text=True,
        )
        return r.stdout or ""

    def start_robot(self) -> tuple[int, int]:
        control, telemetry = free_port(), free_port()
        cmd = [
            sys.executable,
            "-m",
            "robot.cli",
            "run",
            "--sim",
            "--state-dir",
            str(self.robot_state),
            "--control-port",
            str(control),
            "--telemetry-port",
            str(telemetry),
        ]
        log = open(self.root / "robotd.log", "wb")  # noqa: SIM115 (lives as long as robotd)
        self.procs.append(subprocess.Popen(cmd, env=self.env, stdout=log, stderr=log))
        return control, telemetry

    def wait_for_robot(self, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.procs[0].poll() is not None:
                raise SystemExit(f"robotd exited; see {self.root / 'robotd.log'}")
            r = subprocess.run(
                [sys.executable, "-m", "station.cli", "status", "--json", "--timeout", "1"],
                env=self.env,
                capture_output=True,
            )
            if r.returncode == 0:
                return
        raise SystemExit("robotd did not answer in time")

    def stop_all(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dir", type=Path, default=REPO / "demo-data", help="where the data goes")
    ap.add_argument("--script", type=Path, default=REPO / "examples" / "demo-path.toml")
    args = ap.parse_args()
    root = args.dir.resolve()
    if root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True)
    demo = Demo(root)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        demo.run("robot.cli", "keys", "init", "--sim", "--state-dir", str(demo.robot_state))
        demo.run("station.cli", "keys", "init", "--keys-dir", str(demo.station_keys))
        demo.run(
            "robot.cli",
            "keys",
            "authorize",
            "--sim",
            "--state-dir",
            str(demo.robot_state),
            str(demo.station_keys / "station.key"),
        )
        control, telemetry = demo.start_robot()
        (root / "station.toml").write_text(
            f'robot = "127.0.0.1"\ncontrol_port = {control}\ntelemetry_port = {telemetry}\n'
            f'robot_key = "{demo.robot_state / "keys" / "robot.key"}"\n'
            f'keys_dir = "{demo.station_keys}"\ndata_dir = "{demo.data}"\n'
        )
        demo.wait_for_robot()
        demo.run("station.cli", "status")
        # a figure eight first (steady turns both ways, and it stays in the arena from the
        # middle): the session the kinematics are calibrated on
        demo.run("station.cli", "drive", "--pattern", "figure8", "--record", "calibration")
        demo.run("station.cli", "drive", "--script", str(args.script), "--record", "demo")
        pulled = json.loads(demo.run("station.cli", "pull", "--all", "--json", capture=True))
        for p in pulled:
            print(
                f"pulled {p['id']}: {p['bytes'] / 1e6:.1f} MB, sha256 {p['sha256'][:16]}... "
                f"verified, unpacked to {p['path']}"
            )
        for p in pulled:
            demo.run("station.cli", "inspect", p["path"])
        report = root / "report"
        demo.run("station.cli", "process", *[p["path"] for p in pulled], "-o", str(report))
        print(f"demo: done; the data is in {root}; the report is {report / 'report.html'}")
        return 0
    except subprocess.CalledProcessError as e:
        print(f"demo: {' '.join(map(str, e.cmd))} failed with {e.returncode}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    finally:
        demo.stop_all()


if __name__ == "__main__":
    sys.exit(main())
