"""Visual-inertial UKF: the IMU drives the prediction, visual odometry is a relative-pose measurement.

Issue 14, item 1. Where a source has a gyro (and an accelerometer), :class:`InertialUKF` replaces
:class:`~cans.slam.ukf.PoseUKF`'s "odometry as the process input" with the textbook split
(e.g. Mourikis & Roumeliotis 2007, "A Multi-State Constraint Kalman Filter for Vision-aided
Inertial Navigation", ICRA; stochastic cloning: Roumeliotis & Burdick 2002, ICRA):

- **State** (24,) ``[p, v, θ, b_g, b_a, p_c, θ_c, g]``: camera position and velocity (world, m
  and m/s), attitude error θ about ``R_ref`` (``R_world_camera = exp(θ) R_ref``, as in
  :mod:`cans.slam.ukf`), gyro bias (camera frame, rad/s), accelerometer bias (camera frame,
  m/s²), a *clone* of the pose at the previous frame (``p_c``, ``θ_c`` about ``Rc_ref``), and
  the gravity vector in the world (m/s²). The world is the first camera levelled by its
  accelerometer samples and stays fixed; the gravity's direction in it is estimated instead of
  the world being turned: the first frame's samples include the camera's own acceleration
  (3.5° of tilt for the synthetic orbit's 0.6 m/s² centripetal term), and turning the world
  while it converges would turn the whole trajectory estimated so far.
  The IMU is taken to be in the camera optical frame (the synthetic source's is; a source with
  an IMU elsewhere needs its extrinsic rotation applied to the samples first).
- **Predict** (:meth:`InertialUKF.predict_imu`): every IMU sample of the frame interval is
  integrated inside the process model of every sigma point (``R ← R exp((ω − b_g) dt)``,
  ``a = R (f − b_a) + g``, ``v ← v + a dt``, ``p ← p + v dt + a dt²/2``), so the filter
  moves at the IMU's rate while the unscented transform runs once per frame. Without
  accelerometer samples (a gyro-only IMU, or ``use_accelerometer=False``) the velocity is
  constant and its process noise is that of an unknown acceleration (``q_velocity``).
  Process noise from the sensors' noise densities (white noise integrated over the interval)
  and the biases' random walks.
- **Update** (:meth:`InertialUKF.update_odometry`): the odometry's ``T_prev_curr`` observes the
  current pose relative to the clone, ``z = [R_cᵀ (p − p_c), log(R_cᵀ R)]``, with the
  covariance of :func:`~cans.slam.odometry.relative_pose_covariance` (its Gauss–Newton
  information) times ``odometry_covariance_scale``. A chi-square gate on the 6-dof innovation
  (probability ``odometry_gate_probability``) rejects increments that disagree with the IMU's
  prediction; rejections are counted.
- **Clone** (:meth:`InertialUKF.clone`): after each frame the clone takes the current pose and
  its covariance rows (the cloning Jacobian), so the next increment is relative to this frame.

The covariance goes through :class:`~cans.slam.covariance.CovarianceGuard` after every step.
No estimate uses ground truth.
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from numba import njit
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from cans.config.errors import InputError
from cans.config.slam import SlamConfig
from cans.config.validation import check_array
from cans.slam.covariance import CovarianceGuard
from cans.slam.frontend import initial_pose
from cans.slam.odometry import relative_pose_covariance
from cans.slam.ukf import SlamState, _exp, _log, _rotation_mean

__all__ = [
    "GRAVITY_MPS2",
    "ImuCheck",
    "InertialUKF",
    "check_imu_samples",
    "level_from_accelerometer",
]

DIM_X = 24
_P, _V, _TH, _BG, _BA, _PC, _THC, _G = (slice(i, i + 3) for i in range(0, 24, 3))
#: World gravity (z up), m/s².
GRAVITY_MPS2 = np.array([0.0, 0.0, -9.80665])


class ImuCheck:
    """Counts of IMU rows :func:`check_imu_samples` set aside (per filter, cumulative).

    Attributes
    ----------
    nonfinite_stamp, not_after_previous, gyro_nan, accel_nan : int
    """

    def __init__(self) -> None:
        self.nonfinite_stamp = 0
        self.not_after_previous = 0
        self.gyro_nan = 0
        self.accel_nan = 0

    def as_dict(self) -> dict[str, int]:
        return dict(vars(self))


def check_imu_samples(
    samples: np.ndarray, after_s: float, counts: ImuCheck | None = None
) -> np.ndarray:
    """The usable rows of an IMU block, in time order, strictly after ``after_s``.

    Parameters
    ----------
    samples : numpy.ndarray
        (m, 7) rows ``stamp_s wx wy wz ax ay az`` (camera frame, rad/s and m/s²; NaN for a
        sensor that is absent).
    after_s : float
        Rows at or before this time are dropped (non-monotonic or repeated stamps).
    counts : ImuCheck, optional
        Incremented with what was dropped or found missing.

    Returns
    -------
    numpy.ndarray
        (k, 7) float64: rows with a finite stamp after ``after_s`` and after the row before
        (stuck or backward stamps dropped) and a finite gyro; the accelerometer columns may be
        NaN (a gyro-only row).
    """
    s = check_array(samples, "imu samples", shape=(None, 7))
    c = counts if counts is not None else ImuCheck()
    fin = np.isfinite(s[:, 0])
    c.nonfinite_stamp += int((~fin).sum())
    s = s[fin]
    keep = np.zeros(len(s), bool)
    last = float(after_s)
    for i in range(len(s)):
        if s[i, 0] > last:
            keep[i] = True
            last = s[i, 0]
    c.not_after_previous += int((~keep).sum())
    s = s[keep]
    g_ok = np.all(np.isfinite(s[:, 1:4]), axis=1)
    c.gyro_nan += int((~g_ok).sum())
    s = s[g_ok]
    c.accel_nan += int((~np.all(np.isfinite(s[:, 4:7]), axis=1)).sum())
    return np.ascontiguousarray(s)


def level_from_accelerometer(samples: np.ndarray | None) -> np.ndarray:
    """(4, 4) initial ``T_world_camera`` whose world is z-up by the mean specific force.

    Parameters
    ----------
    samples : numpy.ndarray or None
        (m, 7) IMU rows of the first frame (camera frame). Rows with a non-finite
        accelerometer are ignored.

    Returns
    -------
    numpy.ndarray
        The camera at the origin; world z along the measured "up" (the specific force at rest),
        world x along the camera's optical axis projected onto the horizontal. Without a usable
        accelerometer (none, or a norm outside 8–11.6 m/s²), the level-camera assumption: world
        x = optical z, y = −optical x, z = −optical y. The same levelling as
        :func:`cans.slam.frontend.initial_pose` with ``mode="gravity"``.
    """
    if samples is None or len(samples) == 0:
        return initial_pose("gravity", None)
    return initial_pose("gravity", np.asarray(samples, dtype=np.float64))


# -- manifold hooks (two rotation blocks) -----------------------------------------------------
@njit(cache=True)
def _add(x, dx):
    out = x + dx
    out[6:9] = _log(_exp(dx[6:9]) @ _exp(x[6:9]))
    out[18:21] = _log(_exp(dx[18:21]) @ _exp(x[18:21]))
    return out


@njit(cache=True)
def _residual(a, b):
    out = a - b
    out[6:9] = _log(_exp(a[6:9]) @ _exp(b[6:9]).T)
    out[18:21] = _log(_exp(a[18:21]) @ _exp(b[18:21]).T)
    return out


def state_add(x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """``x ⊞ dx`` for the (24,) state (both attitude blocks composed on the left)."""
    return _add(np.asarray(x, dtype=np.float64), np.asarray(dx, dtype=np.float64))


def state_residual(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a ⊟ b`` for the (24,) state."""
    return _residual(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))


