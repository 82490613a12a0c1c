"""Loop closure from keyframes: place recognition against older keyframes, then the pose graph.

Issue 14, items 3 and 4, as a library the ``loop`` agent (or an offline pass over a run) drives
frame by frame (:meth:`LoopCloser.add_frame`):

1. **Keyframes.** A frame becomes a keyframe when the online pose moved ``keyframe_m`` or
   turned ``keyframe_deg`` since the last one. It enters the
   :class:`~cans.slam.posegraph.KeyframePoseGraph` with an edge from the previous keyframe: the
   online relative pose, with a covariance that grows with the motion (``odometry_sigma_*``).
2. **Submap of a revisit.** Keyframes at least ``min_age_keyframes`` older than the current
   one whose optimised pose lies within ``revisit_m`` and ``revisit_deg`` (viewing direction)
   of the current estimate, with ``anchor_neighbours`` keyframes either side: a revisit of a
   viewpoint, where an object's visible side, and so the bias of its observed centroid toward
   the camera, is the same as then (across different viewpoints that bias is several cm and
   the placements were off by up to 26 cm / 10° on the synthetic loop). Their ellipsoids
   (camera frame) are moved into the world with the keyframes' optimised poses; duplicates are
   merged greedily (within ``merge_m``, compatible axes and colour), each kept feature
   remembering its keyframe.
3. **Place recognition** (:func:`~cans.slam.place.recognise_place`) of the current keyframe's
   ellipsoids in that submap gives ``T_world_camera`` in the graph's world. A closure is
   accepted only with at least ``min_loop_inliers`` inliers and a correction (its distance from
   the current graph estimate) under ``max_correction_m`` / ``max_correction_deg``.
4. **Loop edge** between the keyframe that contributed most inliers and the current one
   (robust kernel in the graph), and an iSAM2 update.

:meth:`LoopCloser.corrected_pose` moves any frame's online pose by its keyframe's correction
(``T_opt(k) · T_online(k)⁻¹``, the newest keyframe at or before the frame). Deterministic. No
ground truth.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cans.config.errors import InputError
from cans.config.validation import check_array
from cans.slam.place import PlaceIndex, PlaceParams, _compatible, recognise_place
from cans.slam.posegraph import KeyframePoseGraph

__all__ = ["LoopCloser", "LoopClosure", "LoopParams"]


@dataclass(frozen=True)
class LoopParams:
    """Settings of :class:`LoopCloser` (lengths in metres, angles in degrees)."""

    keyframe_m: float = 0.15
    keyframe_deg: float = 10.0
    min_age_keyframes: int = 15
    revisit_m: float = 0.4
    revisit_deg: float = 25.0
    anchor_neighbours: int = 2
    min_loop_inliers: int = 5
    max_correction_m: float = 0.5
    max_correction_deg: float = 20.0
    merge_m: float = 0.12
    odometry_sigma_m: float = 0.003
    odometry_sigma_m_per_m: float = 0.03
    odometry_sigma_deg: float = 0.1
    odometry_sigma_deg_per_deg: float = 0.02
    loop_sigma_m: float = 0.03
    loop_sigma_deg: float = 2.0


@dataclass(frozen=True)
class LoopClosure:
    """An accepted closure: keyframe ``key`` placed next to older keyframe ``anchor``."""

    key: int
    anchor: int
    inliers: int
    rms_m: float
    correction_m: float
    correction_deg: float


@dataclass
class _Keyframe:
    key: int
    T_online: np.ndarray
    centroids: np.ndarray
    axes: np.ndarray
    colours: np.ndarray


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


@dataclass
class LoopCloser:
    """Keyframes, closures and the pose graph (module docstring).

    Parameters
    ----------
    params : LoopParams, optional
    place_params : PlaceParams, optional
    verify : callable, optional
        ``verify(anchor_key, key, T_anchor_key_guess) -> (T_anchor_key, covariance) or None``:
        a geometric check of a closure on the two keyframes' images (e.g.
        :meth:`~cans.slam.odometry.VisualOdometry.match_frames`), whose relative pose and
        ``[ω, v]`` covariance replace the place's; None refuses the closure. Without it the
        place's pose is the loop edge (``loop_sigma_*``).
    """

    params: LoopParams = field(default_factory=LoopParams)
    place_params: PlaceParams = field(default_factory=PlaceParams)
    verify: Callable[[int, int, np.ndarray], tuple[np.ndarray, np.ndarray] | None] | None = None

    def __post_init__(self) -> None:
        self.graph = KeyframePoseGraph()
        self.keyframes: list[_Keyframe] = []
        self.closures: list[LoopClosure] = []
        self.rejected = 0  # places found but refused by the correction gate
        self.unverified = 0  # places the image check refused
        self.queries = 0

    # -- input ----------------------------------------------------------------------------
    def add_frame(self, key: int, T_world_camera, centroids, axes, colours) -> LoopClosure | None:
        """Feed one frame: its online pose and its ellipsoids in the camera frame.

        Parameters
        ----------
        key : int
            Increasing frame index.
        T_world_camera : numpy.ndarray
            (4, 4) the pose published online.
        centroids, axes, colours : numpy.ndarray
            (n, 3) each, the frame's ellipsoids (camera frame, metres; CIE L u v).

        Returns
        -------
        LoopClosure or None
            The closure made at this frame, if it became a keyframe and closed a loop.
        """
        T = check_array(T_world_camera, "T_world_camera", shape=(4, 4), finite=True)
        c = check_array(centroids, "centroids", shape=(None, 3), finite=True)
        a = check_array(axes, "axes", shape=(len(c), 3), finite=True)
        k = check_array(colours, "colours", shape=(len(c), 3), finite=True)
        k_int = int(key)
        if self.keyframes and k_int <= self.keyframes[-1].key:
            raise InputError(f"key: expected a key after {self.keyframes[-1].key}, got {key!r}")
        if not self._is_keyframe(T):
            return None
        p = self.params
        kf = _Keyframe(k_int, T.copy(), c, a, k)
        if not self.keyframes:
            self.graph.add_keyframe(k_int, T)
        else:
            prev = self.keyframes[-1]
            rel = np.linalg.inv(prev.T_online) @ T
            d = float(np.linalg.norm(rel[:3, 3]))
            ang = _angle_deg(rel[:3, :3])
            s_t = p.odometry_sigma_m + p.odometry_sigma_m_per_m * d
            s_r = np.radians(p.odometry_sigma_deg + p.odometry_sigma_deg_per_deg * ang)
            cov = np.diag([s_r**2] * 3 + [s_t**2] * 3)
            # the edge continues from the previous keyframe's optimised pose
            self.graph.add_keyframe(k_int, self.graph_pose_guess(prev.key) @ rel, rel, cov)
        self.keyframes.append(kf)
        closure = self._try_closure(kf)
        self.graph.update(iterations=3 if closure else 1)
        return closure

    def graph_pose_guess(self, key: int) -> np.ndarray:
        """(4, 4) the graph's current estimate of a keyframe (its online pose before any
        update)."""
        try:
            return self.graph.pose(key)
        except IndexError:  # not given to iSAM2 yet
            return self.graph.online_pose(key)

    def _is_keyframe(self, T: np.ndarray) -> bool:
        if not self.keyframes:
            return True
        rel = np.linalg.inv(self.keyframes[-1].T_online) @ T
        return (
            np.linalg.norm(rel[:3, 3]) >= self.params.keyframe_m
            or _angle_deg(rel[:3, :3]) >= self.params.keyframe_deg
        )

    # -- closure --------------------------------------------------------------------------
    def _candidates(self, upto: int, guess: np.ndarray) -> list[int]:
        """Indices of the keyframes before ``upto`` that the current view revisits, with their
        neighbours."""
        p = self.params
        near = set()
        for i in range(upto):
            T = self.graph_pose_guess(self.keyframes[i].key)
            if np.linalg.norm(T[:3, 3] - guess[:3, 3]) > p.revisit_m:
                continue
            cosang = float(np.clip(T[:3, 2] @ guess[:3, 2], -1.0, 1.0))  # optical axes
            if np.degrees(np.arccos(cosang)) > p.revisit_deg:
                continue
            lo, hi = max(0, i - p.anchor_neighbours), min(upto, i + p.anchor_neighbours + 1)
            near.update(range(lo, hi))
        return sorted(near)

    def _submap(self, which: list[int]):
        """World features of the keyframes ``which`` (indices), duplicates merged."""
        pp = self.place_params
        C, A, K, owner = [], [], [], []
        for kf in (self.keyframes[i] for i in which):
            if not len(kf.centroids):
                continue
            T = self.graph_pose_guess(kf.key)
            Xw = kf.centroids @ T[:3, :3].T + T[:3, 3]
            for i in range(len(Xw)):
                if C:
                    d = np.linalg.norm(np.asarray(C) - Xw[i], axis=1)
                    near = np.flatnonzero(d < self.params.merge_m)
                    if len(near) and np.any(
                        _compatible(pp, kf.axes[i], kf.colours[i], np.asarray(A)[near],
                                    np.asarray(K)[near])
                    ):  # fmt: skip
                        continue
                C.append(Xw[i])
                A.append(kf.axes[i])
                K.append(kf.colours[i])
                owner.append(kf.key)
        return (
            np.asarray(C).reshape(-1, 3),
            np.asarray(A).reshape(-1, 3),
            np.asarray(K).reshape(-1, 3),
            np.asarray(owner, np.int64),
        )

    def _try_closure(self, kf: _Keyframe) -> LoopClosure | None:
        p = self.params
        upto = len(self.keyframes) - 1 - p.min_age_keyframes
        if upto <= 0 or len(kf.centroids) < 3:
            return None
        guess = self.graph_pose_guess(kf.key)
        which = self._candidates(upto, guess)
        if not which:
            return None
        C, A, K, owner = self._submap(which)
        if len(C) < 3:
            return None
        self.queries += 1
        match = recognise_place(PlaceIndex(C, A, K, self.place_params), kf.centroids, kf.axes,
                                kf.colours, self.place_params)  # fmt: skip
        if match is None or match.inliers < p.min_loop_inliers:
            return None
        dT = np.linalg.inv(guess) @ match.T_map_query
        corr_m = float(np.linalg.norm(dT[:3, 3]))
        corr_deg = _angle_deg(dT[:3, :3])
        if corr_m > p.max_correction_m or corr_deg > p.max_correction_deg:
            self.rejected += 1
            return None
        owners = owner[match.pairs[:, 1]]
        vals, counts = np.unique(owners, return_counts=True)
        anchor = int(vals[np.argmax(counts)])
        T_a_k = np.linalg.inv(self.graph_pose_guess(anchor)) @ match.T_map_query
        cov = np.diag([np.radians(p.loop_sigma_deg) ** 2] * 3 + [p.loop_sigma_m**2] * 3)
        if self.verify is not None:
            checked = self.verify(anchor, kf.key, T_a_k)
            if checked is None:
                self.unverified += 1
                return None
            T_v, cov = checked
            d = np.linalg.inv(T_a_k) @ T_v  # the image check must agree with the place
            if (
                np.linalg.norm(d[:3, 3]) > p.max_correction_m
                or _angle_deg(d[:3, :3]) > p.max_correction_deg
            ):
                self.unverified += 1
                return None
            T_a_k = T_v
            dT = np.linalg.inv(guess) @ self.graph_pose_guess(anchor) @ T_a_k
            corr_m = float(np.linalg.norm(dT[:3, 3]))
            corr_deg = _angle_deg(dT[:3, :3])
        self.graph.add_loop(anchor, kf.key, T_a_k, cov)
        closure = LoopClosure(kf.key, anchor, match.inliers, match.rms_m, corr_m, corr_deg)
        self.closures.append(closure)
        return closure

    # -- output ---------------------------------------------------------------------------
    def correction(self) -> np.ndarray:
        """(4, 4) ``C = T_corrected · T_online⁻¹`` of the newest keyframe (identity before the
        first): what moves the frames after it, :meth:`corrected_pose`'s map."""
        if not self.keyframes:
            return np.eye(4)
        kf = self.keyframes[-1]
        return self.graph_pose_guess(kf.key) @ np.linalg.inv(kf.T_online)

    def corrected_pose(self, key: int, T_online: np.ndarray) -> np.ndarray:
        """(4, 4) a frame's online pose moved by the correction of the newest keyframe at or
        before it (the pose itself before the first keyframe)."""
        T = check_array(T_online, "T_online", shape=(4, 4), finite=True)
        keys = [kf.key for kf in self.keyframes]
        i = int(np.searchsorted(keys, int(key), side="right")) - 1
        if i < 0:
            return T.copy()
        kf = self.keyframes[i]
        return self.graph_pose_guess(kf.key) @ np.linalg.inv(kf.T_online) @ T
