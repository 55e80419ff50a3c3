"""How long ``station`` takes to start: ``--help`` and ``session list`` beside ``python -c pass``.

Each command is run ``--runs`` times as a fresh process; the table gives the
median and the best wall time. ``session list`` talks to a real ``robotd``
(simulated rig, loopback, fresh keys), so its figure includes one round trip.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.conftest import RobotLink, cli_env  # noqa: E402 (the repository's own helpers)


def timed(cmd: list[str], runs: int, env: dict[str, str]) -> list[float]:
    out = []
    for _ in range(runs):
        t = time.perf_counter()
        subprocess.run(
            cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True
        )
        out.append(time.perf_counter() - t)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", type=int, default=10, help="runs per command (default 10)")
    args = ap.parse_args()
    py = sys.executable
    with tempfile.TemporaryDirectory() as tmp:
        link = RobotLink(Path(tmp))
        try:
            rows = {
                "python -c pass (baseline)": timed([py, "-c", "pass"], args.runs, cli_env()),
                "station --help": timed([py, "-m", "station.cli", "--help"], args.runs, cli_env()),
                "station --version": timed(
                    [py, "-m", "station.cli", "--version"], args.runs, cli_env()
                ),
                "station session list": timed(
                    [py, "-m", "station.cli", "session", "list"], args.runs, link.env
                ),
            }
        finally:
            link.stop()
    t = Table(title=f"station start-up, {args.runs} runs each (goal: under 0.5 s)")
    for col in ("command", "median s", "best s", "over baseline s"):
        t.add_column(col, justify="right" if col != "command" else "left")
    base = statistics.median(next(iter(rows.values())))
    for name, times in rows.items():
        med = statistics.median(times)
        t.add_row(name, f"{med:.3f}", f"{min(times):.3f}", f"{med - base:+.3f}")
    Console().print(t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
