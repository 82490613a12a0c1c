"""Obstacles for the planner: ellipsoids and prisms (oriented boxes), their inflation and clearance.

An :class:`Obstacle` is a small typed record (``kind``, ``center_m``, ``axes_m``, ``quat_xyzw``,
``id``); :meth:`Obstacle.from_feature` converts an imaging/map :class:`~cans.imaging.features.Feature`.
Its rotation matrix ``R`` has the primary, secondary and tertiary axis directions as columns, so a
world point ``x`` has body coordinates ``u = R.T (x - center)``.

Two geometries are used:

* **the penalty geometry** (what the optimiser sees), inflated by the safety margin ``m``: an
  ellipsoid is ``d^2 = sum_i (u_i / (a_i + m))^2`` (the quadratic form
  ``(x - x0).T A (x - x0)`` with ``A = R diag(1 / (a + m)^2) R.T``); a prism of half extents
  ``h`` is the smooth superellipsoid ``d^2 = (sum_i (u_i / s_i)^p)^(2/p)`` with
  ``s_i = 3^(1/p) (h_i + m)``, which circumscribes the inflated box (its corners have ``d = 1``)
  and overestimates it by the factor ``3^(1/p)`` across the faces (1.147 for ``p = 8``).
* **the true geometry** (what success and clearance are judged on), not inflated: ellipsoid
  inside test ``sum (u_i / a_i)^2 < 1``, box inside test ``max |u_i| / h_i < 1``, and exact
  Euclidean distances (:func:`clearance`). Axes below ``MIN_CHECK_AXIS_M`` (5 mm) count as
  5 mm there, so that flat features cannot slip between the samples of the check.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from cans.config.errors import InputError
from cans.config.validation import check_array

__all__ = [
    "Obstacle",
    "ObstacleKind",
    "PackedObstacles",
    "clearance",
    "ellipsoid_distance",
    "inside_matrix",
    "pack_obstacles",
    "rotation_from_quat_xyzw",
    "to_obstacles",
]

ObstacleKind = Literal["ellipsoid", "prism"]

#: Smallest axis of the true geometry in inside tests and clearances, metres: a flat feature
#: (a zero axis, e.g. a wall patch) is checked as a 1 cm thick slab, thicker than the spacing of
#: the dense check's samples on paths up to 10 m long (1000 samples), so no sample skips it.
MIN_CHECK_AXIS_M = 0.005


def rotation_from_quat_xyzw(q: np.ndarray) -> np.ndarray:
    """The (3, 3) rotation matrix of a unit quaternion ``q = (x, y, z, w)`` (scalar last)."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass(frozen=True)
