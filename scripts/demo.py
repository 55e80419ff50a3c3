"""The main job: the simulated rig end to end.

Starts the real ``robotd`` on the simulated rig, records a session while it
drives a scripted figure eight, stops it, and prints the session's summary
with ``station inspect``. Every process it starts is stopped on exit, Ctrl-C
included.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dir", type=Path, default=REPO / "demo-data", help="where the data goes")
    ap.add_argument("--seconds", type=float, default=30.0)
    args = ap.parse_args()
    state = args.dir / "robot"
    if state.exists():
        shutil.rmtree(state)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [
        sys.executable,
        "-m",
        "robot.cli",
        "run",
        "--sim",
        "--state-dir",
        str(state),
        "--record",
        "demo",
        "--drive",
        "figure8",
        "--duration",
        str(args.seconds),
    ]
    print(f"demo: robotd on the simulated rig, recording {args.seconds:.0f} s of a figure eight")
    proc = subprocess.Popen(cmd, env=env)
    try:
        rc = proc.wait()
    except KeyboardInterrupt:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=15)
        return 130
    finally:
        if proc.poll() is None:
            proc.kill()
    if rc != 0:
        print(f"demo: robotd exited with {rc}", file=sys.stderr)
        return rc
    sessions = sorted((state / "sessions").iterdir())
    if not sessions:
        print("demo: no session was recorded", file=sys.stderr)
        return 1
    return subprocess.call(
        [sys.executable, "-m", "station.cli", "inspect", str(sessions[-1])], env=env
    )


if __name__ == "__main__":
    sys.exit(main())
