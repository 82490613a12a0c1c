"""The project's synthetic RGB-D scene generator (``synthetic[:SEED]``).

A seeded, fully known world that every stage of CANS can be checked against: exact ray-cast depth
and colour, a Kinect-like depth noise model, an IMU, and ground truth (camera poses, the object
list, per-pixel object labels). ``docs/synthetic.md`` has the same description with figures'
worth of numbers.

Scene (world frame z up, metres)
--------------------------------
* A room 6 × 6 × 3 m, x and y in [-3, 3], z in [0, 3]. Floor: 0.4 m tiles of varying tone with
  dark grout lines and fine grain; walls: faintly striped, blotchy wallpaper with 7–10 framed
  posters per wall (checker, stripes or random-cell patterns in saturated colours); ceiling:
  0.6 m panels. The textures are procedural (hashed lattice value noise, checkers, stripes) and
  fixed in the world, so visual odometry has many stable corners.
* A wooden table 1.4 × 0.9 m, top at 0.74 m, four legs, at the origin with a seeded yaw.
  The table is **background**: its pixels carry label -1, like the walls, floor and ceiling.
* 12–18 objects (ellipsoids and oriented boxes, semi-axes / half extents 0.04–0.14 m
  log-uniform, a quarter of them stretched to 0.14–0.22 m along one axis), each of a distinct hue,
  resting on the table top (most) or on the floor around the table (3–5, plus any that do not fit
  on the table), non-intersecting. Their colour has mild value-noise
  texture (±10 %) fixed to the object. Object ids are 0..N-1 and are the labels.
* Lighting: a point light at (0.6, -0.8, 2.7) m, Lambertian shading plus ambient (no shadows),
  so curved objects carry smooth gradients and the appearance does not depend on the viewpoint.

Camera
------
Intrinsics fx = fy = 525, cx = 319.5, cy = 239.5 at 640 × 480 (scaled with ``width``/``height``),
depth scale 5000, no distortion. Frames at 30 Hz from t0 = 0 s. The default trajectory
(:class:`OrbitTrajectory`) circles the table once every 10 s (300 frames: a closed loop), at a
radius of 1.6 ± 0.15 m and a height of 1.25 ± 0.06 m, looking at the table top with gentle
wobbles of the look-at point, yaw (±0.05 rad) and roll (±0.03 rad); the start angle and
the wobble phases come from the seed. Objects on the table are 1–2.3 m from the camera, so most
of them pass the thesis's distance and size predicates (0.2–2 m, 230–8000 pixels) for part of the
loop.

Depth noise (applied to the exact ray-cast depth z, in this order)
-------------------------------------------------------------------
1. Axial Gaussian noise with σ_z = 0.0012 + 0.0019 (z − 0.4)² m, the fit of Nguyen, Izadi &
   Lovell (2012), "Modeling Kinect Sensor Noise for Improved 3D Reconstruction and Tracking",
   3DIMPVT, eq. 6 (1.9 mm at 1 m, 14 mm at 3 m). Lateral noise is not modelled.
2. Quantisation to 1/5000 m (the TUM 16-bit depth unit), so a TUM export round-trips exactly.
3. Invalid (0) outside 0.5–4.5 m (tested on the noisy value), where the incidence angle is
   grazing (cos θ < 0.1), on depth edges (a pixel whose exact depth differs from one of its
   4-neighbours by more than 5 cm is dropped with probability 0.6) and at random (0.2 %).
Colour: a per-frame gain exp(σ_g n), n ~ N(0, 1) drawn once per frame, σ_g = 0.02 (a camera's
auto exposure: the whole image 2 % brighter or darker from one frame to the next), then Gaussian
noise of σ = 2 levels per channel, rounded and clipped to uint8.
All of these are settings of ``imaging.sources.synthetic`` (:class:`~cans.config.imaging.SyntheticConfig`).

IMU (camera optical frame)
--------------------------
100 Hz samples at t = j / 100 s; a frame carries the samples with t in (t_prev, t_frame]
(frame 0 carries the sample at t = 0). Gyro: angular rate of the camera in the camera frame,
rad/s. Accelerometer: specific force f = R_wcᵀ (a_world − g_world), g_world = (0, 0, −9.80665)
m/s², so a camera at rest reads +9.81 m/s² along the world's up direction. Each axis gets a
constant bias drawn once per seed (σ 0.005 rad/s gyro, 0.05 m/s² accelerometer; exposed as
:attr:`SyntheticSource.imu_bias`) and white noise of density 8.7e-5 rad/s/√Hz (gyro) and
3.9e-3 m/s²/√Hz (accelerometer) — the datasheet figures of an InvenSense MPU-6050 — i.e. a
per-sample σ of density × √100 Hz (8.7e-4 rad/s and 0.039 m/s²). The true rates come from the
trajectory by central differences (h = 1 ms).

Ground truth
------------
``T_world_camera_gt`` of every frame; :attr:`SyntheticSource.objects` (id, kind, centre_m,
axes_m, quat_xyzw, colour_rgb, support) in world coordinates; ``labels_gt``: the object id hit by
each pixel's centre ray, -1 for background, **for every pixel, whether its depth is valid or not**
(mask with ``depth_m > 0`` for the labels of valid depth; :func:`object_pixels` does either).

Determinism
-----------
Everything derives from ``numpy.random.default_rng([seed, stream, frame])``: the scene, the IMU
bias, and per frame the depth noise, colour gain, colour noise and IMU noise. Frame k is the same whatever was
read before, and the same seed gives byte-identical frames in every run and process.
"""

from __future__ import annotations

import colorsys
import functools
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Literal, Protocol

import numpy as np
from scipy.spatial.transform import Rotation

from cans.config.errors import InputError
from cans.config.imaging import SyntheticConfig
from cans.config.validation import check_array
from cans.imaging.frames import FrameHandle, Intrinsics, RGBDFrame, Source, check_pose
from cans.imaging.sources.synthetic import _render as _k
from cans.imaging.sources.synthetic import _rng

