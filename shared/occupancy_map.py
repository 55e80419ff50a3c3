"""ROS map_server maps (YAML + PGM) read into arrays, and ray casting in them.

Shared by the station (occupancy grids, reference maps) and the robot's
simulator, whose LiDAR can see the walls of such a map: a floor of corridors
and rooms bigger than the camera's arena (``sim.lidar.world_map``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from shared.errors import InputError

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class MapServerMap:
    p: FloatArray  # occupancy probability per cell, row 0 the LOWEST y (flipped from the image)
    resolution: float
    origin: tuple[float, float]
    occupied_thresh: float
    free_thresh: float

    @property
    def occupied(self) -> npt.NDArray[np.bool_]:
        return np.asarray(self.p > self.occupied_thresh)


def _read_yaml(text: str) -> dict[str, object]:
    try:
        import yaml
    except ImportError:  # pragma: no cover - yaml is usually there
        yaml = None
    if yaml is not None:
        data = yaml.safe_load(text)
        if not isinstance(data, dict):
            raise InputError("map YAML is not a mapping")
        return {str(k): v for k, v in data.items()}
    out: dict[str, object] = {}
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line or ":" not in line:
            continue
        key, val = (part.strip() for part in line.split(":", 1))
        if val.startswith("["):
            out[key] = [float(v) for v in val.strip("[]").split(",") if v.strip()]
        else:
            out[key] = val.strip("'\"")
    return out


def _read_pgm(path: Path) -> npt.NDArray[np.uint8]:
    data = path.read_bytes()
    tokens: list[bytes] = []
    pos = 0
    while len(tokens) < 4:
        while pos < len(data) and data[pos : pos + 1].isspace():
            pos += 1
        if data[pos : pos + 1] == b"#":
            while pos < len(data) and data[pos : pos + 1] not in (b"\n", b"\r"):
                pos += 1
            continue
        start = pos
        while pos < len(data) and not data[pos : pos + 1].isspace():
            pos += 1
        if start == pos:
            raise InputError(f"{path}: truncated PGM header")
        tokens.append(data[start:pos])
    pos += 1  # the single whitespace byte after maxval
    if tokens[0] != b"P5":
        raise InputError(f"{path}: not a binary PGM (P5), magic {tokens[0]!r}")
    w, h, maxval = int(tokens[1]), int(tokens[2]), int(tokens[3])
    if maxval > 255:
        raise InputError(f"{path}: 16-bit PGM not supported")
    pix = np.frombuffer(data, dtype=np.uint8, count=w * h, offset=pos)
    return pix.reshape(h, w)


def read_map_server(yaml_path: Path | str) -> MapServerMap:
    """A map_server YAML and its image; a missing key or a bad value: ValueError naming the file."""
    yaml_path = Path(yaml_path)
    meta = _read_yaml(yaml_path.read_text(encoding="utf-8"))
    try:
        image = Path(str(meta["image"]))
        resolution = float(str(meta["resolution"]))
        origin = meta["origin"]
    except KeyError as e:
        raise InputError(f"{yaml_path}: missing key {e}") from None
    if not isinstance(origin, list) or len(origin) < 2:
        raise InputError(f"{yaml_path}: origin must be [x, y, yaw]")
    if len(origin) > 2 and float(origin[2]) != 0.0:
        raise InputError(f"{yaml_path}: rotated map origins are not supported")
    negate = int(str(meta.get("negate", 0)))
    occ_th = float(str(meta.get("occupied_thresh", 0.65)))
    free_th = float(str(meta.get("free_thresh", 0.196)))
    if not image.is_absolute():
        image = yaml_path.parent / image
    pix = _read_pgm(image).astype(np.float64)
    p = pix / 255.0 if negate else (255.0 - pix) / 255.0
    return MapServerMap(
        np.ascontiguousarray(p[::-1]),
        resolution,
        (float(origin[0]), float(origin[1])),
        occ_th,
        free_th,
    )


def raycast_occupied(
    occupied: npt.NDArray[np.bool_],
    origin: tuple[float, float],
    resolution: float,
    poses: FloatArray,
    angles: FloatArray,
    max_range: float,
) -> FloatArray:
    """Ranges from each pose (k x 3, one per beam, or 1 x 3) along its beam to the first
    occupied cell (``occupied[iy, ix]``, row 0 the lowest y); 0 = none within ``max_range``.

    Every beam is marched in steps of a fifth of a cell, all beams at once.
    """
    step = resolution / 5
    r = np.arange(step, max_range, step)
    ps = np.atleast_2d(np.asarray(poses, dtype=np.float64))
    ang = ps[:, 2] + np.asarray(angles, dtype=np.float64)
    x = ps[:, 0:1] + np.cos(ang)[:, None] * r
    y = ps[:, 1:2] + np.sin(ang)[:, None] * r
    ix = np.floor((x - origin[0]) / resolution).astype(np.intp)
    iy = np.floor((y - origin[1]) / resolution).astype(np.intp)
    h, w = occupied.shape
    inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    hit = np.zeros_like(inside)
    hit[inside] = occupied[iy[inside], ix[inside]]
    first = np.argmax(hit, axis=1)
    return np.asarray(np.where(hit.any(axis=1), r[first], 0.0), dtype=np.float64)
