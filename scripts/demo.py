"""The main job: the whole loop on the simulated rig, over the real control link.

1. fresh CurveZMQ keys for a robot and a station (the robot authorizes the station);
2. ``robotd`` on the simulated rig, bound to loopback, the robot set down at
   the figure eight's start mark; ``station drive --pattern figure8 --record
   calibration``: the session the kinematics are calibrated on;
3. the robot carried back to the middle of the arena (the simulated rig
   restarted there: open loop, with slip, a run does not end where it began,
   and the next would leave the arena), then ``station drive --script
   examples/demo-path.toml --record demo``: about a minute of scripted
   driving while the robot records a session;
4. ``station pull --all``: the archives are downloaded, verified (SHA-256) and unpacked;
5. ``station inspect`` on the local copies;
6. ``station process``: ground truth from the overhead camera, every odometry
   method, the evaluation, and ``report.html``.

Every process it starts is stopped on exit, Ctrl-C included. The keys, ports and
robotd are ``odomlab_testkit.robotd``'s, as in the tests.
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from odomlab_testkit.robotd import Keys, Robotd, fresh_keys  # noqa: E402
from robot.config import SimRobotConfig  # noqa: E402
from shared.drive_patterns import PATTERNS  # noqa: E402


class Demo:
    def __init__(self, root: Path) -> None:
        self.root = root
        self.keys: Keys | None = None
        self.robot: Robotd | None = None

    def run(self, *cmd: str, capture: bool = False) -> str:
        assert self.robot is not None
        print(f"$ {' '.join(cmd)}", flush=True)
        r = subprocess.run(
            [sys.executable, "-m", *cmd],
            env=self.robot.env,
            check=True,
            stdout=subprocess.PIPE if capture else None,
            text=True,
        )
        return r.stdout or ""

    def start_robot(self, start_pose: tuple[float, float, float]) -> None:
        """robotd on the simulated rig with the robot at ``start_pose`` (the same state)."""
        config = self.root / "robot.toml"
        x, y, theta = start_pose
        config.write_text(f"[sim.robot]\nstart_pose = [{x!r}, {y!r}, {theta!r}]\n")
        rig = ("--config", str(config))
        self.robot = Robotd(
            self.root, keys=self.keys, rig_args=rig, log_mode="a", ready_timeout_s=120.0
        )

    def stop_robot(self) -> None:
        if self.robot is not None:
            self.robot.stop()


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
        demo.keys = fresh_keys(root, echo=True)
        # a figure eight first (steady turns both ways, inside the arena from its start
        # mark): the session the kinematics are calibrated on
        demo.start_robot(PATTERNS["figure8"][1])
        demo.run("station.cli", "status")
        demo.run("station.cli", "drive", "--pattern", "figure8", "--record", "calibration")
        demo.stop_robot()
        demo.start_robot(SimRobotConfig().start_pose)  # the middle of the arena, facing +x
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
        demo.run(
            "station.cli", "process", *[p["path"] for p in pulled], "--slam-experiment",
            "-o", str(report),
        )  # fmt: skip
        print(f"demo: done; the data is in {root}; the report is {report / 'report.html'}")
        return 0
    except subprocess.CalledProcessError as e:
        print(f"demo: {' '.join(map(str, e.cmd))} failed with {e.returncode}", file=sys.stderr)
        return 1
    except RuntimeError as e:  # a key command, or robotd did not start (its log is in e)
        print(f"demo: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    finally:
        demo.stop_robot()


if __name__ == "__main__":
    sys.exit(main())
