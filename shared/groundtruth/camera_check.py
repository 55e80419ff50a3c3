"""Does a camera file agree with the arena? A poor calibration must not pass silently.

A camera file (``station calibrate-camera``) states its intrinsics and their
one-sigma errors. The floor markers and the robot marker measure the same
intrinsics again (``camera_fit`` with them free): if the two disagree by more
than both errors allow, the file is wrong for this camera (another lens, a
changed zoom or focus, or a calibration in a false minimum), and trusting it
costs millimetres with no sign. The test is the Mahalanobis distance between
the two, d^2 = D^T (C_fit + C_file)^-1 D over (f, cx, cy, k1, k2, p1, p2),
which is chi-square with 7 degrees of freedom when both are right; directions
the arena cannot pin (focal length against height, when nothing else is
known) have a large C_fit there and count for little.

A file that disagrees is not thrown away: the camera is refitted with the
file as a prior, its errors scaled up by sqrt(d^2 / 7) (the factor by which
they were exceeded), so the arena decides where the file is wrong and the
file helps where the arena says little.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from shared.groundtruth.camera_fit import CameraFit, intrinsics_vector
from shared.groundtruth.mapping import Intrinsics

F64 = npt.NDArray[np.float64]

#: chi-square, 7 degrees of freedom, at 99.9 %: a good file fails once in a thousand runs
LIMIT_D2 = 24.3
#: Errors assumed for a file that states none (hand-written, or from another tool):
#: focal length (a share of it), principal point (px), radial and tangential terms.
DEFAULT_STD = {"f": 0.01, "cx": 10.0, "cy": 10.0, "k1": 0.02, "k2": 0.02, "p1": 0.002, "p2": 0.002}
#: Floors on a file's stated errors: a calibration is never better than this.
MIN_STD = {"f": 0.5, "cx": 0.5, "cy": 0.5, "k1": 1e-3, "k2": 1e-3, "p1": 1e-4, "p2": 1e-4}
_NAMES = ("f", "cx", "cy", "k1", "k2", "p1", "p2")


def stated_sigma(intr: Intrinsics) -> F64:
    """The file's one-sigma errors of (f, cx, cy, k1, k2, p1, p2)."""
    f = float(intr.K[0, 0])
    std = dict(intr.std)
    if "fx" in std:
        std["f"] = std["fx"]
    # a term the file does not state (p1, p2 of a calibration without them) has the default's
    # error: the calibration assumed it zero, it did not measure it
    out = [max(std.get(k, DEFAULT_STD[k] * (f if k == "f" else 1.0)), MIN_STD[k]) for k in _NAMES]
    return np.array(out)


@dataclass(frozen=True)
class CameraCheck:
    d2: float  # Mahalanobis distance squared (chi-square, 7 dof, when the file is right)
    agrees: bool
    #: (f, cx, cy, k1, k2) file -> arena, for the message
    file_x: F64
    fit_x: F64
    file_sigma: F64
    floor_rms_px: tuple[float, float]  # floor corners: under the file, and refitted
    robot_size_ratio: float  # the robot marker's fitted size over its stated size, under the file

    @property
    def inflate(self) -> float:
        return max(1.0, math.sqrt(self.d2 / len(_NAMES)))

    def prior(self) -> tuple[F64, F64]:
        """The file as a prior for the refit: its values, its errors scaled up."""
        return self.file_x, self.file_sigma * self.inflate

    def describe(self, source: str) -> str:
        d = self.fit_x - self.file_x
        return (
            f"{source.removeprefix('calibrated: ')} disagrees with the floor and robot markers "
            f"(d² = {self.d2:.0f}, {self.d2 / LIMIT_D2:.1f}x the limit for its own stated "
            f"errors): focal length {d[0]:+.1f} px (file ±{self.file_sigma[0]:.1f}), principal "
            f"point {d[1]:+.1f}, {d[2]:+.1f} px (±{self.file_sigma[1]:.1f}), k1 {d[3]:+.3f} "
            f"(±{self.file_sigma[3]:.3f}); floor corners reproject at "
            f"{self.floor_rms_px[0]:.2f} px rms under the file against {self.floor_rms_px[1]:.2f} "
            f"px refitted; the robot marker comes out {100 * (self.robot_size_ratio - 1):+.2f} % "
            "of its stated size"
        )


def check_camera(
    intr: Intrinsics, fixed: CameraFit, free: CameraFit, stated_robot_size: float
) -> CameraCheck:
    """``fixed``: the camera fitted with the file's intrinsics; ``free``: with them estimated."""
    file_x = intrinsics_vector(intr.K, intr.dist)
    sig = stated_sigma(intr)
    d = free.intrinsics_x - file_x
    c = free.intrinsics_cov + np.diag(sig**2)
    d2 = float(d @ np.linalg.solve(c, d))
    return CameraCheck(
        d2=d2,
        agrees=d2 <= LIMIT_D2,
        file_x=file_x,
        fit_x=free.intrinsics_x,
        file_sigma=sig,
        floor_rms_px=(fixed.rms_px.get("floor", math.nan), free.rms_px.get("floor", math.nan)),
        robot_size_ratio=fixed.robot_size / stated_robot_size,
    )
