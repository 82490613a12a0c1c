"""UKF over position, velocity, attitude and angular rate, attitude as a rotation vector.

The state (12,) is ``[p (3), v (3), θ (3), ω (3)]``:

- ``p`` position of the camera optical centre in the world, metres;
- ``v`` its velocity in the world, m/s;
- ``θ`` attitude error as a rotation vector (radians) about a reference orientation
  ``R_ref`` kept outside the state: the camera's orientation is ``R = exp(θ) · R_ref``
  (``R = R_world_camera``; a left, world-frame perturbation). After every predict and update the
  error is folded into the reference and reset to zero (Kraft 2003, "A quaternion-based
  unscented Kalman filter for orientation tracking"; the multiplicative formulation keeps θ small,
  far from the rotation vector's singularity at π);
- ``ω`` angular rate in the camera frame, rad/s.

filterpy's ``UnscentedKalmanFilter`` carries it through its manifold hooks: ``state_add``
(``⊞``: add a tangent vector, composing rotations), ``residual_x`` (``⊟``: its inverse),
``x_mean_fn`` (a weighted mean that averages rotation vectors iteratively), and the sigma points'
``subtract`` which must satisfy ``subtract(x, -u) == state_add(x, u)`` — it is defined as
``x ⊞ (−u)`` here, otherwise the sigma points would not be symmetric about the mean and the
covariance would stop being positive definite.

Motion input (``predict``): a relative pose from visual odometry (the body-frame increment
``T_prev_curr``), a gyro rate, or, without either, constant velocity and rate.
Observation (``update_centroids``): centroids of matched map features seen in the camera frame,
``z = Rᵀ (m − p)``, ``m`` the feature's world centroid from the map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from numba import njit
from scipy.spatial.transform import Rotation

from cans.config.errors import InputError
from cans.config.slam import SlamConfig
from cans.config.validation import check_array
from cans.slam.covariance import CovarianceGuard

__all__ = [
    "PoseUKF",
    "SlamState",
    "quat_from_matrix",
    "rotation_mean",
    "state_add",
    "state_residual",
]

DIM_X = 12
_P, _V, _TH, _W = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)


@njit(cache=True)
def _exp(v: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``v`` (Rodrigues' formula, series near 0)."""
    x, y, z = v[0], v[1], v[2]
    th2 = x * x + y * y + z * z
    if th2 < 1e-12:
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = np.sqrt(th2)
        a, b = np.sin(th) / th, (1.0 - np.cos(th)) / th2
    R = np.empty((3, 3))
    R[0, 0] = 1.0 - b * (y * y + z * z)
    R[1, 1] = 1.0 - b * (x * x + z * z)
    R[2, 2] = 1.0 - b * (x * x + y * y)
    R[0, 1] = -a * z + b * x * y
    R[1, 0] = a * z + b * x * y
    R[0, 2] = a * y + b * x * z
    R[2, 0] = -a * y + b * x * z
    R[1, 2] = -a * x + b * y * z
    R[2, 1] = a * x + b * y * z
    return R