__all__ = [
    "GRAVITY_M_S2",
    "OrbitTrajectory",
    "Scene",
    "SceneObject",
    "StaticTrajectory",
    "SyntheticSource",
    "Trajectory",
    "View",
    "ideal_imu",
    "kinect_depth_noise",
    "look_at",
    "object_pixels",
    "render_view",
    "synthetic_intrinsics",
]

#: Standard gravity, m/s^2 (the world's gravity vector is (0, 0, -GRAVITY_M_S2)).
GRAVITY_M_S2 = 9.80665

# Random streams: default_rng([seed, stream]) or default_rng([seed, stream, frame]).
_STREAM_SCENE = 1
_STREAM_BIAS = 2
_STREAM_DEPTH = 3
_STREAM_COLOUR = 4
_STREAM_IMU = 5
_STREAM_TRAJECTORY = 6
_STREAM_GAIN = 8  # 7 is the active source's tracking error (active.py)

_ROOM_LO = (-3.0, -3.0, 0.0)
_ROOM_HI = (3.0, 3.0, 3.0)
_LIGHT = (0.6, -0.8, 2.7)
_TABLE_SIZE = (1.4, 0.9)
_TABLE_HEIGHT = 0.74
_TABLE_TOP_THICKNESS = 0.04


def _check_seed(seed: Any, name: str = "seed") -> int:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise InputError(f"{name}: expected a non-negative integer, got {seed!r}")
    return int(seed)


def synthetic_intrinsics(width: int = 640, height: int = 480) -> Intrinsics:
    """The synthetic camera's intrinsics, scaled from 640 × 480 to ``width`` × ``height``.

    fx = fy = 525 and (cx, cy) = (319.5, 239.5) at 640 × 480 (the TUM RGB-D default camera);
    for another size fx scales with width / 640, fy with height / 480 and the principal point
    keeps its position relative to the pixel edges (c' = (c + 0.5) s − 0.5).
    """
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or not 8 <= v <= 8192:
            raise InputError(f"{name}: expected an integer from 8 to 8192 pixels, got {v!r}")
    sx = width / 640.0
    sy = height / 480.0
    return Intrinsics(
        fx=525.0 * sx,
        fy=525.0 * sy,
        cx=(319.5 + 0.5) * sx - 0.5,
        cy=(239.5 + 0.5) * sy - 0.5,
        width=int(width),
        height=int(height),
        depth_scale=5000.0,
    )


# --------------------------------------------------------------------------------------------
# Scene description


@dataclass(frozen=True)
class SceneObject:
    """One ground-truth object of the synthetic world.

    Attributes
    ----------
    id : int
        Object id, the value of its pixels in ``labels_gt`` (0..N-1).
    kind : {"ellipsoid", "box"}
        Shape.
    centre_m : numpy.ndarray
        (3,) centre, world frame, metres.
    axes_m : numpy.ndarray
        (3,) semi-axes (ellipsoid) or half extents (box) along the object's own x, y, z, metres.
    quat_xyzw : numpy.ndarray
        (4,) unit quaternion, scalar last: rotation from the object's frame to the world.
    colour_rgb : tuple of int
        Base colour, 8-bit R, G, B (before texture and shading).
    support : str
        What it rests on: ``"table"``, ``"floor"`` or ``"none"``.
    """

    id: int
    kind: Literal["ellipsoid", "box"]
    centre_m: np.ndarray
    axes_m: np.ndarray
    quat_xyzw: np.ndarray
    colour_rgb: tuple[int, int, int] = (200, 60, 60)
    support: str = "none"

    def __post_init__(self) -> None:
        if self.kind not in ("ellipsoid", "box"):
            raise InputError(f"SceneObject.kind: expected 'ellipsoid' or 'box', got {self.kind!r}")
        if isinstance(self.id, bool) or not isinstance(self.id, int | np.integer) or self.id < 0:
            raise InputError(f"SceneObject.id: expected a non-negative integer, got {self.id!r}")
        c = check_array(self.centre_m, "SceneObject.centre_m", shape=(3,), finite=True)
        a = check_array(self.axes_m, "SceneObject.axes_m", shape=(3,), finite=True)
        if (a <= 0).any():
            raise InputError(f"SceneObject.axes_m: expected positive lengths, got {a.tolist()}")
        q = check_array(self.quat_xyzw, "SceneObject.quat_xyzw", shape=(4,), finite=True)
        n = float(np.linalg.norm(q))
        if not 0.99 < n < 1.01:
            raise InputError(f"SceneObject.quat_xyzw: expected a unit quaternion, got norm {n:.4f}")
        rgb = tuple(int(v) for v in self.colour_rgb)
        if len(rgb) != 3 or any(not 0 <= v <= 255 for v in rgb):
            raise InputError(
                f"SceneObject.colour_rgb: expected three levels 0..255, got {self.colour_rgb!r}"
            )
        object.__setattr__(self, "id", int(self.id))
        object.__setattr__(self, "centre_m", c)
        object.__setattr__(self, "axes_m", a)
        object.__setattr__(self, "quat_xyzw", q / n)
        object.__setattr__(self, "colour_rgb", rgb)

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) rotation matrix, object frame to world."""
        return Rotation.from_quat(self.quat_xyzw).as_matrix()

    @property
    def bounding_radius_m(self) -> float:
        """Radius of a sphere about ``centre_m`` holding the whole object, metres."""
        if self.kind == "ellipsoid":
            return float(self.axes_m.max())
        return float(np.linalg.norm(self.axes_m))

    def contains(self, points_m: Any, margin_m: float = 0.0) -> np.ndarray:
        """Which world points lie inside the object grown by ``margin_m``.

        Parameters
        ----------
        points_m : array_like
            (n, 3) points, world frame, metres.
        margin_m : float
            Growth of every semi-axis / half extent, metres (for an ellipsoid, the ellipsoid with
            semi-axes ``axes_m + margin_m``, which approximates the offset surface).

        Returns
        -------
        numpy.ndarray
            (n,) bool.
        """
        p = check_array(points_m, "points_m", shape=(None, 3), finite=True)
        if not (np.isfinite(margin_m) and margin_m > -float(self.axes_m.min())):
            raise InputError(f"margin_m: expected a number > -min(axes_m), got {margin_m!r}")
        local = (p - self.centre_m) @ self.rotation
        a = self.axes_m + margin_m
        if self.kind == "ellipsoid":
            return np.einsum("ij,ij->i", local / a, local / a) <= 1.0
        return np.all(np.abs(local) <= a, axis=1)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able description (plain lists and numbers)."""
        return {
            "id": self.id,
            "kind": self.kind,
            "centre_m": [float(v) for v in self.centre_m],
            "axes_m": [float(v) for v in self.axes_m],
            "quat_xyzw": [float(v) for v in self.quat_xyzw],
            "colour_rgb": list(self.colour_rgb),
            "support": self.support,
        }


