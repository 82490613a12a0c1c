"""Keyframe pose graph with loop edges, optimised incrementally by gtsam's iSAM2 (issue 14, item 4).

The back end of loop closure: one ``Pose3`` variable per keyframe (``T_world_camera``), a prior
on the first, a ``BetweenFactorPose3`` per consecutive pair from the front end's relative motion
(odometry or the inertial filter) with its covariance, and a ``BetweenFactorPose3`` per loop
closure (from place recognition, :mod:`cans.slam.place`) under a robust Huber or Cauchy kernel,
so that a false closure that slipped through the verification is down-weighted rather than
bending the whole trajectory. iSAM2 (Kaess et al. 2012, "iSAM2: Incremental smoothing and
mapping using the Bayes tree", IJRR 31(2)) relinearises only what a new factor touches.

Covariances follow gtsam's convention: the tangent of ``Pose3`` is ``[ω, v]`` (rotation first),
a right perturbation ``T · Exp(ξ)``. The odometry's Gauss–Newton information
(:attr:`~cans.slam.odometry.OdometryResult.information`) perturbs ``T_cw`` on the left by
``δ``, which moves ``T_prev_curr`` to ``T_prev_curr · Exp(−δ)`` (:mod:`cans.slam.odometry`):
its inverse is already a covariance in gtsam's local coordinates of the edge
(:func:`edge_covariance_from_information`).

The graph is a library object: the loop agent (DESIGN.md, "loop") feeds it keyframes and
closures at its own rate and publishes :meth:`KeyframePoseGraph.correction`; in lockstep it is
stepped in a fixed order, and gtsam's iSAM2 is deterministic for the same sequence of updates.
"""

from __future__ import annotations

import numpy as np

from cans.config.errors import InputError
from cans.config.validation import check_array

__all__ = ["KeyframePoseGraph", "edge_covariance_from_information"]


def edge_covariance_from_information(information: np.ndarray, floor: float = 1e-12) -> np.ndarray:
    """(6, 6) covariance of an odometry edge ``T_prev_curr`` in gtsam's ``[ω, v]`` local
    coordinates, from the (6, 6) Gauss–Newton information of the odometry's refinement."""
    A = check_array(information, "information", shape=(6, 6), finite=True)
    S = np.linalg.inv(0.5 * (A + A.T) + floor * np.eye(6))
    return 0.5 * (S + S.T)


def _pose3(T: np.ndarray):
    import gtsam

    return gtsam.Pose3(gtsam.Rot3(np.ascontiguousarray(T[:3, :3])), np.ascontiguousarray(T[:3, 3]))


def _gaussian(cov: np.ndarray, name: str):
    import gtsam

    C = check_array(cov, name, shape=(6, 6), finite=True)
    C = 0.5 * (C + C.T)
    if np.linalg.eigvalsh(C).min() <= 0:
        raise InputError(f"{name}: expected a positive definite (6, 6) covariance")
    return gtsam.noiseModel.Gaussian.Covariance(C)


