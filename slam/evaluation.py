"""Trajectory evaluation: absolute trajectory error after SE(3) alignment and relative pose error.

Definitions follow Sturm et al. (IROS 2012, the TUM RGB-D benchmark):

- the estimate is associated with the ground truth by nearest timestamp (at most ``max_dt_s``
  apart);
- ATE: the estimated positions are aligned to the ground truth by the rigid transform (rotation
  and translation, no scale) minimising the squared error (Umeyama 1991, "Least-squares
  estimation of transformation parameters between two point patterns"); the ATE RMSE is the RMS
  of the remaining position errors;
- rotation RMSE: the RMS of the angle of ``R_gt⁻¹ · R_a · R_est`` over the associated poses,
  where ``R_a`` is the world rotation that best aligns the orientations (the projection onto
  SO(3) of ``Σ R_gt R_estᵀ``, the chordal L2 mean). The rotation of the position alignment is
  not used here: when a camera mostly turns in place (TUM fr1_rpy) its positions span a few
  centimetres and fix that rotation poorly, while the orientations fix ``R_a`` well;
- RPE: for pose pairs ``delta`` frames apart, the error of the relative motion
  ``(T_gt,i⁻¹ T_gt,i+δ)⁻¹ (T_est,i⁻¹ T_est,i+δ)``: RMS of its translation (m) and of its
  rotation angle (deg).
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from cans.config.errors import DataError, InputError
from cans.config.validation import check_array
from cans.imaging.sources.tum import tum_pose_line

__all__ = [
    "EvalResult",
    "Trajectory",
    "associate",
    "evaluate_trajectories",
    "map_evaluation",
    "plot_evaluation",
    "read_tum_trajectory",
    "umeyama_alignment",
    "write_tum_trajectory",
]


@dataclass(frozen=True)
class Trajectory:
    """Timestamped poses of the camera optical frame in the world.

    Attributes
    ----------
    stamps_s : numpy.ndarray
        float64 (n,) strictly increasing times, seconds.
    positions_m : numpy.ndarray
        float64 (n, 3) positions, metres.
    quat_xyzw : numpy.ndarray
        float64 (n, 4) unit orientations, scalar last.
    """

    stamps_s: np.ndarray
    positions_m: np.ndarray
    quat_xyzw: np.ndarray

    def __post_init__(self) -> None:
        t = check_array(self.stamps_s, "stamps_s", shape=(None,), finite=True)
        n = len(t)
        p = check_array(self.positions_m, "positions_m", shape=(n, 3), finite=True)
        q = check_array(self.quat_xyzw, "quat_xyzw", shape=(n, 4), finite=True)
        norms = np.linalg.norm(q, axis=1)
        if n and (np.abs(norms - 1) > 1e-3).any():
            i = int(np.argmax(np.abs(norms - 1)))
            raise InputError(f"quat_xyzw: row {i} is not a unit quaternion (norm {norms[i]:.6f})")
        if n > 1 and (np.diff(t) <= 0).any():
            i = int(np.argmax(np.diff(t) <= 0))
            raise InputError(
                f"stamps_s: expected strictly increasing times, got {t[i]!r} then {t[i + 1]!r}"
            )
        object.__setattr__(self, "stamps_s", t)
        object.__setattr__(self, "positions_m", p)
        object.__setattr__(self, "quat_xyzw", q / np.where(norms > 0, norms, 1)[:, None])

    def __len__(self) -> int:
        return len(self.stamps_s)

    def rotations(self) -> Rotation:
        """The orientations as a scipy ``Rotation`` stack."""
        return Rotation.from_quat(self.quat_xyzw)


def read_tum_trajectory(path: str | os.PathLike[str]) -> Trajectory:
    """Read a TUM trajectory file (``timestamp tx ty tz qx qy qz qw`` per line, ``#`` comments).

    Raises
    ------
    DataError
        If the file is missing or unreadable, a line does not hold 8 numbers, or the timestamps
        are not strictly increasing (the message names the file and the line).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8", errors="strict")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{p}: cannot read trajectory ({exc})") from None
    rows = []
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            raise DataError(f"{p}:{lineno}: expected 8 numbers, got {s[:60]!r}") from None
        if len(vals) != 8 or not np.all(np.isfinite(vals)):
            raise DataError(f"{p}:{lineno}: expected 8 finite numbers, got {len(vals)} values")
        rows.append(vals)
    if not rows:
        raise DataError(f"{p}: no poses in the file")
    a = np.array(rows)
    try:
        return Trajectory(a[:, 0], a[:, 1:4], a[:, 4:8])
    except InputError as exc:
        raise DataError(f"{p}: {exc}") from None


