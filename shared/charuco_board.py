"""The ChArUco board used for camera intrinsics: one definition for the robot's simulated
camera (which renders it) and the station (which detects it).

Its marker ids start after the simulated arena's floor markers (0..14) and stay
clear of the robot's marker (42), so no detector can confuse the two; the board
is only ever used for intrinsics, in its own set of images.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: squares across (x) and down (y), edge lengths in metres."""

    squares_x: int = 7
    squares_y: int = 5
    square_m: float = 0.04
    marker_m: float = 0.03
    dictionary: str = "DICT_4X4_50"
    first_id: int = 15
    margin_m: float = 0.01  # white paper around the chessboard (for rendering)

    @property
    def n_markers(self) -> int:
        return self.squares_x * self.squares_y // 2

    @property
    def n_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    @property
    def ids(self) -> range:
        return range(self.first_id, self.first_id + self.n_markers)

    def board(self) -> cv2.aruco.CharucoBoard:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        ids = np.arange(self.first_id, self.first_id + self.n_markers, dtype=np.int32)
        return cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_m, self.marker_m, d, ids
        )

    def describe(self) -> str:
        """The spec as ``station calibrate-camera --board`` takes it."""
        return (
            f"{self.squares_x},{self.squares_y},{self.square_m:g},{self.marker_m:g},"
            f"{self.dictionary},{self.first_id}"
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "squares_x": self.squares_x,
            "squares_y": self.squares_y,
            "square_m": self.square_m,
            "marker_m": self.marker_m,
            "dictionary": self.dictionary,
            "first_id": self.first_id,
        }


DEFAULT_BOARD = BoardSpec()