class Obstacle:
    """An obstacle in the world frame.

    Attributes
    ----------
    kind : {"ellipsoid", "prism"}
        Ellipsoid, or prism (an oriented box).
    center_m : numpy.ndarray
        (3,) centre, metres, world frame.
    axes_m : numpy.ndarray
        (3,) semi-axes (ellipsoid) or half extents (prism), metres; finite and >= 0 (a zero
        axis is a flat obstacle, which needs a positive safety margin to be planned around).
    quat_xyzw : numpy.ndarray
        (4,) unit quaternion, scalar last, whose rotation matrix has the axis directions as
        columns.
    id : int
        Map id (-1 when unknown); the query loop uses it to tell obstacles apart.
    """

    kind: ObstacleKind
    center_m: np.ndarray
    axes_m: np.ndarray
    quat_xyzw: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))
    id: int = -1

    def __post_init__(self) -> None:
        if self.kind not in ("ellipsoid", "prism"):
            raise InputError(f"Obstacle.kind: expected 'ellipsoid' or 'prism', got {self.kind!r}")
        c = check_array(self.center_m, "Obstacle.center_m", shape=(3,), finite=True)
        a = check_array(self.axes_m, "Obstacle.axes_m", shape=(3,))
        if not np.isfinite(a).all() or (a < 0).any():
            raise InputError(
                f"Obstacle.axes_m: expected finite non-negative axes (degenerate obstacle "
                f"id={self.id}), got {a.tolist()}"
            )
        q = check_array(self.quat_xyzw, "Obstacle.quat_xyzw", shape=(4,), finite=True)
        n = float(np.linalg.norm(q))
        if not 0.99 < n < 1.01:
            raise InputError(f"Obstacle.quat_xyzw: expected a unit quaternion, got norm {n:.4f}")
        object.__setattr__(self, "center_m", c)
        object.__setattr__(self, "axes_m", a)
        object.__setattr__(self, "quat_xyzw", q / n)
        object.__setattr__(self, "id", int(self.id))

    @classmethod
    def from_feature(cls, feature: Any, id: int = -1) -> Obstacle:
        """Convert a :class:`~cans.imaging.features.Feature` (world frame) to an obstacle."""
        try:
            return cls(
                feature.kind, feature.centroid_m, feature.axes_m, feature.quat_xyzw, id=int(id)
            )
        except AttributeError as exc:
            raise InputError(f"feature: expected a Feature-like record, got {feature!r}") from exc

    @classmethod
    def from_metrics(
        cls, kind: str, center_m: Any, axes_m: Any, quat_xyzw: Any, id: int = -1
    ) -> Obstacle:
        """An obstacle from map metrics, whose quaternion need not be unit.

        The store keeps each quaternion element as a metric averaged over observations, so a
        map's quaternions are generally not unit (norms down to about 0.4 were seen in demo
        maps). A quaternion of norm at least 0.1 is normalised; a smaller or non-finite one
        leaves the orientation unknown, and the obstacle becomes the sphere that holds it in
        every orientation (radius: the largest semi-axis, or the half diagonal of a box).
        """
        q = np.asarray(quat_xyzw, dtype=np.float64).reshape(-1)
        n = float(np.linalg.norm(q)) if q.shape == (4,) and np.isfinite(q).all() else 0.0
        if n >= 0.1:
            return cls(kind, center_m, axes_m, q / n, id=id)
        a = check_array(axes_m, "Obstacle.axes_m", shape=(3,), finite=True)
        r = float(np.linalg.norm(a)) if kind == "prism" else float(a.max(initial=0.0))
        return cls("ellipsoid", center_m, np.full(3, r), id=id)

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) rotation matrix, axis directions as columns."""
        return rotation_from_quat_xyzw(self.quat_xyzw)

    def bounding_radius(self, margin_m: float = 0.0) -> float:
        """Radius of a sphere about the centre that holds the obstacle inflated by ``margin_m``."""
        a = self.axes_m + margin_m
        return float(np.linalg.norm(a)) if self.kind == "prism" else float(a.max())

    def key(self) -> tuple:
        """A hashable identity: the id when known, else the geometry."""
        if self.id >= 0:
            return ("id", self.id)
        return (self.kind, *self.center_m.tolist(), *self.axes_m.tolist(), *self.quat_xyzw.tolist())


def to_obstacles(items: Iterable[Any]) -> list[Obstacle]:
    """Turn a sequence of :class:`Obstacle` or Feature-like records into obstacles (features of
    kind ``area``, areas of interest, are surfaces, not obstacles: left out)."""
    if items is None:
        return []
    if isinstance(items, Obstacle):
        raise InputError("obstacles: expected a sequence of obstacles, got a single Obstacle")
    out = []
    for i, item in enumerate(items):
        if isinstance(item, Obstacle):
            out.append(item)
        elif hasattr(item, "centroid_m"):
            if getattr(item, "kind", None) == "area":
                continue
            out.append(Obstacle.from_feature(item, id=i))
        else:
            raise InputError(
                f"obstacles[{i}]: expected an Obstacle or a Feature, got {type(item).__name__}"
            )
    return out


@dataclass(frozen=True)
class PackedObstacles:
    """Obstacles as contiguous arrays for the kernels (one row per obstacle).

    ``inv_scale`` holds ``1 / s_i`` of the penalty geometry (inflated), ``inv_true`` that of the
    true geometry (``1 / a_i``; ``inf`` for a zero axis), ``power`` 2 for ellipsoids and ``p`` for
    prisms, ``radius2`` the squared radius of a sphere about the centre holding the penalty body.
    """

    centers: np.ndarray  # (K, 3)
    rotations: np.ndarray  # (K, 3, 3)
    axes: np.ndarray  # (K, 3) true axes, at least MIN_CHECK_AXIS_M
    inv_scale: np.ndarray  # (K, 3)
    power: np.ndarray  # (K,) int64
    radius2: np.ndarray  # (K,)
    is_prism: np.ndarray  # (K,) bool
    ids: np.ndarray  # (K,) int64

    def __len__(self) -> int:
        return int(self.centers.shape[0])

    def test_geometry(self, inflation_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Inverse axes (K, 3) and bounding radii squared (K,) of the bodies inflated by
        ``inflation_m`` (0 = the true bodies), for inside tests."""
        a = np.maximum(self.axes + inflation_m, 1e-12)
        r2 = np.where(self.is_prism, (a * a).sum(axis=1), a.max(axis=1) ** 2)
        return 1.0 / a, r2


