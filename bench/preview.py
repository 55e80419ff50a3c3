"""Does the camera preview make the sampler's ticks late? The same recording with and without.

Each run starts a real ``robotd`` (simulated rig, loopback), records a session
for ``--seconds``, and in the "with" run a station asks for a preview at
``--rate`` Hz meanwhile (twice the robot's limit of 5 new pictures a second,
by default), as ``station bridge`` does. The table gives the session's late
ticks (the sampler's own count) beside the run without the preview.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from station.client import RobotError  # noqa: E402
from tests.conftest import RobotLink  # noqa: E402 (the repository's own helpers)


def run(seconds: float, preview_hz: float) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        link = RobotLink(Path(tmp))
        try:
            with link.client() as c:  # type: ignore[attr-defined]
                c.call("session_start", label="bench")
                stop = threading.Event()
                latencies: list[float] = []
                new: set[int] = set()

                def ask() -> None:
                    with link.client() as p:  # type: ignore[attr-defined]
                        while not stop.wait(1 / preview_hz):
                            t = time.perf_counter()
                            try:
                                pic = p.call("preview", max_width=640)
                            except RobotError:  # no frame yet (the session's first)
                                continue
                            latencies.append(time.perf_counter() - t)
                            new.add(pic["seq"])

                th = threading.Thread(target=ask) if preview_hz > 0 else None
                if th is not None:
                    th.start()
                time.sleep(seconds)
                stop.set()
                if th is not None:
                    th.join()
                s = c.call("session_stop")
                info = c.call("session_info", id=s["id"])
        finally:
            link.stop()
    counts = info["counts"]
    return {
        "records": counts["records"],
        "late": counts["late_ticks"],
        "previews": len(latencies),
        "new_pictures_hz": len(new) / seconds,
        "median_ms": statistics.median(latencies) * 1e3 if latencies else float("nan"),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=20.0, help="recording length (default 20)")
    ap.add_argument("--rate", type=float, default=10.0, help="previews asked per s (default 10)")
    args = ap.parse_args()
    rows = {"without preview": run(args.seconds, 0.0), "with preview": run(args.seconds, args.rate)}
    t = Table(title=f"sampler late ticks, {args.seconds:g} s recording, simulated rig")
    for col in ("run", "records", "late ticks", "previews asked", "new pictures/s", "preview ms"):
        t.add_column(col, justify="left" if col == "run" else "right")
    for name, r in rows.items():
        t.add_row(
            name,
            str(r["records"]),
            str(r["late"]),
            str(r["previews"]),
            f"{r['new_pictures_hz']:.1f}",
            f"{r['median_ms']:.1f}",
        )
    Console().print(t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