def write_tum_trajectory(path: str | os.PathLike[str], traj: Trajectory) -> None:
    """Write ``traj`` in TUM format with fixed precision (byte-identical for identical input)."""
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, pos, q in zip(traj.stamps_s, traj.positions_m, traj.quat_xyzw, strict=True):
        lines.append(tum_pose_line(t, pos, q))
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def associate(a_s: np.ndarray, b_s: np.ndarray, max_dt_s: float = 0.02) -> np.ndarray:
    """Pair each time of ``a_s`` with the nearest time of ``b_s`` (sorted), one-to-one.

    Returns
    -------
    numpy.ndarray
        int64 (k, 2) index pairs ``(i, j)`` with ``|a_s[i] - b_s[j]| <= max_dt_s``.
    """
    a = check_array(a_s, "a_s", shape=(None,), finite=True)
    b = check_array(b_s, "b_s", shape=(None,), finite=True)
    if len(a) == 0 or len(b) == 0:
        return np.zeros((0, 2), np.int64)
    j = np.clip(np.searchsorted(b, a), 1, len(b) - 1) if len(b) > 1 else np.zeros(len(a), int)
    if len(b) > 1:
        left_closer = np.abs(a - b[j - 1]) <= np.abs(a - b[j])
        j = np.where(left_closer, j - 1, j)
    ok = np.abs(a - b[j]) <= max_dt_s
    pairs = np.column_stack([np.flatnonzero(ok), j[ok]]).astype(np.int64)
    # one-to-one: keep the first use of each b index
    _, first = np.unique(pairs[:, 1], return_index=True)
    return pairs[np.sort(first)]