@njit(cache=True)
def _log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of the rotation matrix ``R`` (accurate near 0; near π via the diagonal)."""
    c = (R[0, 0] + R[1, 1] + R[2, 2] - 1.0) * 0.5
    c = min(1.0, max(-1.0, c))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    th = np.arccos(c)
    if th < 1e-6:
        return 0.5 * w
    if th < np.pi - 1e-3:
        return (th / (2.0 * np.sin(th))) * w
    # near π: axis from the largest diagonal entry of (R + I) / 2
    B = 0.5 * (R + np.eye(3))
    k = 0
    if B[1, 1] > B[k, k]:
        k = 1
    if B[2, 2] > B[k, k]:
        k = 2
    axis = B[:, k] / np.sqrt(max(B[k, k], 1e-300))
    axis = axis / np.linalg.norm(axis)
    if axis @ w < 0:
        axis = -axis
    return th * axis


@njit(cache=True)
def _quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix, scalar part >= 0.

    Shepperd's method (Shepperd 1978, "Quaternion from rotation matrix", J. Guidance and
    Control 1(3)): the largest of the four squared components decides the formula, which keeps
    the division well conditioned for every rotation.
    """
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    q = np.empty(4)
    k = 0
    if R[1, 1] > R[k, k]:
        k = 1
    if R[2, 2] > R[k, k]:
        k = 2
    if tr >= R[k, k]:
        q[0] = R[2, 1] - R[1, 2]
        q[1] = R[0, 2] - R[2, 0]
        q[2] = R[1, 0] - R[0, 1]
        q[3] = 1.0 + tr
    else:
        i = k
        j = (i + 1) % 3
        m = (j + 1) % 3
        q[i] = 1.0 - tr + 2.0 * R[i, i]
        q[j] = R[j, i] + R[i, j]
        q[m] = R[m, i] + R[i, m]
        q[3] = R[m, j] - R[j, m]
    q /= np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if q[3] < 0:
        q = -q
    return q


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion ``x y z w`` (scalar last, ``w >= 0``) of the (3, 3) rotation ``R``
    (compiled; the same quaternion as scipy's ``Rotation.from_matrix(R).as_quat()`` up to
    its sign and rounding)."""
    M = check_array(R, "R", shape=(3, 3), finite=True)
    return _quat_from_matrix(np.ascontiguousarray(M))


@njit(cache=True)
def _compose_rotvec(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """log(exp(a) · exp(b)) as a rotation vector."""
    return _log(_exp(a) @ _exp(b))


@njit(cache=True)
def _state_add(x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    out = x + dx
    out[6:9] = _compose_rotvec(dx[6:9], x[6:9])
    return out


@njit(cache=True)
def _state_residual(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = a - b
    out[6:9] = _log(_exp(a[6:9]) @ _exp(b[6:9]).T)
    return out


#: Largest standard deviation kept for the attitude error and the angular rate (see
#: ``PoseUKF._bound_spread``): 1 rad, and 3 rad/s (170 °/s, beyond a hand-held camera's turns).
MAX_ATTITUDE_SIGMA_RAD = 1.0
MAX_RATE_SIGMA_RPS = 3.0

_MOTION_CODES = {"cv": 0, "gyro": 1, "odometry": 2}
_EYE4 = np.eye(4)
_ZERO3 = np.zeros(3)


@njit(cache=True)
def _fx_kernel(
    s: np.ndarray,
    code: int,
    T_inc: np.ndarray,
    w_in: np.ndarray,
    R_ref: np.ndarray,
    new_ref: np.ndarray,
    odo_rate: np.ndarray,
    dt: float,
    tau: float,
) -> np.ndarray:
    """The process model of one sigma point (see :meth:`PoseUKF._fx`): ``code`` 2 odometry
    (``T_inc`` the increment, ``odo_rate`` its rotation vector), 1 gyro (rate ``w_in``),
    0 constant velocity and rate, decaying with time constant ``tau`` (0 = none); the
    attitude error is taken about ``new_ref``."""
    out = s.copy()
    R_s = _exp(s[6:9]) @ R_ref
    if code == 2:
        dp = R_s @ np.ascontiguousarray(T_inc[:3, 3])
        out[0:3] = s[0:3] + dp
        out[3:6] = dp / dt
        out[9:12] = odo_rate / dt
        R_new = R_s @ np.ascontiguousarray(T_inc[:3, :3])
    else:
        # v(t) = v e^(−t/τ): the displacement is v τ (1 − e^(−dt/τ)) = v dt · frac
        keep, frac = _decay(dt, tau)
        w = w_in.copy() if code == 1 else s[9:12].copy()
        out[0:3] = s[0:3] + s[3:6] * (dt * frac)
        out[3:6] = s[3:6] * keep
        if code == 1:
            out[9:12] = w
            R_new = R_s @ _exp(w * dt)
        else:
            out[9:12] = w * keep
            R_new = R_s @ _exp(w * (dt * frac))
    out[6:9] = _log(R_new @ new_ref.T)
    return out


@njit(cache=True)
def _decay(dt: float, tau: float) -> tuple[float, float]:
    """(e^(−dt/τ), τ (1 − e^(−dt/τ)) / dt); (1, 1) for τ = 0 (no decay)."""
    if tau <= 0.0 or dt <= 0.0:
        return 1.0, 1.0
    keep = np.exp(-dt / tau)
    return keep, tau * (1.0 - keep) / dt


def state_add(x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """``x ⊞ dx``: add a tangent vector to a state, composing the attitude (``exp(dθ)·exp(θ)``).

    Both are float (12,) ``[p, v, θ, ω]`` vectors; returns a new (12,) state.
    """
    return _state_add(np.asarray(x, dtype=np.float64), np.asarray(dx, dtype=np.float64))


def state_residual(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a ⊟ b``: the tangent vector ``d`` with ``b ⊞ d == a`` (attitude ``log(exp(θa)·exp(θb)⁻¹)``)."""
    return _state_residual(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))