@njit(cache=True)
def _sigma_kernel(x, U):
    n = x.shape[0]
    sig = np.empty((2 * n + 1, n))
    sig[0] = x
    for k in range(n):
        u = U[k].copy()
        sig[k + 1] = _add(x, u)
        sig[n + k + 1] = _add(x, -u)
    return sig


class _SigmaPoints(MerweScaledSigmaPoints):
    def sigma_points(self, x, P):
        x = np.asarray(x, dtype=np.float64)
        lambda_ = self.alpha**2 * (self.n + self.kappa) - self.n
        U = self.sqrt((lambda_ + self.n) * np.atleast_2d(P))
        return _sigma_kernel(x, np.ascontiguousarray(U, dtype=np.float64))


@njit(cache=True)
def _ut_kernel(sigmas, Wm, Wc):
    k, n = sigmas.shape
    x = np.zeros(n)
    for i in range(k):
        x += Wm[i] * sigmas[i]
    x[6:9] = _rotation_mean(np.ascontiguousarray(sigmas[:, 6:9]), Wm, 5)
    x[18:21] = _rotation_mean(np.ascontiguousarray(sigmas[:, 18:21]), Wm, 5)
    P = np.zeros((n, n))
    for i in range(k):
        y = _residual(sigmas[i].copy(), x)
        for a in range(n):
            for b in range(n):
                P[a, b] += Wc[i] * (y[a] * y[b])
    return x, P