def umeyama_alignment(
    src: np.ndarray, dst: np.ndarray, with_scale: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """The similarity (R, t, s) minimising ``Σ |dst_i − (s R src_i + t)|²`` (Umeyama 1991).

    Parameters
    ----------
    src, dst : numpy.ndarray
        (n, 3) corresponding points, n ≥ 3.
    with_scale : bool
        Estimate the scale too (otherwise s = 1, a rigid SE(3) alignment).

    Returns
    -------
    R : numpy.ndarray
        (3, 3) rotation.
    t : numpy.ndarray
        (3,) translation.
    s : float
        Scale.
    """
    x = check_array(src, "src", shape=(None, 3), finite=True)
    y = check_array(dst, "dst", shape=(len(x), 3), finite=True)
    if len(x) < 3:
        raise InputError(f"src: expected at least 3 points for an alignment, got {len(x)}")
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    cov = yc.T @ xc / len(x)
    U, d, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    s = float(np.trace(np.diag(d) @ S) / xc.var(axis=0).sum()) if with_scale else 1.0
    t = my - s * R @ mx
    return R, t, s


@dataclass(frozen=True)
class EvalResult:
    """Trajectory error figures (see the module docstring for definitions)."""

    pairs: int
    ate_rmse_m: float
    ate_mean_m: float
    ate_max_m: float
    rotation_rmse_deg: float
    rpe_trans_rmse_m: float
    rpe_rot_rmse_deg: float
    rpe_delta_frames: int
    duration_s: float

    def to_dict(self) -> dict[str, float | int]:
        """Plain dictionary (for JSON)."""
        return asdict(self)


@dataclass(frozen=True)
class _Aligned:
    t_s: np.ndarray
    gt_p: np.ndarray
    est_p: np.ndarray  # aligned to gt (position alignment)
    raw_p: np.ndarray  # as estimated
    gt_R: Rotation
    raw_R: Rotation  # as estimated
    pos_err: np.ndarray
    rot_err_deg: np.ndarray


def _align(gt: Trajectory, est: Trajectory, max_dt_s: float) -> _Aligned:
    pairs = associate(est.stamps_s, gt.stamps_s, max_dt_s)
    if len(pairs) < 3:
        raise InputError(
            f"only {len(pairs)} estimated poses have a ground-truth pose within {max_dt_s} s; "
            "need at least 3 (do the two files share a clock?)"
        )
    e_i, g_i = pairs[:, 0], pairs[:, 1]
    est_p = est.positions_m[e_i]
    gt_p = gt.positions_m[g_i]
    R, t, _ = umeyama_alignment(est_p, gt_p)
    aligned_p = est_p @ R.T + t
    gt_R = gt.rotations()[g_i]
    raw_R = est.rotations()[e_i]
    M = np.einsum("nij,nkj->ik", gt_R.as_matrix(), raw_R.as_matrix())
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    est_R = Rotation.from_matrix(U @ D @ Vt) * raw_R
    rot_err = np.degrees((gt_R.inv() * est_R).magnitude())
    return _Aligned(
        t_s=est.stamps_s[e_i],
        gt_p=gt_p,
        est_p=aligned_p,
        raw_p=est_p,
        gt_R=gt_R,
        raw_R=raw_R,
        pos_err=np.linalg.norm(aligned_p - gt_p, axis=1),
        rot_err_deg=rot_err,
    )


def evaluate_trajectories(
    gt: Trajectory, est: Trajectory, *, max_dt_s: float = 0.02, rpe_delta: int = 1
) -> EvalResult:
    """ATE, rotation RMSE and RPE of ``est`` against ``gt`` (module docstring).

    Raises
    ------
    InputError
        If fewer than 3 poses associate, or ``rpe_delta`` < 1.
    """
    if int(rpe_delta) < 1:
        raise InputError(f"rpe_delta: expected an integer >= 1, got {rpe_delta!r}")
    a = _align(gt, est, max_dt_s)
    d = int(rpe_delta)
    if len(a.t_s) > d:
        # relative motions do not depend on the world frame: use the raw estimate
        g_rel_R = a.gt_R[:-d].inv() * a.gt_R[d:]
        e_rel_R = a.raw_R[:-d].inv() * a.raw_R[d:]
        g_rel_t = a.gt_R[:-d].inv().apply(a.gt_p[d:] - a.gt_p[:-d])
        e_rel_t = a.raw_R[:-d].inv().apply(a.raw_p[d:] - a.raw_p[:-d])
        err_R = g_rel_R.inv() * e_rel_R
        err_t = g_rel_R.inv().apply(e_rel_t - g_rel_t)
        rpe_t = float(np.sqrt(np.mean(np.sum(err_t**2, axis=1))))
        rpe_r = float(np.sqrt(np.mean(np.degrees(err_R.magnitude()) ** 2)))
    else:
        rpe_t = rpe_r = float("nan")
    return EvalResult(
        pairs=len(a.t_s),
        ate_rmse_m=float(np.sqrt(np.mean(a.pos_err**2))),
        ate_mean_m=float(a.pos_err.mean()),
        ate_max_m=float(a.pos_err.max()),
        rotation_rmse_deg=float(np.sqrt(np.mean(a.rot_err_deg**2))),
        rpe_trans_rmse_m=rpe_t,
        rpe_rot_rmse_deg=rpe_r,
        rpe_delta_frames=d,
        duration_s=float(a.t_s[-1] - a.t_s[0]),
    )


def plot_evaluation(
    gt: Trajectory, est: Trajectory, path: str | os.PathLike[str], *, max_dt_s: float = 0.02
) -> None:
    """Save a figure: aligned trajectories from above (like thesis Fig. V.1) and the position
    and rotation errors over time (Fig. V.4)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = _align(gt, est, max_dt_s)
    t = a.t_s - a.t_s[0]
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    ax = axes[0]
    ax.plot(a.gt_p[:, 0], a.gt_p[:, 1], "b-", label="ground truth")
    ax.plot(a.est_p[:, 0], a.est_p[:, 1], "r-", label="estimate (aligned)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend()
    ax.set_title("Trajectory, top view")
    ax = axes[1]
    ax.plot(t, a.pos_err * 100, "r-", label="position error (cm)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position error (cm)")
    ax2 = ax.twinx()
    ax2.plot(t, a.rot_err_deg, "g-", label="rotation error (deg)")
    ax2.set_ylabel("rotation error (deg)")
    ax.set_title("Error over time")
    fig.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def map_evaluation(
    map_doc: dict, scene_objects: list, R: np.ndarray, t: np.ndarray, margin_m: float = 0.03
) -> dict[str, Any]:
    """Compare a map's ellipsoids with the true objects of a synthetic scene.

    Each ellipsoid (moved from the run's world into the truth's by ``x ↦ R x + t``) is assigned
    to the true object whose geometry, grown by ``margin_m``, contains its centroid
    (:meth:`cans.imaging.sources.synthetic.SceneObject.contains`); ellipsoids on no object (table,
    walls, floor) stay unassigned.

    Returns
    -------
    dict
        ``objects_mapped``; ``features_per_object`` (assigned ellipsoids / objects mapped);
        ``centroid_error_m``: median over mapped objects of the distance from the object's
        centre to the n_obs-weighted mean centroid of its ellipsoids; ``unassigned``.
    """
    ell = [f for f in map_doc["features"] if f["kind"] == "ellipsoid"]
    if not ell or not scene_objects:
        return {"objects_mapped": 0, "features_per_object": 0.0, "centroid_error_m": None,
                "unassigned": len(ell)}  # fmt: skip
    c = np.array([f["centroid"] for f in ell]) @ R.T + t
    w = np.array([f["n_obs"] for f in ell], dtype=float)
    owner = np.full(len(ell), -1)
    for k, o in enumerate(scene_objects):
        inside = o.contains(c, margin_m) & (owner < 0)
        owner[inside] = k
    errs = []
    for k in np.unique(owner[owner >= 0]):
        sel = owner == k
        mean = (w[sel, None] * c[sel]).sum(axis=0) / w[sel].sum()
        errs.append(float(np.linalg.norm(mean - scene_objects[k].centre_m)))
    mapped = len(errs)
    return {
        "objects_mapped": int(mapped),
        "features_per_object": round(float((owner >= 0).sum() / max(mapped, 1)), 3),
        "centroid_error_m": round(float(np.median(errs)), 4) if errs else None,
        "unassigned": int((owner < 0).sum()),
    }
