"""The result every registration method returns (proposed method and baselines alike)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class WorkGrid:
    """The pixel grid registration works in: the fixed image resampled by ``scale`` (so that one
    working pixel is about one moving pixel) and cropped to a region of interest at ``origin``
    (col, row) of the scaled image, of ``shape`` (rows, cols).

    A working pixel ``p`` (col, row) is at fixed pixel ``(p + origin + 0.5) / scale - 0.5``.
    """

    scale: tuple[float, float]  # (x, y): scaled size / fixed size
    origin: tuple[int, int]  # (col, row) in the scaled fixed image
    shape: tuple[int, int]  # (rows, cols)

    def to_fixed(self, p: NDArray) -> NDArray:
        p = np.asarray(p, float)
        return (p + np.asarray(self.origin, float) + 0.5) / np.asarray(self.scale, float) - 0.5

    def from_fixed(self, x: NDArray) -> NDArray:
        x = np.asarray(x, float)
        return (x + 0.5) * np.asarray(self.scale, float) - 0.5 - np.asarray(self.origin, float)


def apply_h(h: NDArray, pts: NDArray) -> NDArray:
    """Apply a 3x3 homogeneous transform to points (..., 2)."""
    p = np.asarray(pts, float)
    q = p @ h[:2, :2].T + h[:2, 2]
    w = p @ h[2, :2] + h[2, 2]
    return q / w[..., None]


def grid_h(h: NDArray, shape: tuple[int, int]) -> NDArray[np.float32]:
    """:func:`apply_h` of every pixel (col, row) of a ``shape`` (rows, cols) grid, float32
    (rows, cols, 2), by broadcasting a row and a column instead of building the (rows, cols, 2)
    point array: the same sums in the same order, ~4x faster on a full colour frame."""
    c = np.arange(shape[1], dtype=np.float64)[None, :]
    r = np.arange(shape[0], dtype=np.float64)[:, None]
    w = c * h[2, 0] + r * h[2, 1] + h[2, 2]
    out = np.empty((shape[0], shape[1], 2), np.float32)
    out[..., 0] = (c * h[0, 0] + r * h[0, 1] + h[0, 2]) / w
    out[..., 1] = (c * h[1, 0] + r * h[1, 1] + h[1, 2]) / w
    return out


@dataclass
class Registration:
    """A fixed -> moving mapping: for each fixed pixel, where to sample the moving image.

    ``transform`` (3x3) maps working-grid pixels to moving pixels (the coarse, rigid part,
    001_... Eq. 2, ``T_final``); ``displacement`` (rows, cols, 2) on the working grid is the
    non-rigid part (``t_final``, zero for the rigid baselines), so a working pixel ``p`` samples
    the moving image at ``transform(p + displacement(p))`` (the coarse-to-fine combination of
    the paper's last paragraph of step 3). :meth:`mapping` evaluates this on the full fixed grid.
    """

    method: str
    transform: NDArray[np.float64]
    grid: WorkGrid
    fixed_shape: tuple[int, int]
    moving_shape: tuple[int, int]
    displacement: NDArray[np.float32] | None = None
    ssim: float = float("nan")  # in the working grid, inside the plant mask
    ssim_coarse: float = float("nan")
    seconds: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)
    # the depth-aware "camera" coarse model: moving (col, row) of every *fixed* pixel (H_f, W_f, 2);
    # when set it replaces ``transform`` (which then only approximates it)
    coarse_map: NDArray[np.float32] | None = None

    def _coarse(self, p: NDArray) -> NDArray:
        """The coarse mapping of working-grid points ``p`` (..., 2)."""
        if self.coarse_map is None:
            return apply_h(self.transform, p)
        x = self.grid.to_fixed(p).astype(np.float32)
        return cv2.remap(
            self.coarse_map,
            x[..., 0],
            x[..., 1],
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=np.nan,
        ).astype(np.float64)

    def working_mapping(self) -> NDArray[np.float32]:
        """Moving (col, row) of each working-grid pixel, (rows, cols, 2)."""
        h, w = self.grid.shape
        if self.displacement is None and self.coarse_map is None:
            return grid_h(self.transform, (h, w))
        cols, rows = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        p = np.stack([cols, rows], -1)
        if self.displacement is not None:
            p = p + self.displacement
        return self._coarse(p).astype(np.float32)

    def mapping(self) -> NDArray[np.float32]:
        """Moving (col, row) of each fixed pixel, (H, W, 2); NaN where it falls outside the
        moving frame. The displacement field is bilinearly interpolated (zero outside the
        working region)."""
        hf, wf = self.fixed_shape
        cols, rows = np.meshgrid(np.arange(wf, dtype=np.float64), np.arange(hf, dtype=np.float64))
        p = self.grid.from_fixed(np.stack([cols, rows], -1))
        if self.displacement is not None:
            pf = p.astype(np.float32)
            d = cv2.remap(
                self.displacement,
                pf[..., 0],
                pf[..., 1],
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=0,
            )
            p = p + d
        if self.coarse_map is not None and self.displacement is None:
            q = self.coarse_map.astype(np.float64)  # exact on the fixed grid
        else:
            q = self._coarse(p)
        hm, wm = self.moving_shape
        with np.errstate(invalid="ignore"):
            inside = (
                (q[..., 0] >= -0.5)
                & (q[..., 0] <= wm - 0.5)
                & (q[..., 1] >= -0.5)
                & (q[..., 1] <= hm - 0.5)
            )
        q = q.copy()
        q[~inside] = np.nan
        return q.astype(np.float32)

    def map_points(self, x: NDArray) -> NDArray[np.float64]:
        """Moving (col, row) of fixed pixels ``x`` (N, 2) (NaN outside the moving frame is not
        applied here: callers check)."""
        x = np.asarray(x, np.float64).reshape(-1, 2)
        p = self.grid.from_fixed(x)
        if self.displacement is not None:
            pf = p.astype(np.float32).reshape(-1, 1, 2)
            d = cv2.remap(
                self.displacement,
                pf[..., 0],
                pf[..., 1],
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=0,
            ).reshape(-1, 2)
            p = p + d
        elif self.coarse_map is not None:
            c = np.clip(
                np.rint(x).astype(int), 0, [self.fixed_shape[1] - 1, self.fixed_shape[0] - 1]
            )
            return self.coarse_map[c[:, 1], c[:, 0]].astype(np.float64)
        if self.coarse_map is None:
            return apply_h(self.transform, p)
        xf = self.grid.to_fixed(p).astype(np.float32).reshape(-1, 1, 2)
        return (
            cv2.remap(
                self.coarse_map,
                xf[..., 0],
                xf[..., 1],
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=np.nan,
            )
            .reshape(-1, 2)
            .astype(np.float64)
        )

    def warp(
        self, image: NDArray, mapping: NDArray | None = None, interpolation: int = cv2.INTER_LINEAR
    ) -> NDArray[np.float32]:
        """Resample a moving-grid image (H_m, W_m) or cube (H_m, W_m, B) onto the fixed grid;
        NaN outside the moving frame. Pass ``mapping`` to reuse one already computed."""
        m = self.mapping() if mapping is None else mapping
        img = np.asarray(image, np.float32)
        if img.shape[:2] != tuple(self.moving_shape):
            raise ValueError(f"image is {img.shape[:2]}, the moving frame was {self.moving_shape}")
        mx = np.nan_to_num(m[..., 0], nan=-10.0)
        my = np.nan_to_num(m[..., 1], nan=-10.0)
        out = _remap(img, mx, my, interpolation)
        out[~np.isfinite(m[..., 0])] = np.nan
        return out


def _remap(
    img: NDArray[np.float32], mx: NDArray, my: NDArray, interpolation: int
) -> NDArray[np.float32]:
    """cv2.remap in chunks of at most 4 channels (its per-call channel limit is not documented
    for every interpolation)."""
    mx = mx.astype(np.float32)
    my = my.astype(np.float32)
    if img.ndim == 2:
        return np.asarray(
            cv2.remap(img, mx, my, interpolation, borderMode=cv2.BORDER_REPLICATE), np.float32
        )
    parts = [
        cv2.remap(
            np.ascontiguousarray(img[..., i : i + 4]),
            mx,
            my,
            interpolation,
            borderMode=cv2.BORDER_REPLICATE,
        )
        for i in range(0, img.shape[2], 4)
    ]
    parts = [p[..., None] if p.ndim == 2 else p for p in parts]
    return np.concatenate(parts, axis=-1)


def warp_to_grid(
    moving: NDArray,
    transform: NDArray,
    shape: tuple[int, int],
    interpolation: int = cv2.INTER_CUBIC,
) -> NDArray[np.float32]:
    """Moving image resampled on a (rows, cols) grid through ``transform`` (grid px -> moving px),
    bicubic as the paper (step 2); zero outside the moving frame."""
    return np.asarray(
        cv2.warpPerspective(
            np.asarray(moving, np.float32),
            np.asarray(transform, np.float64),
            (shape[1], shape[0]),
            flags=interpolation | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        ),
        np.float32,
    )