def _support_height(kind: str, axes: np.ndarray, R: np.ndarray) -> float:
    """Extent of the object below its centre along world z (half its height)."""
    if kind == "ellipsoid":
        return float(np.linalg.norm(axes * R[2, :]))
    return float(np.sum(axes * np.abs(R[2, :])))


def _distinct_colours(rng: np.random.Generator, n: int) -> list[tuple[int, int, int]]:
    """``n`` colours with hues spread evenly around the colour wheel, in a seeded order."""
    offset = rng.uniform(0.0, 1.0)
    hues = (np.arange(n) / n + offset) % 1.0
    rng.shuffle(hues)
    out = []
    for h in hues:
        s = rng.uniform(0.6, 0.95)
        v = rng.uniform(0.6, 0.95)
        r, g, b = colorsys.hsv_to_rgb(float(h), s, v)
        out.append((round(r * 255), round(g * 255), round(b * 255)))
    return out


def _posters(rng: np.random.Generator) -> np.ndarray:
    """(m, 10) wall posters: wall face, s0, s1, z0, z1, r, g, b, pattern, cell size."""
    rows = []
    for wall in range(4):
        placed: list[tuple[float, float, float, float]] = []
        want = int(rng.integers(7, 11))
        for _ in range(200):
            if len(placed) >= want:
                break
            w = rng.uniform(0.3, 0.9)
            h = rng.uniform(0.3, 0.8)
            s0 = rng.uniform(-2.9, 2.9 - w)
            z0 = rng.uniform(0.3, 2.8 - h)
            box = (s0 - 0.05, s0 + w + 0.05, z0 - 0.05, z0 + h + 0.05)
            if any(
                not (b[1] < box[0] or box[1] < b[0] or b[3] < box[2] or box[3] < b[2])
                for b in placed
            ):
                continue
            placed.append(box)
            r, g, b = colorsys.hsv_to_rgb(
                rng.uniform(), rng.uniform(0.5, 1.0), rng.uniform(0.7, 1.0)
            )
            rows.append(
                [
                    wall,
                    s0,
                    s0 + w,
                    z0,
                    z0 + h,
                    r,
                    g,
                    b,
                    int(rng.integers(0, 3)),
                    rng.uniform(0.06, 0.15),
                ]
            )
    return np.array(rows, dtype=np.float64).reshape(-1, 10)