@njit(cache=True)
def _propagate(s, imu, use_acc, R_ref, new_ref, w_hold):
    """One sigma point through the IMU rows ``imu`` (m, 7) (dt in column 0)."""
    out = s.copy()
    gravity = s[21:24]
    R = _exp(s[6:9]) @ R_ref
    p = s[0:3].copy()
    v = s[3:6].copy()
    bg = s[9:12]
    ba = s[12:15]
    m = imu.shape[0]
    for j in range(m):
        dt = imu[j, 0]
        if dt <= 0:
            continue
        w = imu[j, 1:4] - bg if np.isfinite(imu[j, 1]) else w_hold - bg
        if use_acc and np.isfinite(imu[j, 4]):
            a = R @ (imu[j, 4:7] - ba) + gravity
        else:
            a = np.zeros(3)
        p = p + v * dt + 0.5 * a * dt * dt
        v = v + a * dt
        R = R @ _exp(w * dt)
    out[0:3] = p
    out[3:6] = v
    out[6:9] = _log(R @ new_ref.T)
    return out


@njit(cache=True)
def _propagate_all(sigmas, imu, use_acc, R_ref, new_ref, w_hold):
    out = np.empty_like(sigmas)
    for i in range(sigmas.shape[0]):
        out[i] = _propagate(sigmas[i].copy(), imu, use_acc, R_ref, new_ref, w_hold)
    return out


@njit(cache=True)
def _hx_relative(s, R_ref, Rc_ref):
    """``[R_cᵀ (p − p_c), log(R_cᵀ R)]`` of one sigma point."""
    R = _exp(s[6:9]) @ R_ref
    Rc = _exp(s[18:21]) @ Rc_ref
    z = np.empty(6)
    z[0:3] = Rc.T @ (s[0:3] - s[15:18])
    z[3:6] = _log(Rc.T @ R)
    return z


@njit(cache=True)
def _hx_all(sigmas, R_ref, Rc_ref):
    out = np.empty((sigmas.shape[0], 6))
    for i in range(sigmas.shape[0]):
        out[i] = _hx_relative(sigmas[i].copy(), R_ref, Rc_ref)
    return out


@njit(cache=True)
def _z_residual(a, b):
    out = a - b
    out[3:6] = _log(_exp(a[3:6]) @ _exp(b[3:6]).T)
    return out


def _z_mean(sigmas: np.ndarray, Wm: np.ndarray) -> np.ndarray:
    z = Wm @ sigmas
    z[3:6] = _rotation_mean(np.ascontiguousarray(sigmas[:, 3:6]), Wm, 5)
    return z


@njit(cache=True)
def _z_ut_kernel(H, Wm, Wc):
    """Mean (rotation mean for the rotation part) and covariance of the (k, 6) predicted
    measurements: filterpy's unscented transform with :func:`_z_residual`, compiled."""
    k = H.shape[0]
    z = np.zeros(6)
    for i in range(k):
        z += Wm[i] * H[i]
    z[3:6] = _rotation_mean(np.ascontiguousarray(H[:, 3:6]), Wm, 5)
    S = np.zeros((6, 6))
    for i in range(k):
        d = _z_residual(H[i].copy(), z)
        for a in range(6):
            for b in range(6):
                S[a, b] += Wc[i] * d[a] * d[b]
    return z, S