def _sigma_subtract(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    # filterpy builds sigma points as subtract(x, -U[k]) and subtract(x, U[k]); making this
    # x ⊞ (−u) gives exactly x ⊞ U[k] and x ⊞ (−U[k]).
    return _state_add(x, -u)  # x: filterpy's float64 state, u: a row of its Cholesky factor


def rotation_mean(rotvecs: np.ndarray, weights: np.ndarray, iterations: int = 5) -> np.ndarray:
    """Weighted mean of rotations given as rotation vectors (n, 3); weights may be negative.

    Gauss–Newton on SO(3): start at the first rotation, average the residual rotation vectors,
    step, repeat (compiled).
    """
    r = check_array(rotvecs, "rotvecs", shape=(None, 3), finite=True)
    w = check_array(weights, "weights", shape=(len(r),), finite=True)
    if len(r) == 0:
        raise InputError("rotvecs: expected at least one rotation, got none")
    return _rotation_mean(np.ascontiguousarray(r), np.ascontiguousarray(w), int(iterations))


@njit(cache=True)
def _rotation_mean(rotvecs: np.ndarray, weights: np.ndarray, iterations: int) -> np.ndarray:
    mean = _exp(rotvecs[0].copy())
    n = rotvecs.shape[0]
    for _ in range(iterations):
        step = np.zeros(3)
        for i in range(n):
            step += weights[i] * _log(_exp(rotvecs[i].copy()) @ mean.T)
        mean = _exp(step) @ mean
        if np.sqrt(step[0] ** 2 + step[1] ** 2 + step[2] ** 2) < 1e-12:
            break
    return _log(mean)


class _ManifoldSigmaPoints(MerweScaledSigmaPoints):
    """filterpy's scaled sigma points (Van der Merwe 2004) with the 2n ``x ⊞ ±U[k]`` built in
    one compiled call; the same points as the base class with ``subtract = _sigma_subtract``."""

    def sigma_points(self, x, P):
        x = np.asarray(x, dtype=np.float64)
        n = self.n
        if x.shape != (n,):
            raise ValueError(f"expected size(x) {n}, but size is {np.size(x)}")
        lambda_ = self.alpha**2 * (n + self.kappa) - n
        U = self.sqrt((lambda_ + n) * np.atleast_2d(P))
        return _sigma_kernel(x, np.ascontiguousarray(U, dtype=np.float64))


@njit(cache=True)
def _sigma_kernel(x: np.ndarray, U: np.ndarray) -> np.ndarray:
    n = x.shape[0]
    sigmas = np.empty((2 * n + 1, n))
    sigmas[0] = x
    for k in range(n):
        u = U[k].copy()
        sigmas[k + 1] = _state_add(x, u)  # subtract(x, -U[k]) = x ⊞ U[k]
        sigmas[n + k + 1] = _state_add(x, -u)  # subtract(x, U[k]) = x ⊞ (−U[k])
    return sigmas


class _PoseFilter(UnscentedKalmanFilter):
    """filterpy's UKF with the process model applied to every sigma point in one compiled call
    (the model is :meth:`PoseUKF._fx`, whose arguments it reads from ``fx_batch``)."""

    fx_batch = None  # (code, T_inc, w_in, R_ref, new_ref, odo_rate) of the current predict

    def compute_process_sigmas(self, dt, fx=None, **fx_args):
        if fx is not None or fx_args or self.fx_batch is None:
            return super().compute_process_sigmas(dt, fx, **fx_args)
        sigmas = self.points_fn.sigma_points(self.x, self.P)
        self.sigmas_f = _fx_all(sigmas, *self.fx_batch, float(dt))


@njit(cache=True)
def _fx_all(sigmas, code, T_inc, w_in, R_ref, new_ref, odo_rate, tau, dt):
    out = np.empty_like(sigmas)
    for i in range(sigmas.shape[0]):
        out[i] = _fx_kernel(sigmas[i].copy(), code, T_inc, w_in, R_ref, new_ref, odo_rate, dt, tau)
    return out


def _state_transform(sigmas, Wm, Wc, noise_cov=None, mean_fn=None, residual_fn=None):
    """filterpy's ``unscented_transform`` for the state (mean :func:`_x_mean`, residual
    :func:`state_residual`) in one compiled call: the same sums in the same order."""
    x, P = _ut_kernel(np.ascontiguousarray(sigmas), Wm, Wc)
    if noise_cov is not None:
        P += noise_cov
    return x, P


@njit(cache=True)
def _ut_kernel(sigmas, Wm, Wc):
    k, n = sigmas.shape
    x = np.zeros(n)
    for i in range(k):
        x += Wm[i] * sigmas[i]
    x[6:9] = _rotation_mean(np.ascontiguousarray(sigmas[:, 6:9]), Wm, 5)
    P = np.zeros((n, n))
    for i in range(k):
        y = _state_residual(sigmas[i].copy(), x)
        for a in range(n):
            for b in range(n):
                P[a, b] += Wc[i] * (y[a] * y[b])
    return x, P


def _x_mean(sigmas: np.ndarray, Wm: np.ndarray) -> np.ndarray:
    x = Wm @ sigmas
    x[_TH] = _rotation_mean(np.ascontiguousarray(sigmas[:, _TH]), Wm, 5)
    return x


@dataclass(frozen=True)
class SlamState:
    """A snapshot of the filter.

    Attributes
    ----------
    stamp_s : float
        Time of the state, seconds.
    T_world_camera : numpy.ndarray
        (4, 4) pose of the camera optical frame in the world.
    velocity_mps : numpy.ndarray
        (3,) world-frame velocity.
    angular_rate_rps : numpy.ndarray
        (3,) camera-frame angular rate.
    covariance : numpy.ndarray
        (12, 12) of ``[p, v, θ, ω]`` (θ: world-frame attitude error, rad).
    """

    stamp_s: float
    T_world_camera: np.ndarray
    velocity_mps: np.ndarray
    angular_rate_rps: np.ndarray
    covariance: np.ndarray

    @property
    def position_m(self) -> np.ndarray:
        """(3,) camera position in the world."""
        return self.T_world_camera[:3, 3]

    @property
    def quat_xyzw(self) -> np.ndarray:
        """(4,) camera orientation in the world, scalar last."""
        return _quat_from_matrix(np.ascontiguousarray(self.T_world_camera[:3, :3]))


class PoseUKF:
    """Camera localisation filter (module docstring).

    Parameters
    ----------
    config : SlamConfig
        Q and R variances (thesis Table V.1) and the innovation gate.
    T_world_camera : numpy.ndarray, optional
        (4, 4) initial pose (identity by default: the map's world is the first camera's frame).
    stamp_s : float
        Time of the initial pose.
    """

    def __init__(
        self,
        config: SlamConfig | None = None,
        T_world_camera: np.ndarray | None = None,
        stamp_s: float = 0.0,
    ) -> None:
        self.config = config or SlamConfig()
        T0 = (
            np.eye(4)
            if T_world_camera is None
            else check_array(T_world_camera, "T_world_camera", shape=(4, 4), finite=True)
        )
        points = _ManifoldSigmaPoints(
            DIM_X, alpha=0.1, beta=2.0, kappa=0.0, subtract=_sigma_subtract
        )
        self._ukf = _PoseFilter(
            dim_x=DIM_X,
            dim_z=3,
            dt=1.0 / 30.0,
            hx=_hx_centroids,
            fx=self._fx,
            points=points,
            x_mean_fn=_x_mean,
            residual_x=state_residual,
            state_add=state_add,
        )
        self.R_ref = Rotation.from_matrix(T0[:3, :3])
        x = np.zeros(DIM_X)
        x[_P] = T0[:3, 3]
        self._ukf.x = x
        self._ukf.P = np.diag([1e-6] * 3 + [1e-4] * 3 + [1e-6] * 3 + [1e-2] * 3)
        #: repairs an indefinite P and resets a non-finite one (counters ``repairs``, ``resets``)
        self.guard = CovarianceGuard(self._ukf.P.copy(), name="PoseUKF")
        #: motion input of the last predict: "odometry", "gyro" or "constant_velocity"
        self.last_motion = "none"
        #: predicts after which the attitude or rate variance was capped
        self.spread_bounded = 0
        self.stamp_s = float(stamp_s)
        self._new_ref = self.R_ref
        self._motion: tuple[str, np.ndarray | None] = ("cv", None)
        self._odo_rate = np.zeros(3)
        self._tau = float(self.config.constant_velocity_time_constant_s)

    # -- process model ---------------------------------------------------------------------
    def _fx(self, s: np.ndarray, dt: float) -> np.ndarray:
        kind, u = self._motion
        code = _MOTION_CODES[kind]
        T_inc = u if kind == "odometry" else _EYE4
        w_in = u if kind == "gyro" else _ZERO3
        return _fx_kernel(
            s, code, T_inc, w_in, self._R_ref_m, self._new_ref_m, self._odo_rate, float(dt),
            self._tau,
        )  # fmt: skip

    def _Q(self, dt: float) -> np.ndarray:
        c = self.config
        # Table V.1 gives variances per filter step at 30 Hz; scale with the step length.
        scale = max(dt, 1e-4) * 30.0
        q = np.concatenate([[c.q_position] * 3, c.q_velocity, [c.q_attitude] * 3, [c.q_rate] * 3])
        return np.diag(q * scale)

    def predict(
        self,
        stamp_s: float,
        *,
        T_prev_curr: np.ndarray | None = None,
        gyro_rps: np.ndarray | None = None,
    ) -> None:
        """Propagate the state to ``stamp_s``.

        Parameters
        ----------
        stamp_s : float
            New time, seconds; a time not after the current one only refreshes the motion.
        T_prev_curr : numpy.ndarray, optional
            (4, 4) odometry increment: the current camera's pose in the previous camera's frame.
        gyro_rps : numpy.ndarray, optional
            (3,) mean angular rate over the step, camera frame, rad/s (used without odometry).
        """
        t = float(stamp_s)
        if not np.isfinite(t):
            raise InputError(f"stamp_s: expected a finite time, got {stamp_s!r}")
        dt = t - self.stamp_s
        if T_prev_curr is not None:
            u = check_array(T_prev_curr, "T_prev_curr", shape=(4, 4), finite=True)
            self._motion = ("odometry", u)
            self.last_motion = "odometry"
            mean_dR = Rotation.from_quat(_quat_from_matrix(np.ascontiguousarray(u[:3, :3])))
        elif gyro_rps is not None:
            w = check_array(gyro_rps, "gyro_rps", shape=(3,), finite=True)
            self._motion = ("gyro", w)
            self.last_motion = "gyro"
            mean_dR = Rotation.from_rotvec(w * max(dt, 0.0))
        else:
            self._motion = ("cv", None)
            self.last_motion = "constant_velocity"
            _, frac = _decay(max(dt, 0.0), self._tau)
            mean_dR = Rotation.from_rotvec(self._ukf.x[_W] * (max(dt, 0.0) * frac))
        if dt <= 0:
            return  # out-of-order or repeated time: nothing to propagate
        self._new_ref = Rotation.from_rotvec(self._ukf.x[_TH]) * self.R_ref * mean_dR
        self._R_ref_m = self.R_ref.as_matrix()
        self._new_ref_m = self._new_ref.as_matrix()
        if self._motion[0] == "odometry":
            self._odo_rate = mean_dR.as_rotvec()
        kind, u = self._motion
        self._ukf.fx_batch = (
            _MOTION_CODES[kind],
            u if kind == "odometry" else _EYE4,
            u if kind == "gyro" else _ZERO3,
            self._R_ref_m,
            self._new_ref_m,
            self._odo_rate,
            self._tau,
        )
        self._ukf.Q = self._Q(dt)
        self._guard("predict (before)")
        x0, P0, R0 = self._ukf.x.copy(), self._ukf.P.copy(), self.R_ref
        self._ukf.predict(dt=dt, UT=self._ut)
        self.R_ref = self._new_ref
        self.stamp_s = t
        if not np.all(np.isfinite(self._ukf.x)):
            self._restore(x0, P0, R0, "predict")
        self._reset_attitude()
        self._bound_spread()

    def _ut(self, sigmas, Wm, Wc, noise_cov=None, mean_fn=None, residual_fn=None):
        # the predicted covariance is checked here, before filterpy draws the next sigma
        # points from it inside predict()
        x, P = _state_transform(sigmas, Wm, Wc, noise_cov, mean_fn, residual_fn)
        P, _ = self.guard.check(P, f"t={self.stamp_s:.3f} s, predict")
        return x, P

    def _bound_spread(self) -> None:
        # A long prediction without a motion input (odometry lost for seconds, keyframe-only
        # sources) lets the rate and attitude variances grow past what a rotation vector can
        # carry (σ·dt of radians): the sigma points then wrap around π and the unscented
        # covariance turns indefinite. Scaling a row and column by the same positive factor
        # keeps P positive definite and the correlations unchanged.
        P = self._ukf.P
        d = np.sqrt(np.maximum(np.diag(P), 0.0))
        cap = np.full(DIM_X, np.inf)
        cap[_TH] = MAX_ATTITUDE_SIGMA_RAD
        cap[_W] = MAX_RATE_SIGMA_RPS
        s = np.where(d > cap, cap / np.maximum(d, 1e-300), 1.0)
        if np.any(s < 1.0):
            self._ukf.P = P * s[:, None] * s[None, :]
            self.spread_bounded += 1

    # -- observations ----------------------------------------------------------------------
    def _obs_R(self, k: int, sigmas: np.ndarray | None) -> np.ndarray:
        var = np.full(3 * k, self.config.r_position)
        if sigmas is not None:
            var = var + sigmas.reshape(-1) ** 2
        return np.diag(var)

    def innovations(
        self,
        obs_camera_m: np.ndarray,
        map_world_m: np.ndarray,
        obs_sigma_m: np.ndarray | None = None,
    ) -> np.ndarray:
        """Squared Mahalanobis distance of each observation against its map feature (k,).

        Used to gate candidate matches: a value above the chi-square quantile of
        ``gate_probability`` with 3 degrees of freedom rejects the match.
        """
        z, m, sig = self._check_obs(obs_camera_m, map_world_m, obs_sigma_m)
        self._guard("innovations")
        sigmas = self._ukf.points_fn.sigma_points(self._ukf.x, self._ukf.P)
        R_ref = self.R_ref.as_matrix()
        d2 = np.empty(len(z))
        for i in range(len(z)):
            h = np.array([_hx_centroids(s, m[i : i + 1], R_ref) for s in sigmas])
            zp = self._ukf.Wm @ h
            dz = h - zp
            S = (self._ukf.Wc[:, None] * dz).T @ dz + self._obs_R(
                1, None if sig is None else sig[i : i + 1]
            )
            r = z[i] - zp
            d2[i] = float(r @ np.linalg.solve(S, r))
        return d2

    def gate_threshold(self) -> float:
        """Chi-square quantile (3 dof) of the configured gate probability."""
        from scipy.stats import chi2

        return float(chi2.ppf(self.config.gate_probability, df=3))

    def update_centroids(
        self,
        obs_camera_m: np.ndarray,
        map_world_m: np.ndarray,
        obs_sigma_m: np.ndarray | None = None,
    ) -> None:
        """Correct the state with observed centroids of matched map features.

        Parameters
        ----------
        obs_camera_m : numpy.ndarray
            (k, 3) observed centroids, camera frame, metres.
        map_world_m : numpy.ndarray
            (k, 3) the matched map features' centroids, world frame, metres.
        obs_sigma_m : numpy.ndarray, optional
            (k, 3) extra observation standard deviations (the feature's own uncertainty, added to
            the configured ``r_position`` variance).
        """
        z, m, sig = self._check_obs(obs_camera_m, map_world_m, obs_sigma_m)
        if len(z) == 0:
            return
        self._guard("update (before)")
        x0, P0, R0 = self._ukf.x.copy(), self._ukf.P.copy(), self.R_ref
        # sigma points of the current state (also after an earlier update in the same step)
        self._ukf.sigmas_f = self._ukf.points_fn.sigma_points(self._ukf.x, self._ukf.P)
        self._ukf.update(
            z.reshape(-1),
            R=self._obs_R(len(z), sig),
            hx=_hx_centroids,
            map_world=m,
            R_ref=self.R_ref.as_matrix(),
        )
        if not np.all(np.isfinite(self._ukf.x)):
            self._restore(x0, P0, R0, "update")
        self._reset_attitude()
        self._guard("update")

    def _guard(self, where: str) -> None:
        P, action = self.guard.check(self._ukf.P, f"t={self.stamp_s:.3f} s, {where}")
        self._ukf.P = P  # symmetrised even when nothing else was needed

    def _restore(self, x0: np.ndarray, P0: np.ndarray, R0, where: str) -> None:
        # a non-finite state cannot be repaired: keep the state before the step and reset P
        self._ukf.x = x0
        self._ukf.P = np.full_like(P0, np.nan)  # makes the guard reset it (counted, logged)
        self.R_ref = R0
        self._guard(where + ": non-finite state, step dropped")

    @staticmethod
    def _check_obs(z, m, sig):
        z = check_array(z, "obs_camera_m", shape=(None, 3), finite=True)
        m = check_array(m, "map_world_m", shape=(len(z), 3), finite=True)
        if sig is not None:
            sig = check_array(sig, "obs_sigma_m", shape=(len(z), 3), finite=True)
        return z, m, sig

    def _reset_attitude(self) -> None:
        x = self._ukf.x
        self.R_ref = Rotation.from_rotvec(x[_TH]) * self.R_ref
        x[_TH] = 0.0
        self._ukf.x = x

    def move_world(self, C: np.ndarray) -> None:
        """Re-express the state in another world: ``T_new_world = C · T_world`` for the (4, 4)
        rigid ``C`` (relocalisation). Position, velocity and attitude move with ``C``, their
        covariance blocks rotate with it; the camera-frame rate is unchanged."""
        M = check_array(C, "C", shape=(4, 4), finite=True)
        R = M[:3, :3]
        x = self._ukf.x.copy()
        self.R_ref = Rotation.from_matrix(R) * Rotation.from_rotvec(x[_TH]) * self.R_ref
        x[_TH] = 0.0
        x[_P] = R @ x[_P] + M[:3, 3]
        x[_V] = R @ x[_V]
        J = np.eye(DIM_X)
        for b in (_P, _V, _TH):
            J[b, b] = R
        self._ukf.x = x
        self._ukf.P = J @ self._ukf.P @ J.T
        self._guard("move_world")

    # -- read-out ---------------------------------------------------------------------------
    @property
    def state(self) -> SlamState:
        """The current estimate."""
        x = self._ukf.x
        T = np.eye(4)
        T[:3, :3] = (Rotation.from_rotvec(x[_TH]) * self.R_ref).as_matrix()
        T[:3, 3] = x[_P]
        return SlamState(
            stamp_s=self.stamp_s,
            T_world_camera=T,
            velocity_mps=x[_V].copy(),
            angular_rate_rps=x[_W].copy(),
            covariance=self._ukf.P.copy(),
        )

    @property
    def x(self) -> np.ndarray:
        """(12,) state vector (θ = 0 after every step)."""
        return self._ukf.x.copy()

    @property
    def P(self) -> np.ndarray:
        """(12, 12) state covariance."""
        return self._ukf.P.copy()


def _hx_centroids(s: np.ndarray, map_world: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
    R_s = _exp(s[_TH]) @ R_ref
    return ((map_world - s[_P]) @ R_s).reshape(-1)