def pack_obstacles(
    obstacles: Sequence[Obstacle], margin_m: float, prism_power: int = 8
) -> PackedObstacles:
    """Pack obstacles for the kernels with the safety margin ``margin_m`` (metres).

    Raises
    ------
    InputError
        When an obstacle has a zero axis and ``margin_m`` is 0 (it would have no volume).
    """
    k = len(obstacles)
    centers = np.array([ob.center_m for ob in obstacles]).reshape(k, 3)
    true_axes = np.array([ob.axes_m for ob in obstacles]).reshape(k, 3)
    quats = np.array([ob.quat_xyzw for ob in obstacles]).reshape(k, 4)
    is_prism = np.array([ob.kind == "prism" for ob in obstacles], dtype=bool).reshape(k)
    ids = np.array([ob.id for ob in obstacles], dtype=np.int64).reshape(k)
    a = true_axes + margin_m
    bad = (a <= 0).any(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(
            f"obstacles[{i}] (id={ids[i]}): axes {true_axes[i].tolist()} with safety margin "
            f"{margin_m} m leave no volume; expected positive axes or a positive margin"
        )
    x, y, z, w = (quats / np.linalg.norm(quats, axis=1, keepdims=True)).T
    rotations = np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    ).reshape(k, 3, 3)
    axes = np.maximum(true_axes, MIN_CHECK_AXIS_M)
    grow = 3.0 ** (1.0 / prism_power)
    s = np.where(is_prism[:, None], grow * a, a)
    # The superellipsoid reaches beyond max(s) off-axis: bound it by |s|.
    radius2 = np.where(is_prism, (s * s).sum(axis=1), s.max(axis=1, initial=0.0) ** 2)
    power = np.where(is_prism, prism_power, 2).astype(np.int64)
    inv_scale = 1.0 / s
    return PackedObstacles(centers, rotations, axes, inv_scale, power, radius2, is_prism, ids)


def _body(points: np.ndarray, packed: PackedObstacles) -> np.ndarray:
    """(P, K, 3) body coordinates of every point in every obstacle."""
    d = points[:, None, :] - packed.centers[None, :, :]
    return np.einsum("pki,kij->pkj", d, packed.rotations)


def inside_matrix(points: np.ndarray, packed: PackedObstacles) -> np.ndarray:
    """(P, K) True where point p lies strictly inside obstacle k's true (un-inflated) body."""
    inv, _ = packed.test_geometry(0.0)
    u = np.abs(_body(points, packed) * inv[None])
    ell = (u * u).sum(axis=2) < 1.0
    box = u.max(axis=2) < 1.0
    return np.where(packed.is_prism[None, :], box, ell)