def _z_ut(sigmas, Wm, Wc, noise_cov=None, mean_fn=None, residual_fn=None):
    z, S = _z_ut_kernel(np.ascontiguousarray(sigmas, dtype=np.float64), Wm, Wc)
    if noise_cov is not None:
        S = S + noise_cov
    return z, S


@njit(cache=True)
def _cross_kernel(x, zp, sig_x, sig_z, Wc):
    n = x.shape[0]
    Pxz = np.zeros((n, 6))
    for i in range(sig_x.shape[0]):
        dx = _residual(sig_x[i].copy(), x)
        dz = _z_residual(sig_z[i].copy(), zp)
        for a in range(n):
            for b in range(6):
                Pxz[a, b] += Wc[i] * dx[a] * dz[b]
    return Pxz


class _Filter(UnscentedKalmanFilter):
    """filterpy's UKF; the process model runs over all sigma points in one compiled call."""

    fx_batch = None

    def compute_process_sigmas(self, dt, fx=None, **fx_args):
        sigmas = self.points_fn.sigma_points(self.x, self.P)
        self.sigmas_f = _propagate_all(sigmas, *self.fx_batch)

    def cross_variance(self, x, z, sigmas_f, sigmas_h):
        # filterpy's loop (residual_x and residual_z per sigma point) in one compiled call
        return _cross_kernel(
            np.asarray(x, dtype=np.float64),
            np.asarray(z, dtype=np.float64),
            np.ascontiguousarray(sigmas_f, dtype=np.float64),
            np.ascontiguousarray(sigmas_h, dtype=np.float64),
            self.Wc,
        )