class KeyframePoseGraph:
    """Keyframe poses, odometry and loop edges, iSAM2 (module docstring).

    Parameters
    ----------
    prior_sigmas : sequence of float
        (6,) standard deviations ``[ω (rad), v (m)]`` of the first keyframe's prior (it fixes
        the gauge; tiny by default).
    robust : {"cauchy", "huber", "none"}
        Kernel of the loop edges ("none": plain Gaussian, for comparison).
    robust_k : float
        The kernel's threshold, in units of the edge's whitened error. Measured on a
        simulated 40-keyframe loop with a 3 % scale and 0.3°/step yaw drift (0.47 m at worst,
        ``tests/slam/test_posegraph.py``): Cauchy k = 10 leaves 0.19–0.22 m after a true
        closure and 0.25–0.33 m after a false one (1.5 m, 60° off), Cauchy k = 2 ignores
        true closures too (0.37 m), Huber k = 1.3–3 follows false ones (0.4–1.7 m).
    """

    def __init__(
        self,
        prior_sigmas=(1e-6, 1e-6, 1e-6, 1e-5, 1e-5, 1e-5),
        *,
        robust: str = "cauchy",
        robust_k: float = 10.0,
    ) -> None:
        import gtsam

        self._g = gtsam
        sig = check_array(prior_sigmas, "prior_sigmas", shape=(6,), finite=True)
        if np.any(sig <= 0):
            raise InputError("prior_sigmas: expected six positive standard deviations")
        if robust not in ("huber", "cauchy", "none"):
            raise InputError(f"robust: expected 'cauchy', 'huber' or 'none', got {robust!r}")
        self._prior = gtsam.noiseModel.Diagonal.Sigmas(sig)
        self._robust = robust
        self._robust_k = float(robust_k)
        params = gtsam.ISAM2Params()
        self._isam = gtsam.ISAM2(params)
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._online: dict[int, np.ndarray] = {}
        self._last: int | None = None
        self.loops: list[tuple[int, int]] = []

    def __len__(self) -> int:
        return len(self._online)

    @property
    def keys(self) -> list[int]:
        """Keyframe keys in the order they were added."""
        return list(self._online)

    def add_keyframe(
        self,
        key: int,
        T_world_camera: np.ndarray,
        T_prev_curr: np.ndarray | None = None,
        covariance: np.ndarray | None = None,
    ) -> None:
        """Add a keyframe with its online pose (the initial guess) and its edge to the previous.

        Parameters
        ----------
        key : int
            A new, non-negative key (e.g. the frame index).
        T_world_camera : numpy.ndarray
            (4, 4) the pose published online (kept: :meth:`online_pose`).
        T_prev_curr : numpy.ndarray, optional
            (4, 4) the motion from the previous keyframe (default: from the online poses).
        covariance : numpy.ndarray, optional
            (6, 6) of ``T_prev_curr`` in ``[ω, v]`` local coordinates; required after the first.
        """
        k = int(key)
        if k < 0 or k in self._online:
            raise InputError(f"key: expected a new non-negative key, got {key!r}")
        T = check_array(T_world_camera, "T_world_camera", shape=(4, 4), finite=True)
        g = self._g
        if self._last is None:
            self._graph.add(g.PriorFactorPose3(k, _pose3(T), self._prior))
        else:
            if covariance is None:
                raise InputError("covariance: an edge to the previous keyframe needs one")
            rel = (
                np.linalg.inv(self._online[self._last]) @ T
                if T_prev_curr is None
                else check_array(T_prev_curr, "T_prev_curr", shape=(4, 4), finite=True)
            )
            noise = _gaussian(covariance, "covariance")
            self._graph.add(g.BetweenFactorPose3(self._last, k, _pose3(rel), noise))
        self._values.insert(k, _pose3(T))
        self._online[k] = T.copy()
        self._last = k

    def add_loop(self, key_a: int, key_b: int, T_a_b: np.ndarray, covariance: np.ndarray) -> None:
        """Add a loop edge: keyframe ``key_b``'s pose in keyframe ``key_a``'s frame (robust)."""
        a, b = int(key_a), int(key_b)
        if a not in self._online or b not in self._online or a == b:
            raise InputError(f"add_loop: unknown or equal keys {key_a!r}, {key_b!r}")
        T = check_array(T_a_b, "T_a_b", shape=(4, 4), finite=True)
        g = self._g
        noise = _gaussian(covariance, "covariance")
        if self._robust != "none":
            kern = (
                g.noiseModel.mEstimator.Huber.Create(self._robust_k)
                if self._robust == "huber"
                else g.noiseModel.mEstimator.Cauchy.Create(self._robust_k)
            )
            noise = g.noiseModel.Robust.Create(kern, noise)
        self._graph.add(g.BetweenFactorPose3(a, b, _pose3(T), noise))
        self.loops.append((a, b))

    def update(self, iterations: int = 1) -> None:
        """Give iSAM2 the factors and values added since the last call (plus ``iterations − 1``
        extra relinearising updates, useful right after a loop edge)."""
        self._isam.update(self._graph, self._values)
        for _ in range(int(iterations) - 1):
            self._isam.update()
        self._graph = self._g.NonlinearFactorGraph()
        self._values = self._g.Values()

    def pose(self, key: int) -> np.ndarray:
        """(4, 4) optimised ``T_world_camera`` of a keyframe (after :meth:`update`)."""
        return np.asarray(self._isam.calculateEstimatePose3(int(key)).matrix())

    def poses(self) -> dict[int, np.ndarray]:
        """Every keyframe's optimised pose."""
        est = self._isam.calculateEstimate()
        return {k: np.asarray(est.atPose3(k).matrix()) for k in self._online}

    def online_pose(self, key: int) -> np.ndarray:
        """(4, 4) the pose given when the keyframe was added."""
        return self._online[int(key)].copy()

    def correction(self, key: int | None = None) -> np.ndarray:
        """(4, 4) ``T_corrected · T_online⁻¹`` of a keyframe (the newest by default): the
        transform that moves the online world into the optimised one at that keyframe (what
        ``slam/correction`` carries)."""
        k = self._last if key is None else int(key)
        if k is None:
            return np.eye(4)
        return self.pose(k) @ np.linalg.inv(self._online[k])