@dataclass(frozen=True)
class Scene:
    """A synthetic world: the room, an optional table and the objects.

    Use :meth:`generate` for the seeded default scene; build one by hand for tests (for example
    an empty room, or a single sphere in front of a wall).

    Attributes
    ----------
    objects : tuple of SceneObject
        The labelled objects; ``objects[k].id`` must be ``k``.
    table : bool
        Whether the wooden table stands at the origin (background, label -1).
    table_yaw_rad : float
        Rotation of the table about world z.
    texture_seed : int
        Seed of the procedural textures.
    posters : numpy.ndarray
        (m, 10) wall posters, one row each: wall face (0: x = lo, 1: x = hi, 2: y = lo,
        3: y = hi), s0, s1 (along the wall: y for x walls, x for y walls), z0, z1 (metres),
        r, g, b (0..1), pattern (0 random cells, 1 checker, 2 diagonal stripes), cell size
        (metres); may be empty.
    room_lo_m, room_hi_m : tuple of float
        Opposite corners of the room (an axis-aligned box seen from inside), world metres.
    light_m : tuple of float
        Position of the point light, world metres.
    """

    objects: tuple[SceneObject, ...] = ()
    table: bool = True
    table_yaw_rad: float = 0.0
    texture_seed: int = 0
    posters: np.ndarray = field(default_factory=lambda: np.zeros((0, 10)))
    room_lo_m: tuple[float, float, float] = _ROOM_LO
    room_hi_m: tuple[float, float, float] = _ROOM_HI
    light_m: tuple[float, float, float] = _LIGHT

    def __post_init__(self) -> None:
        objs = tuple(self.objects)
        for k, o in enumerate(objs):
            if not isinstance(o, SceneObject):
                raise InputError(
                    f"Scene.objects[{k}]: expected a SceneObject, got {type(o).__name__}"
                )
            if o.id != k:
                raise InputError(f"Scene.objects[{k}]: expected id {k}, got {o.id}")
        object.__setattr__(self, "objects", objs)
        object.__setattr__(self, "texture_seed", _check_seed(self.texture_seed, "texture_seed"))
        object.__setattr__(
            self,
            "posters",
            check_array(self.posters, "Scene.posters", shape=(None, 10), finite=True),
        )

    @classmethod
    def generate(cls, seed: int = 0) -> Scene:
        """The default scene of ``seed``: table, 12–18 objects, posters (module docstring)."""
        seed = _check_seed(seed)
        rng = np.random.default_rng([seed, _STREAM_SCENE])
        table_yaw = float(rng.uniform(0.0, math.pi))
        texture_seed = int(rng.integers(0, 2**20))
        posters = _posters(rng)
        n = int(rng.integers(12, 19))
        n_floor = int(rng.integers(3, 6))
        colours = _distinct_colours(rng, n)
        c_t, s_t = math.cos(table_yaw), math.sin(table_yaw)
        half_l, half_w = _TABLE_SIZE[0] / 2, _TABLE_SIZE[1] / 2
        placed: list[tuple[float, float, float, str]] = []  # x, y, footprint radius, support
        objects: list[SceneObject] = []
        for k in range(n):
            kind = "ellipsoid" if rng.uniform() < 0.5 else "box"
            axes = np.exp(rng.uniform(math.log(0.04), math.log(0.14), size=3))
            if rng.uniform() < 0.25:
                axes[int(rng.integers(0, 3))] = rng.uniform(0.14, 0.22)
            yaw = rng.uniform(0.0, 2.0 * math.pi)
            if kind == "ellipsoid":
                tilt_axis = rng.normal(size=3)
                tilt_axis[2] = 0.0
                tilt_axis /= np.linalg.norm(tilt_axis) + 1e-12
                tilt = rng.uniform(0.0, math.pi / 2)
                rot = Rotation.from_rotvec(yaw * np.array([0.0, 0.0, 1.0])) * Rotation.from_rotvec(
                    tilt * tilt_axis
                )
            else:
                rot = Rotation.from_rotvec(yaw * np.array([0.0, 0.0, 1.0]))
            quat = rot.as_quat()
            R = Rotation.from_quat(quat).as_matrix()
            # Footprint radius in the xy plane (boxes turn only about z).
            foot = float(axes.max()) if kind == "ellipsoid" else float(np.hypot(axes[0], axes[1]))
            hz = _support_height(kind, axes, R)
            xy = None
            support = "table"
            if k >= n_floor:
                for _ in range(300):
                    lx = rng.uniform(-half_l + foot, half_l - foot) if foot < half_l else 0.0
                    ly = rng.uniform(-half_w + foot, half_w - foot) if foot < half_w else 0.0
                    x, y = c_t * lx - s_t * ly, s_t * lx + c_t * ly
                    if all(
                        sup != "table" or math.hypot(x - px, y - py) > foot + pr + 0.02
                        for px, py, pr, sup in placed
                    ):
                        xy = (x, y)
                        break
            if xy is None:
                support = "floor"
                for _ in range(500):
                    ang = rng.uniform(0.0, 2.0 * math.pi)
                    rad = rng.uniform(0.9, 1.3 - foot * 0.5)
                    x, y = rad * math.cos(ang), rad * math.sin(ang)
                    lx, ly = c_t * x + s_t * y, -s_t * x + c_t * y
                    if abs(lx) < half_l + foot + 0.05 and abs(ly) < half_w + foot + 0.05:
                        continue
                    if all(
                        sup != "floor" or math.hypot(x - px, y - py) > foot + pr + 0.03
                        for px, py, pr, sup in placed
                    ):
                        xy = (x, y)
                        break
            if xy is None:
                continue  # no room left: fewer objects
            z0 = _TABLE_HEIGHT if support == "table" else 0.0
            placed.append((xy[0], xy[1], foot, support))
            objects.append(
                SceneObject(
                    id=len(objects),
                    kind=kind,
                    centre_m=np.array([xy[0], xy[1], z0 + hz + 1e-4]),
                    axes_m=axes,
                    quat_xyzw=quat,
                    colour_rgb=colours[k],
                    support=support,
                )
            )
        return cls(
            objects=tuple(objects),
            table=True,
            table_yaw_rad=table_yaw,
            texture_seed=texture_seed,
            posters=posters,
        )

    @cached_property
    def _packed(self) -> dict[str, np.ndarray]:
        """Primitive arrays for the kernels: the objects first (index = label), then the table."""
        kinds, centres, rots, halves, mats, cols, labels = [], [], [], [], [], [], []
        for o in self.objects:
            kinds.append(_k.KIND_ELLIPSOID if o.kind == "ellipsoid" else _k.KIND_BOX)
            centres.append(o.centre_m)
            rots.append(o.rotation)
            halves.append(o.axes_m)
            mats.append(_k.MAT_OBJECT)
            cols.append(np.array(o.colour_rgb) / 255.0)
            labels.append(o.id)
        if self.table:
            R = Rotation.from_rotvec([0.0, 0.0, self.table_yaw_rad]).as_matrix()
            hl, hw = _TABLE_SIZE[0] / 2, _TABLE_SIZE[1] / 2
            th = _TABLE_TOP_THICKNESS
            parts = [((0.0, 0.0, _TABLE_HEIGHT - th / 2), (hl, hw, th / 2))]
            leg_h = (_TABLE_HEIGHT - th) / 2
            for sx in (-1, 1):
                for sy in (-1, 1):
                    parts.append(
                        ((sx * (hl - 0.07), sy * (hw - 0.07), leg_h), (0.025, 0.025, leg_h))
                    )
            for (lx, ly, lz), half in parts:
                kinds.append(_k.KIND_BOX)
                centres.append(R @ np.array([lx, ly, 0.0]) + np.array([0.0, 0.0, lz]))
                rots.append(R)
                halves.append(np.array(half))
                mats.append(_k.MAT_WOOD)
                cols.append(np.array([0.55, 0.36, 0.2]))
                labels.append(-1)
        n = len(kinds)
        halves_a = np.array(halves, dtype=np.float64).reshape(n, 3)
        kinds_a = np.array(kinds, dtype=np.int64)
        radii = np.where(
            kinds_a == _k.KIND_ELLIPSOID,
            halves_a.max(axis=1, initial=0.0),
            np.linalg.norm(halves_a, axis=1),
        )
        return {
            "kinds": kinds_a,
            "centres": np.array(centres, dtype=np.float64).reshape(n, 3),
            "rots": np.array(rots, dtype=np.float64).reshape(n, 3, 3),
            "halves": halves_a,
            "radii": radii * 1.0001 + 1e-6,
            "materials": np.array(mats, dtype=np.int64),
            "colours": np.array(cols, dtype=np.float64).reshape(n, 3),
            "labels": np.array(labels, dtype=np.int32),
            "room_lo": np.array(self.room_lo_m, dtype=np.float64),
            "room_hi": np.array(self.room_hi_m, dtype=np.float64),
            "light": np.array(self.light_m, dtype=np.float64),
        }