class InertialUKF:
    """Visual-inertial pose filter (module docstring).

    Parameters
    ----------
    config : SlamConfig
        Noise densities, bias walks, initial bias sigmas, the odometry covariance scale and gate.
    T_world_camera : numpy.ndarray, optional
        (4, 4) initial pose (identity by default). Its roll and pitch should be levelled with
        the accelerometer (``slam.initial_attitude = "gravity"``) when the accelerometer is used:
        they start with ``imu_initial_tilt_sigma_rad`` of uncertainty and the filter refines them.
    stamp_s : float
        Time of the initial pose.
    use_accelerometer : bool
        Integrate the accelerometer (else constant velocity between odometry updates).
    """

    def __init__(
        self,
        config: SlamConfig | None = None,
        T_world_camera: np.ndarray | None = None,
        stamp_s: float = 0.0,
        *,
        use_accelerometer: bool = True,
    ) -> None:
        self.config = c = config or SlamConfig()
        T0 = (
            np.eye(4)
            if T_world_camera is None
            else check_array(T_world_camera, "T_world_camera", shape=(4, 4), finite=True)
        )
        self.use_accelerometer = bool(use_accelerometer)
        points = _SigmaPoints(
            DIM_X, alpha=0.1, beta=2.0, kappa=0.0, subtract=lambda x, u: _add(x, -u)
        )
        self._ukf = _Filter(
            dim_x=DIM_X,
            dim_z=6,
            dt=1.0 / 30.0,
            hx=lambda s: s[:6],  # replaced per update
            fx=lambda s, dt: s,  # replaced by compute_process_sigmas
            points=points,
            x_mean_fn=self._x_mean,
            z_mean_fn=_z_mean,
            residual_x=state_residual,
            residual_z=_z_residual,
            state_add=state_add,
        )
        self.R_ref = Rotation.from_matrix(T0[:3, :3]).as_matrix()
        self.Rc_ref = self.R_ref.copy()
        x = np.zeros(DIM_X)
        x[_P] = T0[:3, 3]
        x[_PC] = T0[:3, 3]
        x[_G] = GRAVITY_MPS2
        self._ukf.x = x
        # horizontal components of gravity in the levelled world: 9.81 · tilt σ
        g_h = (9.80665 * c.imu_initial_tilt_sigma_rad) ** 2
        var = np.concatenate(
            [
                [1e-8] * 3,  # the first pose defines the world: tiny, not zero
                [c.imu_initial_speed_sigma_mps**2] * 3,
                [1e-8] * 3,  # the first camera's attitude defines the world
                [c.imu_gyro_bias_sigma_rps**2] * 3,
                [c.imu_accel_bias_sigma_mps2**2] * 3,
                [1e-8] * 3,
                [1e-8] * 3,
                [g_h, g_h, 0.05**2],  # |g| is known; its direction is what is uncertain
            ]
        )
        P = np.diag(var)
        # the clone starts as the pose itself: fully correlated
        P[_PC, _PC] = P[_P, _P]
        P[_P, _PC] = P[_P, _P]
        P[_PC, _P] = P[_P, _P]
        P[_THC, _THC] = P[_TH, _TH]
        P[_TH, _THC] = P[_TH, _TH]
        P[_THC, _TH] = P[_TH, _TH]
        self._ukf.P = P + 1e-12 * np.eye(DIM_X)
        self.guard = CovarianceGuard(self._ukf.P.copy(), name="InertialUKF")
        self.stamp_s = float(stamp_s)
        self.imu_stamp_s = float(stamp_s)  # time of the newest IMU sample integrated
        self.imu_counts = ImuCheck()
        self.gated = 0  # odometry increments rejected by the chi-square gate
        self.updates = 0
        self.last_nis = float("nan")  # normalised innovation squared of the last increment
        self.last_motion = "none"
        self._w_last = np.zeros(3)  # newest measured rate (for gaps), camera frame
        self._gate = float(chi2.ppf(c.odometry_gate_probability, df=6))

    # -- hooks --------------------------------------------------------------------------
    @staticmethod
    def _x_mean(sigmas: np.ndarray, Wm: np.ndarray) -> np.ndarray:
        x = Wm @ sigmas
        x[_TH] = _rotation_mean(np.ascontiguousarray(sigmas[:, _TH]), Wm, 5)
        x[_THC] = _rotation_mean(np.ascontiguousarray(sigmas[:, _THC]), Wm, 5)
        return x

    def _ut(self, sigmas, Wm, Wc, noise_cov=None, mean_fn=None, residual_fn=None):
        x, P = _ut_kernel(np.ascontiguousarray(sigmas), Wm, Wc)
        if noise_cov is not None:
            P = P + noise_cov
        P, _ = self.guard.check(P, f"t={self.stamp_s:.3f} s, predict")
        return x, P

    def _fold(self) -> None:
        """Move both attitude errors into their references."""
        x = self._ukf.x
        self.R_ref = _exp(x[_TH].copy()) @ self.R_ref
        self.Rc_ref = _exp(x[_THC].copy()) @ self.Rc_ref
        x[_TH] = 0.0
        x[_THC] = 0.0
        self._ukf.x = x

    # -- predict ------------------------------------------------------------------------
    def _Q(self, T: float, n_acc: int) -> np.ndarray:
        c = self.config
        q = np.zeros(DIM_X)
        if self.use_accelerometer and n_acc > 0:
            qa = c.imu_accel_noise_density**2
            q[_V] = qa * T
            q[_P] = qa * T**3 / 3.0
        else:
            # no accelerometer: an unknown acceleration of imu_no_accel_sigma_mps2 (white)
            qa = c.imu_no_accel_sigma_mps2**2
            q[_V] = qa * T
            q[_P] = qa * T**3 / 3.0
        q[_TH] = c.imu_gyro_noise_density**2 * T
        q[_BG] = c.imu_gyro_bias_walk**2 * T
        q[_BA] = c.imu_accel_bias_walk**2 * T
        return np.diag(q)

    def predict_imu(self, stamp_s: float, samples: np.ndarray | None) -> None:
        """Propagate to ``stamp_s`` through the IMU rows of the interval.

        Parameters
        ----------
        stamp_s : float
            The frame time, seconds.
        samples : numpy.ndarray or None
            (m, 7) rows ``stamp_s wx wy wz ax ay az`` received since the last call (camera
            frame). Rows are checked with :func:`check_imu_samples` (counted in
            :attr:`imu_counts`); rows after ``stamp_s`` are integrated up to ``stamp_s`` only
            as far as their time reaches; the interval after the last sample is bridged with
            the last rate (a gap in the IMU: the velocity then stays constant).
        """
        t = float(stamp_s)
        if not np.isfinite(t):
            raise InputError(f"stamp_s: expected a finite time, got {stamp_s!r}")
        if t <= self.stamp_s:
            return
        rows = (
            np.zeros((0, 7))
            if samples is None or len(samples) == 0
            else check_imu_samples(samples, self.imu_stamp_s, self.imu_counts)
        )
        rows = rows[rows[:, 0] <= t + 1e-9]
        # each row holds the rate over the interval that ends at its stamp (the synthetic
        # source's and a typical driver's convention); the remainder to t uses the last rate
        ends = np.concatenate([rows[:, 0], [t]])
        starts = np.concatenate([[self.stamp_s], rows[:, 0]])
        dts = np.maximum(ends - starts, 0.0)
        imu = np.empty((len(rows) + 1, 7))
        imu[:-1, 1:] = rows[:, 1:]
        imu[:, 0] = dts
        if len(rows):
            self._w_last = rows[-1, 1:4].copy()
            imu[-1, 1:] = rows[-1, 1:]
            self.imu_stamp_s = float(rows[-1, 0])
            self.last_motion = "imu"
        else:
            imu[-1, 1:4] = self._w_last
            imu[-1, 4:7] = np.nan
            self.last_motion = "imu_gap"
        n_acc = int(np.isfinite(imu[:, 4]).sum()) if self.use_accelerometer else 0
        T = t - self.stamp_s
        x0 = self._ukf.x.copy()
        # the mean's propagation sets the new attitude reference
        mean = _propagate(x0, imu, self.use_accelerometer, self.R_ref, np.eye(3), self._w_last)
        new_ref = _exp(mean[_TH].copy())
        self._ukf.fx_batch = (imu, self.use_accelerometer, self.R_ref, new_ref, self._w_last)
        self._ukf.Q = self._Q(T, n_acc)
        self._ukf.predict(dt=T, UT=self._ut)
        self.R_ref = new_ref
        self.stamp_s = t
        if not np.all(np.isfinite(self._ukf.x)):
            self._ukf.x = x0
            self._ukf.P = np.full((DIM_X, DIM_X), np.nan)
        self._fold()
        self._ukf.P, _ = self.guard.check(self._ukf.P, f"t={t:.3f} s, predict")

    # -- update -------------------------------------------------------------------------
    def update_odometry(self, T_prev_curr: np.ndarray, information: np.ndarray) -> bool:
        """Correct with an odometry increment since the clone; return whether it passed the gate.

        Parameters
        ----------
        T_prev_curr : numpy.ndarray
            (4, 4) current camera in the previous frame's camera frame.
        information : numpy.ndarray
            (6, 6) :attr:`~cans.slam.odometry.OdometryResult.information`.
        """
        T = check_array(T_prev_curr, "T_prev_curr", shape=(4, 4), finite=True)
        A = check_array(information, "information", shape=(6, 6), finite=True)
        c = self.config
        Rm = c.odometry_covariance_scale * relative_pose_covariance(T, A)
        Rm[:3, :3] += np.eye(3) * c.odometry_sigma_floor_m**2
        Rm[3:, 3:] += np.eye(3) * c.odometry_sigma_floor_rad**2
        z = np.concatenate([T[:3, 3], _log(np.ascontiguousarray(T[:3, :3]))])
        u = self._ukf
        sig = u.points_fn.sigma_points(u.x, u.P)
        H = _hx_all(sig, self.R_ref, self.Rc_ref)
        zp, S = _z_ut(H, u.Wm, u.Wc, Rm)
        y = _z_residual(z, zp)
        try:
            nis = float(y @ np.linalg.solve(S, y))
        except np.linalg.LinAlgError:
            nis = float("inf")
        self.last_nis = nis
        if not nis <= self._gate:
            self.gated += 1
            return False
        u.sigmas_f = sig
        R_ref, Rc_ref = self.R_ref, self.Rc_ref
        u.update(z, R=Rm, UT=_z_ut, hx=lambda s: _hx_relative(s, R_ref, Rc_ref))
        if not np.all(np.isfinite(u.x)):
            u.x = u.x_prior.copy()
            u.P = np.full((DIM_X, DIM_X), np.nan)
        self._fold()
        u.P, _ = self.guard.check(u.P, f"t={self.stamp_s:.3f} s, odometry update")
        self.updates += 1
        return True

    def clone(self) -> None:
        """Make the current pose the reference of the next increment (stochastic cloning)."""
        u = self._ukf
        x = u.x
        x[_PC] = x[_P]
        x[_THC] = x[_TH]  # both zero after a fold
        self.Rc_ref = self.R_ref.copy()
        u.x = x
        J = np.eye(DIM_X)
        J[_PC, :] = 0.0
        J[_THC, :] = 0.0
        J[_PC, _P] = np.eye(3)
        J[_THC, _TH] = np.eye(3)
        P = J @ u.P @ J.T
        # a hair of independent noise keeps the (otherwise exactly singular) P definite
        P[_PC, _PC] += np.eye(3) * 1e-12
        P[_THC, _THC] += np.eye(3) * 1e-12
        u.P, _ = self.guard.check(P, f"t={self.stamp_s:.3f} s, clone")

    def move_world(self, C: np.ndarray) -> None:
        """Re-express the state in another world: ``T_new_world = C · T_world`` for the (4, 4)
        rigid ``C`` (relocalisation): pose, velocity, clone and gravity move with ``C``, their
        covariance blocks rotate with it; the camera-frame biases are unchanged."""
        M = check_array(C, "C", shape=(4, 4), finite=True)
        R = M[:3, :3]
        self._fold()
        x = self._ukf.x.copy()
        self.R_ref = R @ self.R_ref
        self.Rc_ref = R @ self.Rc_ref
        x[_P] = R @ x[_P] + M[:3, 3]
        x[_PC] = R @ x[_PC] + M[:3, 3]
        x[_V] = R @ x[_V]
        x[_G] = R @ x[_G]
        J = np.eye(DIM_X)
        for b in (_P, _V, _TH, _PC, _THC, _G):
            J[b, b] = R
        self._ukf.x = x
        P = J @ self._ukf.P @ J.T
        self._ukf.P, _ = self.guard.check(P, f"t={self.stamp_s:.3f} s, move_world")

    # -- read-out -----------------------------------------------------------------------
    @property
    def state(self) -> SlamState:
        """The current estimate as a :class:`~cans.slam.ukf.SlamState`: the covariance is the
        12 × 12 of ``[p, v, θ, ω]`` (ω's block: the gyro noise over one frame plus the bias's
        variance) so that consumers of :class:`PoseUKF`'s state read it the same way."""
        x = self._ukf.x
        T = np.eye(4)
        T[:3, :3] = _exp(x[_TH].copy()) @ self.R_ref
        T[:3, 3] = x[_P]
        P = self._ukf.P
        C = np.zeros((12, 12))
        C[:9, :9] = P[:9, :9]
        C[9:, 9:] = P[_BG, _BG] + np.eye(3) * self.config.imu_gyro_noise_density**2 * 30.0
        return SlamState(
            stamp_s=self.stamp_s,
            T_world_camera=T,
            velocity_mps=x[_V].copy(),
            angular_rate_rps=self._w_last - x[_BG],
            covariance=C,
        )

    @property
    def x(self) -> np.ndarray:
        """(24,) state vector (both θ blocks zero after every step)."""
        return self._ukf.x.copy()

    @property
    def P(self) -> np.ndarray:
        """(24, 24) state covariance."""
        return self._ukf.P.copy()

    @property
    def gyro_bias_rps(self) -> np.ndarray:
        """(3,) estimated gyro bias, camera frame, rad/s."""
        return self._ukf.x[_BG].copy()

    @property
    def gravity_world_mps2(self) -> np.ndarray:
        """(3,) estimated gravity vector in the world, m/s²."""
        return self._ukf.x[_G].copy()

    @property
    def accel_bias_mps2(self) -> np.ndarray:
        """(3,) estimated accelerometer bias, camera frame, m/s²."""
        return self._ukf.x[_BA].copy()
