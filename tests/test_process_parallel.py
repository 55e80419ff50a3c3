"""station process in parallel: a local pool and a Dask cluster give what the serial run gives."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from odomlab_testkit.sessions import Sim, SimSessions
from station.report.timings import TIMINGS, comparable_outputs
from tests.conftest import station

# the calibrated kinematics wait for the fit, icp and generalized share one task; few
# methods, as the figures (not the tasks) take most of a short run's time
METHODS = ["rotary", "calibrated", "icp", "generalized"]
#: one of the runs; test_dataset's session without the camera too
SQUARE = Sim(10, camera=False, seed=1, drive="square")


@pytest.fixture(scope="module")
def sessions(sim_sessions: SimSessions) -> list[Path]:
    """A calibration session and two short ones, with LiDAR, without the camera (fast)."""
    runs = {
        "cal": Sim(10, camera=False, drive="umbmark_ccw"),
        "run1": SQUARE,
        "run2": Sim(10, camera=False, seed=2, drive="figure8"),
    }
    return list(sim_sessions.many(runs).values())


def _outputs(out: Path) -> dict[str, bytes]:
    """Every file the run wrote but its timings (which must be there, and apart)."""
    timings = json.loads((out / TIMINGS).read_text())
    assert all(s["maps_s"] > 0 for s in timings["sessions"])
    files = comparable_outputs(out)
    assert "results.json" in files and "report.html" in files
    assert b"cpu_s" not in files["results.json"] and b"maps_s" not in files["results.json"]
    return files


def test_pool_and_dask_cluster_give_the_serial_results(
    sessions: list[Path], tmp_path: Path
) -> None:
    from distributed import LocalCluster

    args = [*(str(s) for s in sessions), "--methods", ",".join(METHODS)]
    serial = tmp_path / "serial"
    r = station("process", *args, "--workers", "1", "-o", str(serial), timeout=300)
    assert r.returncode == 0, r.stderr
    results = json.loads((serial / "results.json").read_text())
    assert [s["id"] for s in results["sessions"]] == [
        json.loads((s / "manifest.json").read_text())["id"] for s in sessions[1:]
    ]
    for s in results["sessions"]:
        assert list(s["methods"]) == METHODS  # all of them, in the registry's order
        assert s["maps"] is not None
    pool = tmp_path / "pool"
    r = station("process", *args, "--workers", "2", "-o", str(pool), timeout=300)
    assert r.returncode == 0, r.stderr
    assert _outputs(pool) == _outputs(serial)
    # threads in this process: quick to start; the tasks still reach them over TCP, pickled
    with LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=False,
        protocol="tcp",
        host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:
        dask = tmp_path / "dask"
        r = station(
            "process", *args, "--scheduler", cluster.scheduler_address, "-o", str(dask),
            timeout=300,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
    assert _outputs(dask) == _outputs(serial)


def test_bad_input_in_a_worker_is_one_line_and_exit_2(sessions: list[Path], tmp_path: Path) -> None:
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "manifest.json").write_text("{ not json")
    r = station("process", str(sessions[1]), str(broken), "--workers", "2", "-o", str(tmp_path))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and str(broken) in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    r = station("process", str(sessions[1]), "--workers", "0", "-o", str(tmp_path))
    assert r.returncode == 2 and "--workers must be >= 1" in r.stderr
