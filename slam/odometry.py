"""Visual odometry between RGB-D frames: KLT-tracked corners against a local map of 3-D landmarks.

Method
------
The tracker follows the sparse *frame-to-model* scheme of RGB-D SLAM front ends such as
ORB-SLAM2's tracking of a local map (Mur-Artal & Tardós 2017, "ORB-SLAM2: an Open-Source SLAM
System for Monocular, Stereo and RGB-D Cameras", IEEE T-RO 33(5)), with the feature machinery of
the KLT tracker instead of descriptor matching (about half the cost; ``docs/odometry.md`` has the
measurements, including a sequence where descriptor matching against a keyframe does better):

1. *Landmarks.* Shi–Tomasi corners (Shi & Tomasi 1994, "Good Features to Track", CVPR; OpenCV
   ``goodFeaturesToTrack``) with valid depth away from depth discontinuities are back-projected
   and kept as 3-D landmarks in the odometry's world (the first frame). Each landmark's position
   is the inverse-variance weighted mean of its depth measurements transformed by the estimated
   poses (axial Kinect noise σ_z ∝ z², Nguyen, Izadi & Lovell 2012), so depth noise averages out
   as the landmark is seen again. New corners are detected only when the number of tracked
   landmarks falls below ``redetect_fraction`` of ``n_features``; such a frame is a keyframe.
2. *Tracking.* The landmarks' image positions are followed from the previous frame by pyramidal
   Lucas–Kanade optical flow (Bouguet 2000, "Pyramidal Implementation of the Lucas Kanade
   Feature Tracker"; OpenCV ``calcOpticalFlowPyrLK``), started from their projection with the
   constant-velocity predicted pose, which keeps fast rotations (3–4° per frame in TUM fr1_rpy)
   within the flow's reach.
3. *Pose.* A Perspective-n-Point problem between the landmarks and their tracked pixels is solved
   with RANSAC (EPnP hypotheses, Lepetit et al. 2009; OpenCV draws the samples from its
   process-wide generator, which is seeded before each call so that the same input gives the same
   output) and refined by iteratively reweighted
   Gauss–Newton on a joint cost of reprojection error (pixels / ``pixel_sigma_px``) and depth
   error (the current frame's measured depth at the tracked pixel / σ_z), with Huber weights
   (Huber 1964). The depth term makes the translation observable independently of the rotation,
   which plain reprojection confuses when the camera turns quickly (δt ≈ z δθ). A weak motion
   prior, the deviation of the pose from the constant-velocity prediction (as in Kerl, Sturm &
   Cremers 2013, "Robust Odometry Estimation for RGB-D Cameras", ICRA), joins the cost.
4. *Sanity.* A solution with too few inliers, a non-finite pose or an implausibly large motion
   between two frames is rejected: the step reports ``ok=False`` and the map is rebuilt from the
   current frame, whose pose is taken to be the previous one, so tracking recovers on the next
   frame while the caller bridges the gap with its own motion model.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from cans.config.errors import InputError
from cans.imaging.frames import Intrinsics, check_depth_image, check_rgb_image
from cans.slam._odometry_kernels import depth_at, refine_pose

__all__ = [
    "MAX_FRAME_GAP",
    "OdometryResult",
    "VisualOdometry",
    "frame_gap",
    "relative_pose_covariance",
]

#: Huber threshold on a point's normalised residual norm (1.345 σ of a 1-D residual, widened
#: for the 2–3 residuals of a point).
_HUBER = 2.0

#: The descriptor fallback's RANSAC and inlier thresholds, pixels (chosen on
#: tum_fr3_cabinet_keyframes, docs/odometry.md; independent of ``ransac_reprojection_px``).
_FALLBACK_RANSAC_PX = 4.0
_FALLBACK_INLIER_PX = 2.0


@dataclass(frozen=True)
class OdometryResult:
    """The outcome of one odometry step.

    Attributes
    ----------
    ok : bool
        Whether a pose was found.
    T_ref_curr : numpy.ndarray
        (4, 4) pose of the current camera in the reference frame: the last keyframe (the frame
        whose landmarks were most recently added; identity if not ok).
    T_prev_curr : numpy.ndarray
        (4, 4) motion since the previous frame: the current camera's pose in the previous
        camera's frame (maps current-camera to previous-camera points; identity if not ok).
    inliers : int
        Landmarks consistent with the accepted pose.
    matches : int
        Landmarks tracked into the current frame (candidates for the pose).
    reference : str
        ``"keyframe"`` (tracked against the landmark map) or ``"none"`` (not tracked: first frame
        without usable depth, or a failure).
    landmarks : int
        Landmarks in the map after this step.
    information : numpy.ndarray or None
        (6, 6) Gauss–Newton information of the final refinement's point residuals (no motion
        prior), left perturbation ``(ω, v)`` of the world-to-camera pose, residuals in units
        of ``pixel_sigma_px`` and σ_z; None when not ok. :func:`relative_pose_covariance`
        turns it into the covariance of ``T_prev_curr``.
    """

    ok: bool
    T_ref_curr: np.ndarray
    T_prev_curr: np.ndarray
    inliers: int
    matches: int
    reference: str
    landmarks: int = 0
    information: np.ndarray | None = None


#: Largest ``frames`` a step accepts (frame periods since the previous frame).
MAX_FRAME_GAP = 10000


def frame_gap(prev_index: int | None, index: int) -> int:
    """The ``frames`` argument of :meth:`VisualOdometry.step` for a frame of recording index
    ``index`` after one of ``prev_index``: their difference, 1 for the first frame or an index
    not after the previous one, at most :data:`MAX_FRAME_GAP`."""
    if prev_index is None or index <= prev_index:
        return 1
    return min(int(index - prev_index), MAX_FRAME_GAP)


def relative_pose_covariance(
    T_prev_curr: np.ndarray, information: np.ndarray, *, floor: float = 1e-12
) -> np.ndarray:
    """(6, 6) covariance of an odometry increment from its Gauss–Newton information.

    Parameters
    ----------
    T_prev_curr : numpy.ndarray
        (4, 4) the increment (current camera in the previous camera's frame).
    information : numpy.ndarray
        (6, 6) :attr:`OdometryResult.information`: left perturbation ``(ω, v)`` of the current
        world-to-camera pose ``T_cw ← Exp(δ) T_cw``.
    floor : float
        Added to the diagonal of the information before inverting it.

    Returns
    -------
    numpy.ndarray
        (6, 6) covariance of ``[t, φ]``: the translation ``T_prev_curr[:3, 3]`` (metres,
        previous camera frame) and the left rotation error ``φ`` with ``R = exp(φ) R̂``
        (radians). With ``T_cw`` perturbed by ``δ``, ``T_prev_curr`` moves to
        ``T_prev_curr · Exp(−δ)``: to first order ``t → t − R δv`` and ``R → exp(−R δω) R``,
        so both blocks are rotated by ``R = T_prev_curr[:3, :3]``. The previous pose is taken
        as exact (the landmarks it placed are).
    """
    A = np.asarray(information, dtype=np.float64) + floor * np.eye(6)
    S = np.linalg.inv(0.5 * (A + A.T))  # (ω, v) order
    R = np.asarray(T_prev_curr, dtype=np.float64)[:3, :3]
    J = np.zeros((6, 6))
    J[:3, 3:] = R  # t from v
    J[3:, :3] = R  # φ from ω
    C = J @ S @ J.T
    return 0.5 * (C + C.T)


def _check_frames(frames: Any) -> int:
    if (
        isinstance(frames, bool)
        or not isinstance(frames, (int, np.integer))
        or not (1 <= frames <= MAX_FRAME_GAP)
    ):
        raise InputError(
            f"frames: expected an integer 1..{MAX_FRAME_GAP} (frame periods), got {frames!r}"
        )
    return int(frames)


def _repeat_motion(T: np.ndarray, k: float) -> np.ndarray:
    """(4, 4) the rigid motion ``T`` applied ``k`` times (k may be fractional): the rotation
    vector and the translation scaled by ``k`` (a first-order screw; ``T`` itself for k = 1)."""
    if k == 1:
        return T
    out = np.eye(4)
    out[:3, :3] = cv2.Rodrigues(cv2.Rodrigues(np.ascontiguousarray(T[:3, :3]))[0] * k)[0]
    out[:3, 3] = T[:3, 3] * k
    return out


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def _exp_se3(xi: np.ndarray) -> np.ndarray:
    """SE(3) exponential of (ω, v) with the rotation by Rodrigues' formula (first-order V)."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(xi[:3].reshape(3, 1))[0]
    T[:3, 3] = xi[3:]
    return T


def _angle_rad(R: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


class VisualOdometry:
    """Sparse RGB-D visual odometry: KLT tracks against a local 3-D landmark map (module doc).

    Parameters
    ----------
    intrinsics : Intrinsics
        Of the (undistorted, registered) frames.
    n_features : int
        Landmarks kept in the map (corners detected up to this many).
    min_inliers : int
        A pose with fewer inliers is rejected (``ok=False``).
    redetect_fraction : float
        Detect new corners when fewer than this fraction of ``n_features`` landmarks are tracked.
    min_corner_distance_px : float
        Minimum distance between corners, pixels.
    ransac_reprojection_px : float
        RANSAC and final inlier threshold on the reprojection error, pixels. 3 rather than 2:
        KLT tracks whose window spans a change of depth lag the true motion (1.7 % of their
        flow at the median, up to several pixels), a 2 px gate drops them and the landmarks
        placed in their stead carry the pose's error, so the map turns over faster and the
        per-frame motion shrinks (0.6 % on the synthetic loop; ``docs/odometry.md``, "Motion
        bias").
    pixel_sigma_px : float
        Standard deviation of a tracked corner's position, pixels (weights the reprojection term).
    depth_weight : float
        Weight of the depth term relative to the reprojection term (0 = reprojection only).
    depth_sigma_scale : float
        Scale of the axial depth noise model σ_z = scale · (0.0012 + 0.0019 (z − 0.4)²) m.
    depth_edge_m : float
        A corner whose 5×5 neighbourhood spans more than this depth range (metres, per metre of
        depth) lies on a depth edge and gets no landmark.
    fuse_landmarks : bool
        Refine landmark positions with every inlier depth measurement (else keep the first).
    max_rotation_deg, max_translation_m : float
        A motion larger than this between consecutive frames is rejected as a failure.
    klt_window_px, klt_levels : int
        Lucas–Kanade window size and pyramid levels.
    ransac_iterations : int
        RANSAC hypotheses per frame.
    corner_quality : float
        Shi–Tomasi quality level: corners weaker than this fraction of the strongest are dropped.
    prediction_inlier_fraction : float
        The pose refined from the constant-velocity prediction is kept when at least this
        fraction of the tracked landmarks are inliers; otherwise PnP RANSAC starts afresh
        (1 = always RANSAC).
    max_depth_m : float
        Depth beyond this is not used (neither for landmarks nor in the depth term), metres.
    motion_prior_m, motion_prior_deg : float
        Standard deviations of a frame's deviation from the constant-velocity prediction
        (translation in metres, rotation in degrees) in the refinement's motion prior (Kerl,
        Sturm & Cremers 2013, "Robust Odometry Estimation for RGB-D Cameras", ICRA); 0 = no
        prior on that part. The default 1 mm is σ_a dt² for a camera whose velocity departs
        from its recent mean by about 0.9 m/s² at 30 Hz; it steadies the translation when the
        scene is far and reprojection alone confuses a small turn with a sideways shift.
    motion_prior_frames : int
        The prior's mean translation is the mean world-frame displacement of this many recent
        frames (1 = the last frame's: constant velocity; more frames keep one bad frame's error
        from being carried into the next).
    descriptor_fallback : bool
        When KLT tracking loses the frame (too few tracks or inliers, e.g. keyframe-only
        sources with 10–20 cm and 5–17° between frames), match ORB descriptors between the
        previous and the current frame and solve PnP RANSAC on the previous frame's depth
        before giving up (``reference == "descriptor"``); the landmark map then restarts from
        the current frame at the pose found.
    motion_prior_damping : float
        Scales that mean translation: 1 = as measured, 0 = no translation (a camera turned about its own centre, as in
        TUM fr1_rpy; wrong for a camera that travels, see ``docs/odometry.md``).
    """

    def __init__(
        self,
        intrinsics: Intrinsics,
        *,
        n_features: int = 400,
        min_inliers: int = 15,
        redetect_fraction: float = 0.7,
        min_corner_distance_px: float = 12.0,
        ransac_reprojection_px: float = 3.0,
        pixel_sigma_px: float = 1.0,
        depth_weight: float = 1.0,
        depth_sigma_scale: float = 1.0,
        depth_edge_m: float = 0.05,
        fuse_landmarks: bool = True,
        max_rotation_deg: float = 30.0,
        max_translation_m: float = 0.3,
        klt_window_px: int = 21,
        klt_levels: int = 3,
        ransac_iterations: int = 100,
        corner_quality: float = 0.001,
        prediction_inlier_fraction: float = 1.0,
        max_depth_m: float = 6.0,
        motion_prior_m: float = 0.0007,
        motion_prior_deg: float = 0.0,
        motion_prior_damping: float = 1.0,
        motion_prior_frames: int = 8,
        descriptor_fallback: bool = True,
    ) -> None:
        if not isinstance(intrinsics, Intrinsics):
            raise InputError(f"intrinsics: expected Intrinsics, got {type(intrinsics).__name__}")
        if not 20 <= int(n_features) <= 5000:
            raise InputError(f"n_features: expected 20..5000, got {n_features!r}")
        if not 6 <= int(min_inliers) <= int(n_features):
            raise InputError(f"min_inliers: expected 6..n_features, got {min_inliers!r}")
        for name, val in (
            ("redetect_fraction", redetect_fraction),
            ("min_corner_distance_px", min_corner_distance_px),
            ("ransac_reprojection_px", ransac_reprojection_px),
            ("pixel_sigma_px", pixel_sigma_px),
            ("depth_sigma_scale", depth_sigma_scale),
            ("depth_edge_m", depth_edge_m),
            ("max_rotation_deg", max_rotation_deg),
            ("max_translation_m", max_translation_m),
            ("max_depth_m", max_depth_m),
        ):
            if not np.isfinite(val) or val <= 0:
                raise InputError(f"{name}: expected a positive finite number, got {val!r}")
        if not np.isfinite(depth_weight) or depth_weight < 0:
            raise InputError(f"depth_weight: expected a finite number >= 0, got {depth_weight!r}")
        if int(klt_window_px) < 5 or not 0 <= int(klt_levels) <= 6 or int(ransac_iterations) < 10:
            raise InputError(
                "klt_window_px >= 5, klt_levels 0..6 and ransac_iterations >= 10 expected, got "
                f"{klt_window_px!r}, {klt_levels!r}, {ransac_iterations!r}"
            )
        self.intrinsics = intrinsics
        self.K = intrinsics.K
        self.n_features = int(n_features)
        self.min_inliers = int(min_inliers)
        self.redetect_fraction = float(redetect_fraction)
        self.min_corner_distance = float(min_corner_distance_px)
        self.reproj = float(ransac_reprojection_px)
        self.pixel_sigma = float(pixel_sigma_px)
        self.depth_weight = float(depth_weight)
        self.depth_sigma_scale = float(depth_sigma_scale)
        self.depth_edge = float(depth_edge_m)
        self.fuse = bool(fuse_landmarks)
        self.max_rotation = np.radians(float(max_rotation_deg))
        self.max_translation = float(max_translation_m)
        self.klt_window = (int(klt_window_px), int(klt_window_px))
        self.klt_levels = int(klt_levels)
        self.ransac_iterations = int(ransac_iterations)
        self.quality_level = float(corner_quality)
        self.prediction_inlier_fraction = float(prediction_inlier_fraction)
        self.max_depth = float(max_depth_m)
        for name, val in (
            ("motion_prior_m", motion_prior_m),
            ("motion_prior_deg", motion_prior_deg),
        ):
            if not np.isfinite(val) or val < 0:
                raise InputError(f"{name}: expected a finite number >= 0, got {val!r}")
        if isinstance(motion_prior_frames, bool) or not 1 <= int(motion_prior_frames) <= 100:
            raise InputError(
                f"motion_prior_frames: expected an integer 1..100, got {motion_prior_frames!r}"
            )
        self.motion_prior_frames = int(motion_prior_frames)
        self.motion_prior_damping = float(motion_prior_damping)
        if not 0 <= self.motion_prior_damping <= 1:
            raise InputError(
                f"motion_prior_damping: expected a number in [0, 1], got {motion_prior_damping!r}"
            )
        self._w_prior_t = 1.0 / float(motion_prior_m) if motion_prior_m > 0 else 0.0
        self._w_prior_r = 1.0 / np.radians(float(motion_prior_deg)) if motion_prior_deg > 0 else 0.0
        if not 0 <= self.prediction_inlier_fraction <= 1:
            raise InputError(
                f"prediction_inlier_fraction: expected 0..1, got {prediction_inlier_fraction!r}"
            )
        r = max(int(round(self.min_corner_distance / 2)), 1)
        disc = np.full((2 * r + 1, 2 * r + 1), 255, np.uint8)
        cv2.circle(disc, (r, r), r, 0, -1)
        dy, dx = np.nonzero(disc == 0)
        self._disc = (dy.astype(np.int32) - r, dx.astype(np.int32) - r)
        self.descriptor_fallback = bool(descriptor_fallback)
        # ORB on contrast-equalised images: the compressed, low-contrast keyframes of
        # tum_fr3_cabinet give a median of 60 ratio-test matches with OpenCV's defaults and
        # 100 with CLAHE and a FAST threshold of 7 (docs/odometry.md)
        self._orb = cv2.ORB_create(2000, fastThreshold=7) if self.descriptor_fallback else None
        self._clahe = cv2.createCLAHE(2.0, (8, 8))
        self.reset()

    # -- state ------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the map; the next frame starts a new odometry world at the identity."""
        self.T_world_curr = np.eye(4)
        self._T_world_kf = np.eye(4)
        self._velocity = np.eye(4)  # last T_prev_curr, for the constant-velocity prediction
        self._velocity_known = False  # no motion prior until a frame pair was tracked
        self._steps: list[np.ndarray] = []  # recent world-frame displacements, metres/period
        self._prior_scale = 1.0  # of the prior's weights for the frame being tracked
        self._pyr: np.ndarray | None = None  # previous grey image
        self._xyz = np.zeros((0, 3))  # landmark positions, odometry world, metres
        self._wsum = np.zeros(0)  # accumulated inverse variances of the position estimates
        self._uv = np.zeros((0, 2), np.float32)  # landmark pixels in the previous frame
        self._started = False
        self._info = np.zeros((6, 6))  # of the last refinement (see OdometryResult.information)
        self._prev_depth: np.ndarray | None = None  # previous frame's depth (fallback)
        self.ransac_frames = 0
        self.descriptor_frames = 0  # frames recovered by the descriptor fallback

    @property
    def landmarks_world(self) -> np.ndarray:
        """(m, 3) current landmark positions in the odometry world, metres (a copy)."""
        return self._xyz.copy()

    # -- helpers ----------------------------------------------------------------------------
    def _sigma_z(self, z: np.ndarray) -> np.ndarray:
        return self.depth_sigma_scale * (0.0012 + 0.0019 * (z - 0.4) ** 2)

    def _depth_at(self, depth: np.ndarray, uv: np.ndarray, check_edges: bool) -> np.ndarray:
        """Depth (m) at pixels ``uv`` (nearest), NaN where invalid or (optionally) on an edge."""
        return depth_at(
            depth,
            np.ascontiguousarray(uv, dtype=np.float64),
            self.max_depth,
            bool(check_edges),
            self.depth_edge,
        )

    def _backproject(self, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
        K = self.K
        x = (uv[:, 0] - K[0, 2]) / K[0, 0] * z
        y = (uv[:, 1] - K[1, 2]) / K[1, 1] * z
        return np.column_stack([x, y, z])

    def _project(self, T_cw: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        Xc = X @ T_cw[:3, :3].T + T_cw[:3, 3]
        K = self.K
        z = Xc[:, 2]
        zs = np.where(z > 1e-6, z, 1e-6)
        uv = np.column_stack([K[0, 0] * Xc[:, 0] / zs + K[0, 2], K[1, 1] * Xc[:, 1] / zs + K[1, 2]])
        return uv, z

    def _detect(self, grey: np.ndarray, depth: np.ndarray, T_world: np.ndarray, limit: int):
        """Add up to ``limit`` new landmarks from corners away from the tracked ones."""
        if limit <= 0:
            return
        # Shi-Tomasi on the half-resolution image (4x cheaper), refined on the full image
        small = cv2.pyrDown(grey)
        mask = np.full(small.shape, 255, np.uint8)
        if len(self._uv):
            # a filled disc of radius min_corner_distance / 2 around every tracked corner: the
            # pixels cv2.circle fills around an integer centre, stamped at every centre at once
            pts = np.rint(self._uv / 2).astype(np.int32)
            dy, dx = self._disc
            rr = (pts[:, 1:2] + dy[None, :]).ravel()
            cc = (pts[:, 0:1] + dx[None, :]).ravel()
            inside = (rr >= 0) & (rr < mask.shape[0]) & (cc >= 0) & (cc < mask.shape[1])
            mask[rr[inside], cc[inside]] = 0
        corners = cv2.goodFeaturesToTrack(
            small,
            maxCorners=int(limit),
            qualityLevel=self.quality_level,
            minDistance=self.min_corner_distance / 2,
            mask=mask,
            blockSize=3,
        )
        if corners is None:
            return
        corners = corners * 2.0  # pyrDown keeps the even pixels: full = 2 * half
        corners = cv2.cornerSubPix(
            grey,
            corners.astype(np.float32),
            (3, 3),
            (-1, -1),
            (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 10, 0.05),
        )
        uv = corners.reshape(-1, 2).astype(np.float64)
        z = self._depth_at(depth, uv, check_edges=True)
        keep = np.isfinite(z)
        if not keep.any():
            return
        uv, z = uv[keep], z[keep]
        Xc = self._backproject(uv, z)
        Xw = Xc @ T_world[:3, :3].T + T_world[:3, 3]
        self._xyz = np.vstack([self._xyz, Xw])
        self._wsum = np.concatenate([self._wsum, 1.0 / self._sigma_z(z) ** 2])
        self._uv = np.vstack([self._uv, uv.astype(np.float32)])

    def _refine(
        self,
        T_cw: np.ndarray,
        X: np.ndarray,
        uv: np.ndarray,
        zm: np.ndarray,
        T_world_pred: np.ndarray,
        iters: int = 10,
    ) -> np.ndarray:
        """Huber-weighted Gauss–Newton on reprojection (+ depth) residuals; returns T_cw."""
        K = self.K
        has_z = np.isfinite(zm) & (self.depth_weight > 0)
        zs = np.where(has_z, zm, 1.0)
        wz = np.where(has_z, np.sqrt(self.depth_weight) / self._sigma_z(zs), 0.0)
        info = np.zeros((6, 6))
        try:
            out = refine_pose(
                np.ascontiguousarray(T_cw, dtype=np.float64),
                np.ascontiguousarray(X, dtype=np.float64),
                np.ascontiguousarray(uv, dtype=np.float64),
                np.ascontiguousarray(np.where(has_z, zm, 0.0)),
                np.ascontiguousarray(wz),
                float(K[0, 0]),
                float(K[1, 1]),
                float(K[0, 2]),
                float(K[1, 2]),
                self.pixel_sigma,
                _HUBER,
                int(iters),
                np.ascontiguousarray(T_world_pred, dtype=np.float64),
                self._w_prior_r * self._prior_scale if self._velocity_known else 0.0,
                self._w_prior_t * self._prior_scale if self._velocity_known else 0.0,
                info,
            )
        except (np.linalg.LinAlgError, ZeroDivisionError):
            return T_cw
        self._info = info
        return out if np.all(np.isfinite(out)) else T_cw

    def _fail(self, grey_pyr, depth, grey, n_match: int, inl: int) -> OdometryResult:
        """Rebuild the map from this frame at the last pose; report failure."""
        self._xyz = np.zeros((0, 3))
        self._wsum = np.zeros(0)
        self._uv = np.zeros((0, 2), np.float32)
        self._velocity = np.eye(4)
        self._velocity_known = False
        self._steps = []
        self._detect(grey, depth, self.T_world_curr, self.n_features)
        self._pyr = grey_pyr
        self._prev_depth = depth
        self._T_world_kf = self.T_world_curr.copy()
        return OdometryResult(False, np.eye(4), np.eye(4), inl, n_match, "none", len(self._xyz))

    def _lost(self, grey_pyr, depth, grey, n_match: int, inl: int, g: int) -> OdometryResult:
        """KLT lost the frame: try the descriptor fallback, else :meth:`_fail`."""
        if self.descriptor_fallback and self._pyr is not None and self._prev_depth is not None:
            found = self._descriptor_pose(grey, depth, g)
            if found is not None:
                T_world, n_desc = found
                info = self._info.copy()
                T_prev_curr = _inv(self.T_world_curr) @ T_world
                self.T_world_curr = T_world
                self._fail(grey_pyr, depth, grey, n_match, inl)  # map from this frame
                # the constant-velocity guess for the next frame's tracks (no prior yet)
                self._velocity = _repeat_motion(T_prev_curr, 1.0 / g)
                self.descriptor_frames += 1
                return OdometryResult(
                    True, np.eye(4), T_prev_curr, n_desc, n_match, "descriptor",
                    len(self._xyz), info,
                )  # fmt: skip
        return self._fail(grey_pyr, depth, grey, n_match, inl)

    def _descriptor_pose(
        self, grey: np.ndarray, depth: np.ndarray, g: int
    ) -> tuple[np.ndarray, int] | None:
        """(4, 4) world pose of the current frame from ORB matches against the previous frame
        (its depth gives the 3-D points) and its inlier count, or None."""
        found = self._match(self._pyr, self._prev_depth, grey, depth)
        if found is None:
            return None
        T_prev_curr, n_inl = found
        T_world = self.T_world_curr @ T_prev_curr
        if (
            not np.all(np.isfinite(T_world))
            or _angle_rad(T_prev_curr[:3, :3]) > self.max_rotation * g
            or np.linalg.norm(T_prev_curr[:3, 3]) > self.max_translation * g
        ):
            return None
        return T_world, n_inl

    def match_frames(
        self, rgb_a: np.ndarray, depth_a: np.ndarray, rgb_b: np.ndarray, depth_b: np.ndarray
    ) -> tuple[np.ndarray, int, np.ndarray] | None:
        """Relative pose of two frames by ORB matching and PnP on ``a``'s depth (the descriptor
        fallback as a function of two frames, e.g. the geometric check of a loop closure).

        Parameters
        ----------
        rgb_a, rgb_b : numpy.ndarray
            uint8 (H, W, 3) colour images of the intrinsics' size.
        depth_a, depth_b : numpy.ndarray
            float32 (H, W) depth, metres (0 = invalid).

        Returns
        -------
        tuple or None
            ``(T_a_b, inliers, information)``: (4, 4) camera ``b`` in camera ``a``'s frame,
            the PnP inliers after refinement, and the (6, 6) Gauss–Newton information of the
            refinement (:attr:`OdometryResult.information`); None when no pose is found. The
            odometry's state is not changed.
        """
        shape = (self.intrinsics.height, self.intrinsics.width)
        ga = cv2.cvtColor(check_rgb_image(rgb_a, "rgb_a", shape), cv2.COLOR_RGB2GRAY)
        gb = cv2.cvtColor(check_rgb_image(rgb_b, "rgb_b", shape), cv2.COLOR_RGB2GRAY)
        da = check_depth_image(depth_a, "depth_a", shape)
        db = check_depth_image(depth_b, "depth_b", shape)
        if self._orb is None:
            self._orb = cv2.ORB_create(2000, fastThreshold=7)
        info0 = self._info
        try:
            found = self._match(ga, da, gb, db)
            info = self._info.copy()
        finally:
            self._info = info0
        return None if found is None else (found[0], found[1], info)

    def _match(self, grey0, depth0, grey1, depth1) -> tuple[np.ndarray, int] | None:
        """(T_0_1, inliers): frame 1 in frame 0's camera, from ORB + PnP on frame 0's depth."""
        kp0, d0 = self._orb.detectAndCompute(self._clahe.apply(grey0), None)
        kp1, d1 = self._orb.detectAndCompute(self._clahe.apply(grey1), None)
        if d0 is None or d1 is None or len(kp0) < self.min_inliers or len(kp1) < self.min_inliers:
            return None
        pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(d0, d1, k=2)
        good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < 0.8 * p[1].distance]
        if len(good) < self.min_inliers:
            return None
        uv0 = np.array([kp0[m.queryIdx].pt for m in good], np.float64)
        uv1 = np.array([kp1[m.trainIdx].pt for m in good], np.float64)
        z0 = self._depth_at(depth0, uv0, check_edges=True)
        has = np.isfinite(z0)
        if has.sum() < self.min_inliers:
            return None
        X = self._backproject(uv0[has], z0[has])  # frame 0's camera frame
        uv = uv1[has]
        cv2.setRNGSeed(12345)
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            X, uv, self.K, None, iterationsCount=4 * self.ransac_iterations,
            reprojectionError=_FALLBACK_RANSAC_PX, confidence=0.999, flags=cv2.SOLVEPNP_EPNP,
        )  # fmt: skip
        if not ok or inl is None or len(inl) < self.min_inliers:
            return None
        inl = inl.ravel()
        T_cw = np.eye(4)
        T_cw[:3, :3] = cv2.Rodrigues(rvec)[0]
        T_cw[:3, 3] = tvec.ravel()
        zm = self._depth_at(depth1, uv, check_edges=False)
        w_r, w_t, self._w_prior_r, self._w_prior_t = self._w_prior_r, self._w_prior_t, 0.0, 0.0
        try:  # no motion prior: the motion is what KLT could not follow
            T_cw = self._refine(T_cw, X[inl], uv[inl], zm[inl], np.eye(4))
            proj, zc = self._project(T_cw, X)
            err = np.linalg.norm(proj - uv, axis=1)
            inl = np.flatnonzero((err < _FALLBACK_INLIER_PX) & (zc > 0))
            if len(inl) < self.min_inliers:
                return None
            T_cw = self._refine(T_cw, X[inl], uv[inl], zm[inl], np.eye(4))
        finally:
            self._w_prior_r, self._w_prior_t = w_r, w_t
        T_0_1 = _inv(T_cw)
        if not np.all(np.isfinite(T_0_1)):
            return None
        return T_0_1, len(inl)

    # -- public -----------------------------------------------------------------------------
    def step(self, rgb: np.ndarray, depth_m: np.ndarray, frames: int = 1) -> OdometryResult:
        """Track one frame; return its motion relative to the previous frame.

        Parameters
        ----------
        rgb : numpy.ndarray
            uint8 (H, W, 3), the frame's colour image.
        depth_m : numpy.ndarray
            float32 (H, W) depth in metres registered to ``rgb``, 0 or NaN = invalid.
        frames : int
            Frame periods since the previous frame given (1: consecutive frames; more when a
            realtime consumer skipped frames). The constant-velocity prediction and the
            prior's mean translation span this many periods, and the largest accepted motion
            and the prior's standard deviations grow in proportion, so frames given at a
            fraction of the camera's rate are not pulled toward a one-period motion (the
            choice of σ ∝ frames over σ ∝ frames² is measured in ``docs/odometry.md``).

        Returns
        -------
        OdometryResult
            ``T_prev_curr`` and diagnostics; :attr:`T_world_curr` holds the pose of the current
            camera in the odometry world (the first frame's camera), kept at the last good pose
            when ``ok`` is False.

        Raises
        ------
        InputError
            If the images have the wrong dtype or shape for the intrinsics.
        """
        shape = (self.intrinsics.height, self.intrinsics.width)
        rgb = check_rgb_image(rgb, "rgb", shape)
        depth = check_depth_image(depth_m, "depth_m", shape)
        return self._track(rgb, depth, _check_frames(frames))

    def step_clean(self, rgb: np.ndarray, depth_m: np.ndarray, frames: int = 1) -> OdometryResult:
        """:meth:`step` for images that already meet its contract with clean depth.

        For a decoded ``RGBDFrameMsg``, whose schema checks exactly that: ``rgb`` uint8
        (H, W, 3) and ``depth_m`` float32 (H, W) C-contiguous with the intrinsics' size, every
        depth finite and >= 0 (0 = invalid). Only dtypes and shapes are checked here: the scan
        of every depth pixel for NaN and negative values that :meth:`step` makes is skipped.
        """
        shape = (self.intrinsics.height, self.intrinsics.width)
        if (
            not isinstance(rgb, np.ndarray)
            or not isinstance(depth_m, np.ndarray)
            or rgb.dtype != np.uint8
            or rgb.shape != (*shape, 3)
            or depth_m.dtype != np.float32
            or depth_m.shape != shape
            or not (rgb.flags.c_contiguous and depth_m.flags.c_contiguous)
        ):
            raise InputError(
                f"step_clean: expected uint8 {(*shape, 3)} and float32 {shape} C-contiguous "
                "images (use step for anything else)"
            )
        return self._track(rgb, depth_m, _check_frames(frames))

    def _track(self, rgb: np.ndarray, depth: np.ndarray, g: int = 1) -> OdometryResult:
        shape = (self.intrinsics.height, self.intrinsics.width)
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        pyr = grey
        if not self._started:
            res = self._fail(pyr, depth, grey, 0, 0)
            if len(self._xyz) < self.min_inliers:
                return res
            self._started = True
            n = len(self._xyz)
            return OdometryResult(True, np.eye(4), np.eye(4), n, 0, "keyframe", n)
        T_world_prev = self.T_world_curr
        m = len(self._xyz)
        if m < self.min_inliers or self._pyr is None:
            return self._lost(pyr, depth, grey, 0, 0, g)
        # constant-velocity prediction, landmarks projected as the flow's starting point
        T_world_pred = T_world_prev @ _repeat_motion(self._velocity, g)
        T_cw_pred = _inv(T_world_pred)
        # the prior: rotation by constant angular velocity, position moved by the (damped) mean
        # world-frame displacement of the last motion_prior_frames frames
        T_world_prior = T_world_pred.copy()
        if self._steps:
            mean_step = np.mean(self._steps[-self.motion_prior_frames :], axis=0)
            T_world_prior[:3, 3] = T_world_prev[:3, 3] + (self.motion_prior_damping * g) * mean_step
        uv_pred, z_pred = self._project(T_cw_pred, self._xyz)
        h, w = shape
        usable = (
            (z_pred > 0.05)
            & (uv_pred[:, 0] > -w)
            & (uv_pred[:, 0] < 2 * w)
            & (uv_pred[:, 1] > -h)
            & (uv_pred[:, 1] < 2 * h)
        )
        guess = np.where(usable[:, None], uv_pred, self._uv).astype(np.float32)
        nxt, status, _ = cv2.calcOpticalFlowPyrLK(
            self._pyr,
            pyr,
            self._uv.reshape(-1, 1, 2),
            guess.reshape(-1, 1, 2).copy(),
            winSize=self.klt_window,
            maxLevel=self.klt_levels,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03),
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        )
        nxt = nxt.reshape(-1, 2).astype(np.float64)
        tracked = status.ravel().astype(bool) & np.all(np.isfinite(nxt), axis=1)
        tracked &= (nxt[:, 0] >= 0) & (nxt[:, 0] <= w - 1) & (nxt[:, 1] >= 0) & (nxt[:, 1] <= h - 1)
        idx = np.flatnonzero(tracked)
        n_match = len(idx)
        if n_match < self.min_inliers:
            return self._lost(pyr, depth, grey, n_match, 0, g)
        X = self._xyz[idx]
        uv = nxt[idx]
        zm = self._depth_at(depth, uv, check_edges=False)
        # Robust refinement from the prediction; RANSAC only when that leaves too many outliers
        self._prior_scale = 1.0 / g  # the prior's weights (1 / σ) over g periods: σ grows as g
        T_cw = self._refine(T_cw_pred, X, uv, zm, T_world_prior)
        proj, zc = self._project(T_cw, X)
        err = np.linalg.norm(proj - uv, axis=1)
        n_good = int(np.count_nonzero((err < self.reproj) & (zc > 0)))
        if n_good < self.prediction_inlier_fraction * n_match:
            cv2.setRNGSeed(12345)  # OpenCV's RANSAC draws from a global generator: fix it
            ok, rvec, tvec, inl = cv2.solvePnPRansac(
                X,
                uv,
                self.K,
                None,
                iterationsCount=self.ransac_iterations,
                reprojectionError=self.reproj,
                confidence=0.999,
                flags=cv2.SOLVEPNP_EPNP,
            )
            if not ok or inl is None or len(inl) < self.min_inliers:
                n_inl = 0 if inl is None else len(inl)
                return self._lost(pyr, depth, grey, n_match, n_inl, g)
            inl = inl.ravel()
            T_cw = np.eye(4)
            T_cw[:3, :3] = cv2.Rodrigues(rvec)[0]
            T_cw[:3, 3] = tvec.ravel()
            T_cw = self._refine(T_cw, X[inl], uv[inl], zm[inl], T_world_prior)
            self.ransac_frames += 1
        proj, zc = self._project(T_cw, X)
        err = np.linalg.norm(proj - uv, axis=1)
        inl = np.flatnonzero((err < self.reproj) & (zc > 0))
        if len(inl) < self.min_inliers:
            return self._lost(pyr, depth, grey, n_match, len(inl), g)
        T_cw = self._refine(T_cw, X[inl], uv[inl], zm[inl], T_world_prior)
        T_world = _inv(T_cw)
        T_prev_curr = _inv(T_world_prev) @ T_world
        if (
            not np.all(np.isfinite(T_world))
            or _angle_rad(T_prev_curr[:3, :3]) > self.max_rotation * g
            or np.linalg.norm(T_prev_curr[:3, 3]) > self.max_translation * g
        ):
            return self._lost(pyr, depth, grey, n_match, len(inl), g)
        # keep the inlier landmarks, fuse their depth measurements
        keep = idx[inl]
        uv_in = uv[inl]
        self._xyz = self._xyz[keep]
        self._wsum = self._wsum[keep]
        self._uv = uv_in.astype(np.float32)
        if self.fuse:
            z = zm[inl]
            has = np.isfinite(z)
            if has.any():
                Xc = self._backproject(uv_in[has], z[has])
                Xw = Xc @ T_world[:3, :3].T + T_world[:3, 3]
                wn = 1.0 / self._sigma_z(z[has]) ** 2
                wo = self._wsum[has]
                self._xyz[has] = (self._xyz[has] * wo[:, None] + Xw * wn[:, None]) / (wo + wn)[
                    :, None
                ]
                self._wsum[has] = wo + wn
        if len(self._xyz) < self.redetect_fraction * self.n_features:
            self._detect(grey, depth, T_world, self.n_features - len(self._xyz))
            self._T_world_kf = T_world.copy()
        self._pyr = pyr
        self._prev_depth = depth
        self._velocity = _repeat_motion(T_prev_curr, 1.0 / g)  # per frame period
        self._velocity_known = True
        step = T_world[:3, 3] - T_world_prev[:3, 3]
        self._steps.append(step if g == 1 else step / g)
        del self._steps[: -self.motion_prior_frames]
        self.T_world_curr = T_world
        T_kf_curr = _inv(self._T_world_kf) @ T_world
        return OdometryResult(
            True, T_kf_curr, T_prev_curr, len(inl), n_match, "keyframe", len(self._xyz),
            self._info.copy(),
        )  # fmt: skip
