"""The simulated area-camera calibration target: a printed chessboard on a rigid board, held in
front of one camera in a sequence of poses (as an operator holds it while watching the live view).

The board (``calibration.target_squares`` x ``target_square_mm``, a white margin of one square)
is placed, for pose ``k``, in the camera's frame: at a distance where it fills ~35 % of the image
width (times 0.9-1.15; a camera pair's poses go nearer and farther, ``PAIR_DISTANCES``), shifted over a 3 x 3 grid of image positions so its corners reach the image's corners,
tilted by 20-40 degrees about a random axis in its plane and turned about the optical axis -- the pose variety
OpenCV's calibration guide asks for (Zhang's method needs non-parallel views). The poses use
the camera's true mounting (the operator sees the live image), nothing else does. A pose that
an operator watching the image would not hold -- an inner corner off the image, or the board's
back to the lamps (a black image whatever the exposure) -- is drawn again.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from drivers.geometry import PinholeIntrinsics, Pose

from .scene import PAPER, Checker, Material, Scene, SceneObject

_FILL = 0.35  # board width / image width
# the distance, as a multiple of the one where the board fills ``_FILL``: one camera's intrinsics
# (Zhang) want the board's corners everywhere in the image; a camera pair's pose wants the board
# near and far as well, or its rotation trades against its translation (the board's shift at its
# distance d is the same for a turn of a and a move of a d: with all poses at ~1.1 m a
# 0.1 deg turn hides a 2 mm move)
DISTANCES = (0.9, 1.15)
PAIR_DISTANCES = (0.55, 1.45)


def target_scene(board_pose: Pose, squares: tuple[int, int], square_mm: float) -> Scene:
    """A chessboard of ``squares`` (across, down) whose (0, 0) square corner is at the origin of
    ``board_pose`` (board -> platform), squares along local +x and +y, on a white board."""
    nx, ny = squares
    w, h = nx * square_mm, ny * square_mm
    m = square_mm

    def quad(x0: float, y0: float, x1: float, y1: float, z: float) -> tuple[np.ndarray, np.ndarray]:
        v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], float)
        return board_pose.apply(v), np.array([[0, 1, 2], [0, 2, 3]], np.int32)

    scene = Scene()
    # the print: square (i, j) is black when i + j is even (a Checker's white is i + j even, so
    # its frame starts one square in)
    frame = board_pose.compose(Pose(np.eye(3), np.array([-m, 0.0, -0.01])))
    printed = Material(
        "paper_white", kd=1.0, ks=0.02, roughness=0.7, checker=Checker(frame, square_mm)
    )
    scene.add(SceneObject("target_print", *quad(0.0, 0.0, w, h, -0.01), printed))
    scene.add(SceneObject("target_board", *quad(-m, -m, w + m, h + m, 0.0), PAPER))
    return scene


def target_poses_camera(
    intr: PinholeIntrinsics,
    squares: tuple[int, int],
    square_mm: float,
    count: int,
    seed: int = 0,
    accept: Callable[[Pose], bool] | None = None,
    tries: int = 25,
    distances: tuple[float, float] = DISTANCES,
) -> list[Pose]:
    """``count`` board -> camera poses covering the image (see the module docstring). With
    ``accept``, a pose it refuses is drawn again (at the same image position for the grid's poses),
    up to ``tries`` times; the last draw stands."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(count):
        for _ in range(tries):
            pose = _draw_pose(rng, k, intr, squares, square_mm, distances)
            if accept is None or accept(pose):
                break
        out.append(pose)
    return out


def _draw_pose(
    rng: np.random.Generator,
    k: int,
    intr: PinholeIntrinsics,
    squares: tuple[int, int],
    square_mm: float,
    distances: tuple[float, float] = DISTANCES,
) -> Pose:
    nx, ny = squares
    w, h = nx * square_mm, ny * square_mm
    dist = w * intr.fx / (_FILL * intr.width)
    half_x = intr.width / (2 * intr.fx) * dist
    half_y = intr.height / (2 * intr.fy) * dist
    grid = [(gx, gy) for gy in (-1, 0, 1) for gx in (-1, 0, 1)]
    gx, gy = grid[k % len(grid)]
    if k >= len(grid):
        gx, gy = rng.uniform(-1, 1, 2)
    # a tilt of 20-40 degrees about an axis in the board plane, its direction drawn anew each
    # pose (a tilt that followed the image position would correlate with it: degenerate)
    tilt, axis = np.radians(rng.uniform(20.0, 40.0)), rng.uniform(0, 2 * np.pi)
    tilt_x, tilt_y = np.degrees(tilt * np.cos(axis)), np.degrees(tilt * np.sin(axis))
    turn = rng.uniform(-20, 20)
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_euler("xyz", [tilt_x, tilt_y, turn], degrees=True).as_matrix()
    z = dist * rng.uniform(*distances)
    # room for the tilted board: the centre moves out to where the board's half-size still fits
    reach_x = max(half_x * z / dist - 0.6 * w, 0.0)
    reach_y = max(half_y * z / dist - 0.6 * h, 0.0)
    centre = np.array([gx * reach_x, gy * reach_y, z])
    origin = centre - rot @ np.array([w / 2, h / 2, 0.0])
    return Pose(rot, origin)


class SimTargetHolder:
    """An operator holding the target in front of camera ``camera`` (``snapshot``, or ``depth``:
    the ToF's IR image or the RGB-D's colour image) of a simulated station: :meth:`move_to` puts
    the board at pose ``index``."""

    def __init__(
        self,
        world: Any,
        camera: str,
        positions: int | None = None,
        distances: tuple[float, float] = DISTANCES,
    ) -> None:
        cfg = world.config
        t = world.truth
        if camera == "snapshot":
            if t.snapshot_pose is None:
                raise ValueError(f"station {cfg.station_id!r} has no snapshot camera")
            self._cam_pose, intr = t.snapshot_pose, t.snapshot_intrinsics
        elif camera in ("depth", "color"):  # the RGB-D's depth is registered to its colour camera
            self._cam_pose, intr = t.depth_pose, t.depth_intrinsics
        else:
            raise ValueError(f"no camera {camera!r}: snapshot, depth or color")
        c = cfg.calibration
        self.world = world
        self.squares = tuple(c.target_squares)
        self.square_mm = float(c.target_square_mm)
        self.positions = int(positions or c.target_views)
        self._intr = intr
        # a ToF's IR image is lit by its own illuminator; every other camera by the station's lamps
        self._lamp_lit = not (camera == "depth" and "tof" in str(cfg.devices.depth.kind))
        self._poses = target_poses_camera(
            intr,
            self.squares,
            self.square_mm,
            self.positions,
            seed=int(world.sim_config.seed),
            accept=self._sensible,
            distances=distances,
        )
        self._saved = world.scene
        self._kept: list[Scene] = []  # device caches key on id(scene): keep the scenes alive

    def _sensible(self, board_camera: Pose, margin_px: float = 3.0, min_cos: float = 0.15) -> bool:
        """What an operator watching the live image does: every inner corner of the board in the
        image (``margin_px`` from its edges), and the printed side lit by a lamp (at more than
        ``acos(min_cos)`` from grazing) -- not held with its back to the lamps."""
        nx, ny = self.squares
        m = self.square_mm
        ii, jj = np.meshgrid(np.arange(1, nx), np.arange(1, ny))
        corners = board_camera.apply(
            np.stack([ii.ravel() * m, jj.ravel() * m, np.zeros(ii.size)], 1)
        )
        if np.any(corners[:, 2] <= 0):
            return False
        uv = self._intr.project(corners)
        w, h = self._intr.width, self._intr.height
        if np.any(
            (uv[:, 0] < margin_px)
            | (uv[:, 0] > w - 1 - margin_px)
            | (uv[:, 1] < margin_px)
            | (uv[:, 1] > h - 1 - margin_px)
        ):
            return False
        if not self._lamp_lit:
            return True
        board = self._cam_pose.compose(board_camera)  # board -> station
        normal = board.rotation[:, 2]
        centre = board.apply(np.array([nx * m / 2, ny * m / 2, 0.0]))
        to_cam = self._cam_pose.translation - centre
        side = np.sign(normal @ to_cam)
        for lamp in self.world.lamps.values():
            to_lamp = np.asarray(lamp.position_mm, float) - centre
            if side * (normal @ to_lamp) > min_cos * np.linalg.norm(to_lamp):
                return True
        return not self.world.lamps  # no lamp to judge by

    async def move_to(self, index: int) -> dict[str, Any]:
        import asyncio

        if not 0 <= index < self.positions:
            raise ValueError(f"target pose {index} outside 0..{self.positions - 1}")
        t = asyncio.get_running_loop().time()
        board_station = self._cam_pose.compose(self._poses[index])
        board_platform = self.world.carrier_pose(t).inverse().compose(board_station)
        scene = target_scene(board_platform, self.squares, self.square_mm)
        self._kept.append(scene)
        self.world.set_scene(scene)
        return {"index": index}

    def restore(self) -> None:
        self.world.set_scene(self._saved)