def ellipsoid_distance(y: np.ndarray, axes: np.ndarray, iterations: int = 80) -> np.ndarray:
    """Euclidean distance from body-frame points to the surface of axis-aligned ellipsoids.

    For a point outside, the closest surface point is ``x_i = a_i^2 y_i / (t + a_i^2)`` where
    ``t > 0`` is the unique root of ``F(t) = sum_i (a_i y_i / (t + a_i^2))^2 - 1`` (F decreases
    monotonically on ``t > -min a_i^2``); the root is bracketed in ``(0, |y| max a_i]`` and found
    by bisection to double precision (D. Eberly, "Distance from a point to an ellipse, an
    ellipsoid, or a hyperellipsoid", Geometric Tools, 2013). Points inside or on the surface
    return ``0`` (penetration is reported separately, as a negative bound, by :func:`clearance`).

    Parameters
    ----------
    y : numpy.ndarray
        (P, 3) points in the ellipsoid's body frame, metres.
    axes : numpy.ndarray
        (P, 3) semi-axes of the ellipsoid each point is measured against (> 0), metres.
    iterations : int
        Bisection steps (80 halves the bracket below double precision).

    Returns
    -------
    numpy.ndarray
        (P,) distances, metres.
    """
    y = np.abs(np.asarray(y, dtype=np.float64))
    a2 = np.asarray(axes, dtype=np.float64) ** 2
    out = np.zeros(y.shape[0])
    outside = (y * y / a2).sum(axis=1) > 1.0
    if not outside.any():
        return out
    yo, ao2 = y[outside], a2[outside]
    lo = np.zeros(yo.shape[0])
    hi = np.linalg.norm(yo, axis=1) * np.sqrt(ao2.max(axis=1))
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        f = (((np.sqrt(ao2) * yo) / (mid[:, None] + ao2)) ** 2).sum(axis=1) - 1.0
        pos = f > 0
        lo = np.where(pos, mid, lo)
        hi = np.where(pos, hi, mid)
    t = 0.5 * (lo + hi)
    x = ao2 * yo / (t[:, None] + ao2)
    out[outside] = np.linalg.norm(yo - x, axis=1)
    return out


def clearance(points: np.ndarray, obstacles: PackedObstacles | Sequence[Obstacle]) -> np.ndarray:
    """Signed distance from each point to the nearest true (un-inflated) obstacle, metres.

    Outside every obstacle the value is the exact Euclidean distance to the nearest surface
    (ellipsoids by :func:`ellipsoid_distance`, boxes in closed form). Inside an obstacle it is
    negative: exactly minus the depth for a box, and for an ellipsoid ``-(1 - d) min a_i`` with
    ``d`` the normalised radius, a lower bound on the depth that is exact on the minor axis.
    Only pairs whose cheap lower bound ``(d - 1) min a_i`` (valid because
    ``E + (d - 1) min a_i B`` is contained in ``d E``) can beat the best cheap upper bound
    ``|x - x0| (1 - 1/d)`` are solved exactly.

    Parameters
    ----------
    points : numpy.ndarray
        (P, 3) world points, metres.
    obstacles : PackedObstacles or sequence of Obstacle
        The obstacles (packed ones are measured on their true axes).

    Returns
    -------
    numpy.ndarray
        (P,) signed clearances (``inf`` when there is no obstacle).
    """
    pts = check_array(points, "points", shape=(None, 3), finite=True)
    packed = (
        obstacles
        if isinstance(obstacles, PackedObstacles)
        else pack_obstacles(to_obstacles(obstacles), margin_m=1.0)
    )
    p = pts.shape[0]
    if len(packed) == 0:
        return np.full(p, np.inf)
    axes = np.maximum(packed.axes, 1e-12)[None, :, :]  # (1, K, 3)
    u = _body(pts, packed)  # (P, K, 3)
    au = np.abs(u)
    # Boxes: exact signed distance.
    q = au - axes
    box_out = np.linalg.norm(np.maximum(q, 0.0), axis=2)
    box_in = np.minimum(q.max(axis=2), 0.0)
    box_d = np.where(q.max(axis=2) > 0, box_out, box_in)
    # Ellipsoids: bounds, then exact where needed.
    d = np.sqrt(((u / axes) ** 2).sum(axis=2))  # (P, K)
    amin = axes.min(axis=2)
    r = np.linalg.norm(u, axis=2)
    with np.errstate(divide="ignore", invalid="ignore"):
        ub = np.where(d > 1.0, r * (1.0 - 1.0 / d), -(1.0 - d) * amin)
    lb = np.where(d > 1.0, (d - 1.0) * amin, ub)
    is_prism = packed.is_prism[None, :]
    ub = np.where(is_prism, box_d, ub)
    lb = np.where(is_prism, box_d, lb)
    best_ub = ub.min(axis=1, keepdims=True)
    need = (~is_prism) & (d > 1.0) & (lb < best_ub)
    exact = ub.copy()
    if need.any():
        pi, ki = np.nonzero(need)
        exact[pi, ki] = ellipsoid_distance(u[pi, ki], np.broadcast_to(axes, u.shape)[pi, ki])
    return exact.min(axis=1)