# --------------------------------------------------------------------------------------------
# Trajectories


class Trajectory(Protocol):
    """Anything that gives camera poses at given times."""

    def poses(self, times_s: np.ndarray) -> np.ndarray:
        """(n,) times, seconds -> (n, 4, 4) ``T_world_camera`` (camera optical frame)."""
        ...


def look_at(eye_m: Any, target_m: Any, roll_rad: float = 0.0) -> np.ndarray:
    """``T_world_camera`` (4, 4) of a camera at ``eye_m`` whose optical axis points at ``target_m``.

    The image x axis stays horizontal (world z up) before the roll about the optical axis; the
    view must not be vertical.
    """
    eye = check_array(eye_m, "eye_m", shape=(3,), finite=True)
    target = check_array(target_m, "target_m", shape=(3,), finite=True)
    fwd = target - eye
    n = np.linalg.norm(fwd)
    if n < 1e-9:
        raise InputError("look_at: eye_m and target_m coincide")
    fwd /= n
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:
        raise InputError("look_at: the view direction is vertical; the image x axis is undefined")
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.column_stack([right, down, fwd])
    if roll_rad:
        R = R @ Rotation.from_rotvec([0.0, 0.0, roll_rad]).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = eye
    return T


@dataclass(frozen=True)
class StaticTrajectory:
    """A camera that never moves (for tests of depth, noise and the IMU at rest)."""

    T_world_camera: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "T_world_camera", check_pose(self.T_world_camera))

    def poses(self, times_s: np.ndarray) -> np.ndarray:
        """(n,) times -> (n, 4, 4) copies of the fixed pose."""
        t = check_array(times_s, "times_s", ndim=1, finite=True)
        return np.broadcast_to(self.T_world_camera, (t.size, 4, 4)).copy()


@dataclass(frozen=True)
class OrbitTrajectory:
    """A smooth closed loop around the table, looking at its top (module docstring).

    At angle θ = start + 2π t / period the camera is at radius ``radius_m + radius_wobble_m
    sin 2θ`` and height ``height_m + height_wobble_m sin(3θ + φ1)``; it looks at
    ``target_m`` displaced by ``target_wobble_m`` (sin 2θ, cos 3θ, 0), turned by a yaw of
    ``yaw_wobble_rad sin(5θ + φ2)`` about world z and rolled by ``roll_wobble_rad sin(4θ + φ3)``.
    Every term is periodic in θ, so the path closes after ``period_s``.
    """

    radius_m: float = 1.6
    radius_wobble_m: float = 0.15
    height_m: float = 1.25
    height_wobble_m: float = 0.06
    period_s: float = 10.0
    start_rad: float = 0.0
    target_m: tuple[float, float, float] = (0.0, 0.0, _TABLE_HEIGHT)
    target_wobble_m: float = 0.06
    yaw_wobble_rad: float = 0.05
    roll_wobble_rad: float = 0.03
    phases_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.period_s) and self.period_s > 0):
            raise InputError(f"period_s: expected a finite number > 0, got {self.period_s!r}")
        if not (self.radius_m - abs(self.radius_wobble_m) > 0.1):
            raise InputError(
                f"radius_m: expected radius_m - |radius_wobble_m| > 0.1 m, got {self.radius_m!r} "
                f"and {self.radius_wobble_m!r}"
            )

    @classmethod
    def generate(cls, seed: int = 0, period_s: float = 10.0) -> OrbitTrajectory:
        """The default loop of ``seed``: seeded start angle and wobble phases."""
        rng = np.random.default_rng([_check_seed(seed), _STREAM_TRAJECTORY])
        start = float(rng.uniform(0.0, 2.0 * math.pi))
        phases = tuple(float(v) for v in rng.uniform(0.0, 2.0 * math.pi, size=3))
        return cls(period_s=period_s, start_rad=start, phases_rad=phases)  # type: ignore[arg-type]

    def poses(self, times_s: np.ndarray) -> np.ndarray:
        """(n,) times, seconds -> (n, 4, 4) ``T_world_camera``."""
        t = check_array(times_s, "times_s", ndim=1, finite=True)
        th = self.start_rad + 2.0 * math.pi * t / self.period_s
        p1, p2, p3 = self.phases_rad
        rad = self.radius_m + self.radius_wobble_m * np.sin(2.0 * th)
        eye = np.stack(
            [
                rad * np.cos(th),
                rad * np.sin(th),
                self.height_m + self.height_wobble_m * np.sin(3 * th + p1),
            ],
            axis=1,
        )
        tgt = np.asarray(self.target_m) + self.target_wobble_m * np.stack(
            [np.sin(2 * th), np.cos(3 * th), np.zeros_like(th)], axis=1
        )
        fwd = tgt - eye
        fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right, axis=1, keepdims=True)
        down = np.cross(fwd, right)
        R = np.stack([right, down, fwd], axis=2)
        yaw = Rotation.from_rotvec(
            np.outer(self.yaw_wobble_rad * np.sin(5 * th + p2), [0.0, 0.0, 1.0])
        ).as_matrix()
        roll = Rotation.from_rotvec(
            np.outer(self.roll_wobble_rad * np.sin(4 * th + p3), [0.0, 0.0, 1.0])
        ).as_matrix()
        T = np.zeros((t.size, 4, 4))
        T[:, :3, :3] = yaw @ R @ roll
        T[:, :3, 3] = eye
        T[:, 3, 3] = 1.0
        return T


