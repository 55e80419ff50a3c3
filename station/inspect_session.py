"""What a session holds: records, duration, achieved rate, late ticks, per-sensor skew."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from shared.session import SessionReader


def _pct(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    a = np.abs(np.asarray(values))
    return {"median": round(float(np.median(a)), 4), "p99": round(float(np.percentile(a, 99)), 4)}


def inspect_session(folder: Path) -> dict[str, Any]:
    """Summary of a session. Skew: |capture time of a sensor's nearest sample - record time|."""
    reader = SessionReader(folder)
    m = reader.manifest
    times: list[int] = []
    jitter: list[float] = []
    late = 0
    skew: dict[str, list[float]] = {"encoders": [], "imu": []}
    lidar_age: list[float] = []
    present = {"camera": 0, "encoders": 0, "imu": 0, "drive": 0}
    raw = {"encoders": 0, "imu": 0}
    frame_bytes = 0
    health_bad: dict[str, int] = {}
    for r in reader:
        times.append(r.t_ns)
        jitter.append((r.wake_ns - r.tick_ns) / 1e6)
        late += int(r.late)
        if r.camera is not None:
            present["camera"] += 1
            frame_bytes += len(r.camera.data)
        if r.encoders is not None:
            present["encoders"] += 1
            skew["encoders"].append((r.encoders.t_ns - r.t_ns) / 1e6)
        if r.imu is not None:
            present["imu"] += 1
            skew["imu"].append((r.imu.t_ns - r.t_ns) / 1e6)
        if r.drive is not None:
            present["drive"] += 1
        if r.raw_encoders is not None:
            raw["encoders"] += len(r.raw_encoders.t_ns) // 8
        if r.raw_imu is not None:
            raw["imu"] += len(r.raw_imu.t_ns) // 8
        for scan in r.lidar:
            lidar_age.append((r.t_ns - (scan.t_start_ns + scan.t_end_ns) / 2) / 1e6)
        for dev, h in r.health.items():
            if h != "ok":
                health_bad[dev] = health_bad.get(dev, 0) + 1
    n = len(times)
    t = np.asarray(times, dtype=np.int64)
    duration = float((t[-1] - t[0]) / 1e9) if n > 1 else 0.0
    dts = np.diff(t) / 1e6 if n > 1 else np.zeros(0)
    out: dict[str, Any] = {
        "id": m.id,
        "label": m.label,
        "state": m.state,
        "stop_reason": m.stop_reason,
        "simulated": m.simulated,
        "records": n,
        "duration_s": round(duration, 3),
        "rate_hz": round((n - 1) / duration, 3) if duration > 0 else 0.0,
        "configured_rate_hz": m.rate_hz,
        "late_ticks": late,
        "times_strictly_increasing": bool(np.all(dts > 0)) if n > 1 else True,
        "interval_ms": _pct(dts.tolist()) if n > 1 else None,
        "tick_jitter_ms": _pct(jitter),
        "recovered": m.recovery is not None,
        "recovery": (
            {"records_kept": m.recovery.records_kept, "bytes_cut": m.recovery.bytes_cut}
            if m.recovery
            else None
        ),
        "skew_ms": {k: v for k, v in ((k, _pct(s)) for k, s in skew.items()) if v is not None},
        "lidar_scans": len(lidar_age),
        "lidar_age_ms": _pct(lidar_age),
        "present": present,
        "raw_samples": raw,
        "frame_bytes_mean": round(frame_bytes / present["camera"]) if present["camera"] else 0,
        "unhealthy_records": health_bad,
        "log_bytes": reader.log_path.stat().st_size,
        "manifest_records": m.counts.records,
        "damage": reader.damage.to_json() if reader.damage.any else None,
        "sim_truth": (folder / "sim_truth.csv").exists(),
    }
    return out
