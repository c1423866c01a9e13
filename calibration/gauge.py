"""The reference gauge of 000_... (section 2.1.3, Fig. 2): geometry and chessboard corners.

A 200 x 200 mm lower plane carries a 100 x 100 x 50 mm cuboid at its centre whose top is the
upper plane; both are printed with a 10 mm chessboard. This module is independent of the
simulation: it is what a user measures (or the technical drawing of Fig. 2b says).

Gauge lattice. Both boards share one lattice in x, y: lower-plane corner ``(i, j)`` is at
``(10 i, 10 j)`` mm from the lower plane's (x-min, y-min) corner; the upper board's squares sit
exactly over the lower ones (its edge is at 50 mm = 5 squares), so upper corner ``(a, b)``
(1..9) is lattice corner ``(a + 5, b + 5)``. Inner corners: lower ``1 <= i, j <= 19`` except
those under the cuboid (``5 <= i, j <= 15``): 240 points; upper 9 x 9 = 81 points. The paper
counts 260 lower points; with a 20 x 20 board and a 10 x 10 cuboid, 19^2 - 11^2 = 240 inner
corners are visible, so we use the count the drawing gives.

Square ``(i, j)`` (spanning lattice corners ``i..i+1``, ``j..j+1``) is white when ``i + j`` is
even, on both planes (the upper board's square ``(a, b)`` is white when ``a + b`` is even, and
``a + b`` has the parity of ``a + 5 + b + 5``).

Placement: the lower plane's (x-min, y-min) corner is at ``gauge_origin_mm`` in the platform
frame (= the station frame at stage position 0) and its surface ``gauge_board_mm`` above it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PLANES = ("lower", "upper")


@dataclass(frozen=True)
class Gauge:
    origin_mm: tuple[float, float, float] = (53.0, 20.0, 0.0)
    board_mm: float = 3.0
    square_mm: float = 10.0
    lower_squares: int = 20  # squares per side of the lower plane
    cuboid_squares: int = 10  # squares per side of the cuboid top
    cuboid_height_mm: float = 50.0

    @classmethod
    def from_settings(cls, settings) -> Gauge:
        """From a :class:`plantfuse_station.config.CalibrationSettings`."""
        x, y, z = (float(v) for v in settings.gauge_origin_mm)
        return cls((x, y, z), float(settings.gauge_board_mm))

    # ------------------------------------------------------------------ lattice
    @property
    def hole(self) -> tuple[int, int]:
        """First and last lattice index covered by the cuboid (inclusive)."""
        lo = (self.lower_squares - self.cuboid_squares) // 2
        return lo, lo + self.cuboid_squares

    @property
    def z_lower_mm(self) -> float:
        return self.origin_mm[2] + self.board_mm

    @property
    def z_upper_mm(self) -> float:
        return self.z_lower_mm + self.cuboid_height_mm

    def lattice_ids(self, plane: str) -> np.ndarray:
        """(n, 2) lattice indices (i, j) of the inner corners of ``plane``."""
        lo, hi = self.hole
        n = self.lower_squares
        if plane == "lower":
            return np.array(
                [
                    (i, j)
                    for i in range(1, n)
                    for j in range(1, n)
                    if not (lo <= i <= hi and lo <= j <= hi)
                ],
                int,
            )
        if plane == "upper":
            return np.array([(i, j) for i in range(lo + 1, hi) for j in range(lo + 1, hi)], int)
        raise ValueError(f"unknown gauge plane {plane!r}; expected one of {PLANES}")

    def plane_of(self, ij: np.ndarray) -> np.ndarray:
        """Plane code per lattice index: 0 lower, 1 upper, -1 not a gauge corner (outside the
        board or on the cuboid's edge, where no chessboard corner exists)."""
        ij = np.atleast_2d(np.asarray(ij, int))
        i, j = ij[:, 0], ij[:, 1]
        lo, hi = self.hole
        n = self.lower_squares
        inside = (i >= 1) & (i <= n - 1) & (j >= 1) & (j <= n - 1)
        in_hole = (i >= lo) & (i <= hi) & (j >= lo) & (j <= hi)
        upper = (i > lo) & (i < hi) & (j > lo) & (j < hi)
        return np.where(inside & ~in_hole, 0, np.where(upper, 1, -1))

    def points_mm(self, ij: np.ndarray, plane: np.ndarray | str) -> np.ndarray:
        """Platform-frame coordinates (n, 3) of lattice corners on the given plane(s)."""
        ij = np.atleast_2d(np.asarray(ij, float))
        if isinstance(plane, str):
            plane = np.full(len(ij), PLANES.index(plane))
        z = np.where(np.asarray(plane) == 1, self.z_upper_mm, self.z_lower_mm)
        o = self.origin_mm
        return np.column_stack(
            [o[0] + self.square_mm * ij[:, 0], o[1] + self.square_mm * ij[:, 1], z]
        )

    def corners(self, plane: str) -> np.ndarray:
        """Platform-frame coordinates (n, 3) of every inner corner of ``plane``."""
        return self.points_mm(self.lattice_ids(plane), plane)

    def plane_ids(self, plane: str) -> np.ndarray:
        """Corner ids in the plane's own numbering: lower = lattice (i, j); upper (a, b) =
        lattice - 5 (1..9), the numbering of the upper board as printed."""
        ij = self.lattice_ids(plane)
        return ij if plane == "lower" else ij - self.hole[0]

    def square_is_white(self, ij: np.ndarray) -> np.ndarray:
        """True where lattice square (i, j) is white."""
        ij = np.atleast_2d(np.asarray(ij, int))
        return (ij[:, 0] + ij[:, 1]) % 2 == 0

    def centre_mm(self) -> np.ndarray:
        o = self.origin_mm
        half = self.square_mm * self.lower_squares / 2
        return np.array([o[0] + half, o[1] + half, self.z_lower_mm])