def ideal_imu(
    trajectory: Trajectory, times_s: Any, h_s: float = 1e-3
) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free gyro and accelerometer readings along ``trajectory`` at ``times_s``.

    Central differences with step ``h_s``: the body angular rate is
    log(R(t − h)ᵀ R(t + h)) / 2h, the acceleration (p(t + h) − 2 p(t) + p(t − h)) / h², and the
    specific force f = R(t)ᵀ (a − g) with g = (0, 0, −:data:`GRAVITY_M_S2`).

    Returns
    -------
    gyro_rad_s, accel_m_s2 : numpy.ndarray
        (n, 3) each, camera optical frame.
    """
    t = check_array(times_s, "times_s", ndim=1, finite=True)
    if not (np.isfinite(h_s) and h_s > 0):
        raise InputError(f"h_s: expected a finite step > 0 seconds, got {h_s!r}")
    if t.size == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    T = trajectory.poses(np.concatenate([t - h_s, t, t + h_s]))
    Tm, T0, Tp = T[: t.size], T[t.size : 2 * t.size], T[2 * t.size :]
    rel = np.einsum("nji,njk->nik", Tm[:, :3, :3], Tp[:, :3, :3])
    gyro = Rotation.from_matrix(rel).as_rotvec() / (2.0 * h_s)
    acc_w = (Tp[:, :3, 3] - 2.0 * T0[:, :3, 3] + Tm[:, :3, 3]) / (h_s * h_s)
    acc_w[:, 2] += GRAVITY_M_S2
    accel = np.einsum("nji,nj->ni", T0[:, :3, :3], acc_w)
    return gyro, accel


# --------------------------------------------------------------------------------------------
# Rendering and noise


@dataclass(frozen=True)
class View:
    """What :func:`render_view` sees: exact, noise-free images.

    Attributes
    ----------
    depth_m : numpy.ndarray
        float32 (H, W) exact depth along the optical axis, metres (every pixel hits something).
    rgb : numpy.ndarray
        float32 (H, W, 3) colour levels 0..255, before noise and rounding.
    labels : numpy.ndarray
        int32 (H, W) object id per pixel, -1 background.
    cos_incidence : numpy.ndarray
        float32 (H, W) cosine of the angle between the pixel ray and the surface normal.
    """

    depth_m: np.ndarray
    rgb: np.ndarray
    labels: np.ndarray
    cos_incidence: np.ndarray


def render_view(scene: Scene, T_world_camera: Any, intrinsics: Intrinsics) -> View:
    """Ray-cast ``scene`` from a camera at ``T_world_camera`` (one ray per pixel centre).

    Parameters
    ----------
    scene : Scene
        The world.
    T_world_camera : array_like
        (4, 4) pose of the camera optical frame in the world; the camera must be inside the room.
    intrinsics : Intrinsics
        Pinhole intrinsics without distortion.

    Returns
    -------
    View
        Exact depth, colour, labels and incidence cosines.
    """
    if not isinstance(scene, Scene):
        raise InputError(f"scene: expected a Scene, got {type(scene).__name__}")
    if not isinstance(intrinsics, Intrinsics):
        raise InputError(f"intrinsics: expected an Intrinsics, got {type(intrinsics).__name__}")
    if intrinsics.distortion and any(intrinsics.distortion):
        raise InputError("intrinsics: the synthetic camera renders without distortion")
    T = check_pose(T_world_camera)
    pk = scene._packed
    cam = np.ascontiguousarray(T[:3, 3])
    if np.any(cam <= pk["room_lo"]) or np.any(cam >= pk["room_hi"]):
        raise InputError(f"T_world_camera: the camera at {cam.tolist()} is outside the room")
    R = np.ascontiguousarray(T[:3, :3])
    W, H = intrinsics.width, intrinsics.height
    depth = np.empty((H, W), dtype=np.float64)
    prim = np.empty((H, W), dtype=np.int32)
    face = np.empty((H, W), dtype=np.int8)
    fx, fy, cx, cy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    _k.cast(W, H, fx, fy, cx, cy, R, cam, pk["room_lo"], pk["room_hi"], pk["kinds"], pk["centres"],
            pk["rots"], pk["halves"], pk["radii"], depth, prim, face)  # fmt: skip
    rgb = np.empty((H, W, 3), dtype=np.float32)
    cos_inc = np.empty((H, W), dtype=np.float32)
    labels = np.empty((H, W), dtype=np.int32)
    depth32 = np.empty((H, W), dtype=np.float32)
    _k.shade(W, H, fx, fy, cx, cy, R, cam, depth, prim, face, pk["kinds"], pk["centres"],
             pk["rots"], pk["halves"], pk["materials"], pk["colours"], scene.posters,
             pk["light"], scene.texture_seed, rgb, cos_inc, pk["labels"], labels,
             depth32)  # fmt: skip
    return View(depth_m=depth32, rgb=rgb, labels=labels, cos_incidence=cos_inc)


def kinect_depth_noise(
    depth_m: Any,
    rng: np.random.Generator,
    config: SyntheticConfig | None = None,
    cos_incidence: Any = None,
    depth_scale: float = 5000.0,
) -> np.ndarray:
    """Apply the Kinect-like depth model of the module docstring to exact depth.

    Parameters
    ----------
    depth_m : array_like
        float (H, W) exact depth, metres (0 or non-finite = no surface).
    rng : numpy.random.Generator
        Source of the noise (one call per draw, in a fixed order: axial normals, edge uniforms,
        random-dropout uniforms).
    config : SyntheticConfig, optional
        Noise settings (defaults when omitted). With ``depth_noise`` false only the
        quantisation and the valid range apply.
    cos_incidence : array_like, optional
        float (H, W) incidence cosines; pixels below ``grazing_cos_min`` become invalid.
    depth_scale : float
        Quantisation step is 1 / depth_scale metres.

    Returns
    -------
    numpy.ndarray
        float32 (H, W) metres, 0 = invalid, every valid value a multiple of 1 / depth_scale.

    References
    ----------
    C. V. Nguyen, S. Izadi, D. Lovell, "Modeling Kinect Sensor Noise for Improved 3D
    Reconstruction and Tracking", 3DIMPVT 2012 (axial σ_z = 0.0012 + 0.0019 (z − 0.4)² m).
    """
    cfg = SyntheticConfig() if config is None else config
    if not isinstance(cfg, SyntheticConfig):
        raise InputError(f"config: expected a SyntheticConfig, got {type(cfg).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise InputError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
    # float32 input stays float32 (the kernel widens each value, as the float64 copy would).
    f32 = isinstance(depth_m, np.ndarray) and depth_m.dtype == np.float32
    z = check_array(depth_m, "depth_m", dtype=np.float32 if f32 else np.float64, ndim=2)
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise InputError(f"depth_scale: expected a finite number > 0, got {depth_scale!r}")
    ci = None
    if cos_incidence is not None:
        f32 = isinstance(cos_incidence, np.ndarray) and cos_incidence.dtype == np.float32
        ci = check_array(
            cos_incidence, "cos_incidence", dtype=np.float32 if f32 else np.float64, shape=z.shape
        )
    dummy = np.zeros((1, 1), dtype=np.float32)
    normals = u_edge = u_drop = dummy
    if cfg.depth_noise:
        # The draws, always whole images in this order (they define the output).
        normals = _rng.standard_normal_f32(rng, z.shape)
        u_edge = _rng.random_f32(rng, z.shape)
        u_drop = _rng.random_f32(rng, z.shape)
    a, b, z0 = cfg.axial_sigma_m
    out = np.empty(z.shape, dtype=np.float32)
    _k.depth_noise(z, normals, u_edge, u_drop, dummy.astype(np.float64) if ci is None else ci,
                   bool(cfg.depth_noise), ci is not None, float(a), float(b), float(z0),
                   float(depth_scale), float(cfg.depth_min_m), float(cfg.depth_max_m),
                   float(cfg.grazing_cos_min), float(cfg.edge_jump_m),
                   np.float32(cfg.edge_dropout), np.float32(cfg.random_dropout), out)  # fmt: skip
    return out


def object_pixels(frame: RGBDFrame, object_id: int, *, valid_only: bool = False) -> np.ndarray:
    """Boolean (H, W) mask of the pixels of ground-truth object ``object_id`` in ``frame``.

    With ``valid_only`` the mask keeps only pixels with valid depth (``depth_m > 0``).
    """
    if not isinstance(frame, RGBDFrame):
        raise InputError(f"frame: expected an RGBDFrame, got {type(frame).__name__}")
    if frame.labels_gt is None:
        raise InputError("frame: has no ground-truth labels (labels_gt is None)")
    if isinstance(object_id, bool) or not isinstance(object_id, int | np.integer) or object_id < 0:
        raise InputError(f"object_id: expected a non-negative integer, got {object_id!r}")
    mask = frame.labels_gt == object_id
    if valid_only:
        mask &= frame.depth_m > 0
    return mask


# --------------------------------------------------------------------------------------------
# The source


class SyntheticSource(Source):
    """The seeded synthetic RGB-D sequence (``synthetic[:SEED]``); see the module docstring.

    Parameters
    ----------
    seed : int
        Seed of the scene, trajectory phases, IMU bias and every noise draw (≥ 0).
    config : CansConfig or SyntheticConfig, optional
        Settings (``imaging.sources.synthetic``); defaults when omitted.
    frames : int, optional
        Length of the sequence (default ``config.frames``, 300 = one loop).
    width, height : int
        Image size (default 640 × 480); the intrinsics scale with it (:func:`synthetic_intrinsics`).
    scene : Scene, optional
        A world other than ``Scene.generate(seed)``.
    trajectory : Trajectory, optional
        A camera path other than ``OrbitTrajectory.generate(seed, config.loop_period_s)``.

    Attributes
    ----------
    intrinsics : Intrinsics
        Of every frame.
    scene : Scene
        The world.
    imu_bias : dict
        ``{"gyro_rad_s": [3], "accel_m_s2": [3]}`` constant biases, camera frame.
    """

    def __init__(
        self,
        seed: int = 0,
        config: Any = None,
        *,
        frames: int | None = None,
        width: int = 640,
        height: int = 480,
        scene: Scene | None = None,
        trajectory: Trajectory | None = None,
    ) -> None:
        self.seed = _check_seed(seed)
        if config is None:
            cfg = SyntheticConfig()
        elif isinstance(config, SyntheticConfig):
            cfg = config
        elif hasattr(config, "imaging") and isinstance(
            getattr(config.imaging.sources, "synthetic", None), SyntheticConfig
        ):
            cfg = config.imaging.sources.synthetic
        else:
            raise InputError(
                f"config: expected a CansConfig or SyntheticConfig, got {type(config).__name__}"
            )
        self.config: SyntheticConfig = cfg
        if frames is None:
            frames = cfg.frames
        if isinstance(frames, bool) or not isinstance(frames, int | np.integer) or frames < 1:
            raise InputError(f"frames: expected a positive integer, got {frames!r}")
        self.n_frames = int(frames)
        self.intrinsics = synthetic_intrinsics(width, height)
        if scene is not None and not isinstance(scene, Scene):
            raise InputError(f"scene: expected a Scene, got {type(scene).__name__}")
        self.scene = Scene.generate(self.seed) if scene is None else scene
        if trajectory is None:
            trajectory = OrbitTrajectory.generate(self.seed, cfg.loop_period_s)
        elif not callable(getattr(trajectory, "poses", None)):
            raise InputError(
                f"trajectory: expected an object with poses(times_s), got {type(trajectory).__name__}"
            )
        self._trajectory = trajectory
        rng = np.random.default_rng([self.seed, _STREAM_BIAS])
        self._gyro_bias = (
            rng.normal(0.0, cfg.gyro_bias_sigma, 3) if cfg.gyro_bias_sigma else np.zeros(3)
        )
        self._accel_bias = (
            rng.normal(0.0, cfg.accel_bias_sigma, 3) if cfg.accel_bias_sigma else np.zeros(3)
        )
        self.skipped = 0

    def __len__(self) -> int:
        return self.n_frames

    @property
    def objects(self) -> list[dict[str, Any]]:
        """Ground-truth objects as JSON-able dicts (id, kind, centre_m, axes_m, quat_xyzw,
        colour_rgb, support), world frame; a fresh list on every access."""
        return [o.to_dict() for o in self.scene.objects]

    @property
    def imu_bias(self) -> dict[str, list[float]]:
        """The constant IMU biases of this seed, camera frame."""
        return {
            "gyro_rad_s": [float(v) for v in self._gyro_bias],
            "accel_m_s2": [float(v) for v in self._accel_bias],
        }

    @property
    def camera_path(self) -> Trajectory:
        """The camera's trajectory model (``poses(times_s)`` at any time, e.g. IMU rate)."""
        return self._trajectory

    @property
    def stamps_s(self) -> np.ndarray:
        """(N,) frame times, seconds (k / rate_hz)."""
        return np.arange(self.n_frames, dtype=np.float64) / self.config.rate_hz

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth poses of all frames without rendering.

        Returns
        -------
        poses : numpy.ndarray
            (N, 4, 4) ``T_world_camera`` of each frame.
        stamps_s : numpy.ndarray
            (N,) frame times, seconds.
        """
        stamps = self.stamps_s
        return self._trajectory.poses(stamps), stamps

    def _check_index(self, k: Any) -> int:
        if isinstance(k, bool) or not isinstance(k, int | np.integer) or not 0 <= k < self.n_frames:
            raise InputError(f"frame index: expected an integer in [0, {self.n_frames}), got {k!r}")
        return int(k)

    def imu_for_frame(self, k: int) -> np.ndarray:
        """IMU samples that arrive with frame ``k``: (n, 7) rows ``stamp_s wx wy wz ax ay az``.

        Samples at t = j / imu_rate_hz with t in (t_{k-1}, t_k] (frame 0: t = 0 only).
        """
        k = self._check_index(k)
        fr, ir = self.config.rate_hz, self.config.imu_rate_hz
        j_hi = (k * ir) // fr
        j_lo = 0 if k == 0 else ((k - 1) * ir) // fr + 1
        j = np.arange(j_lo, j_hi + 1)
        if j.size == 0:
            return np.zeros((0, 7))
        t = j / ir
        gyro, accel = ideal_imu(self._trajectory, t)
        rng = np.random.default_rng([self.seed, _STREAM_IMU, k])
        noise = rng.standard_normal((j.size, 6))
        sq = math.sqrt(ir)
        gyro = gyro + self._gyro_bias + noise[:, :3] * (self.config.gyro_noise_density * sq)
        accel = accel + self._accel_bias + noise[:, 3:] * (self.config.accel_noise_density * sq)
        return np.column_stack([t, gyro, accel])

    def colour_gain(self, k: int) -> float:
        """Frame ``k``'s colour gain ``exp(colour_gain_sigma · n)``, n ~ N(0, 1) of its own
        stream (1.0 when ``colour_gain_sigma`` is 0): the whole image is scaled by it before
        the colour noise, as a camera's auto exposure does from one frame to the next."""
        k = self._check_index(k)
        sg = self.config.colour_gain_sigma
        if sg <= 0:
            return 1.0
        n = np.random.default_rng([self.seed, _STREAM_GAIN, k]).standard_normal()
        return float(np.exp(sg * n))

    def frame(self, k: int) -> RGBDFrame:
        """Render frame ``k`` (random access; the same result whatever was read before)."""
        k = self._check_index(k)
        stamp = k / self.config.rate_hz
        T = self._trajectory.poses(np.array([stamp]))[0]
        view = render_view(self.scene, T, self.intrinsics)
        cfg = self.config
        depth = kinect_depth_noise(
            view.depth_m,
            np.random.default_rng([self.seed, _STREAM_DEPTH, k]),
            cfg,
            cos_incidence=view.cos_incidence,
            depth_scale=self.intrinsics.depth_scale,
        )
        rgb = view.rgb
        gain = self.colour_gain(k)
        if gain != 1.0:
            rgb *= np.float32(gain)  # view.rgb is this frame's own array
        noise = np.zeros((1, 1, 1), dtype=np.float32)
        if cfg.colour_noise > 0:
            crng = np.random.default_rng([self.seed, _STREAM_COLOUR, k])
            noise = _rng.standard_normal_f32(crng, rgb.shape)
        # rint(rgb + sigma n) clipped to 0..255, in float32, in one pass.
        rgb8 = np.empty(rgb.shape, dtype=np.uint8)
        _k.colour_quantise(rgb, noise, np.float32(cfg.colour_noise), cfg.colour_noise > 0, rgb8)
        return RGBDFrame(
            index=k,
            stamp_s=stamp,
            rgb=rgb8,
            depth_m=depth,
            intrinsics=self.intrinsics,
            T_world_camera_gt=T,
            imu=self.imu_for_frame(k),
            labels_gt=view.labels,
        )

    def __iter__(self) -> Iterator[RGBDFrame]:
        for k in range(self.n_frames):
            yield self.frame(k)

    def handles(self) -> Iterator[FrameHandle]:
        """A :class:`~cans.imaging.frames.FrameHandle` per frame; ``load()`` renders it."""
        for k in range(self.n_frames):
            stamp = k / self.config.rate_hz
            yield FrameHandle(k, stamp, self.imu_for_frame(k), functools.partial(self.frame, k))
