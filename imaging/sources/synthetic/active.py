"""The active synthetic camera (issue 16 item 5): the rendered camera follows the newest planned
trajectory, so CANS explores the synthetic room on its own.

:class:`ActiveSource` is a :class:`~cans.imaging.sources.synthetic.scene.SyntheticSource` whose
camera path is an :class:`ActivePath`: a robot integrated in 1 ms steps of simulated time,
committed as it goes, so that every frame and IMU sample (central differences of 1 ms, as for
the other trajectories) sees one consistent, smooth motion. Nothing of ``scene.py`` changes:
the source only decides *where* the camera is before each frame is made.

Motion model (scene world, z up). The robot is holonomic at a fixed height; each step
``v_cmd = v_plan(t) + k (p_plan(t) + e(t) - p)`` (feed-forward of the plan's velocity plus a
proportional pull, gain ``tracking_gain_per_s``), clipped to ``speed_limit_mps``; the velocity
moves toward ``v_cmd`` at most ``accel_limit_mps2``. ``e(t)`` is a seeded Ornstein–Uhlenbeck
tracking error (time constant 1 s, RMS ``tracking_error_m`` per horizontal axis). The heading
follows the plan's horizontal velocity (``look = "motion"``, held below 5 cm/s) or a point
(``look = "point"``), turning at most ``yaw_rate_limit_rps``; the camera stays level.

Plans come in the run's world (SLAM's: the first camera's position, x forward, z up), start at
the estimated position of their ``stamp_s`` and last ``t_s[-1]`` seconds. The robot executes
the plan's *displacement* from where it truly was at ``stamp_s`` — what a controller that
tracks the plan on the estimated pose does — so SLAM's error at the plan's start is carried
into the true motion (a goal is reached only as well as SLAM knows where the robot is). An
unsuccessful plan stops the robot (brakes at the acceleration limit): a robot is never driven
along a path the planner itself rejected. Before the first plan the robot stands still.

Collisions: every frame, the true camera position is checked against the scene's truth — the
room's walls, floor and ceiling, every object grown by the robot radius
(:meth:`SceneObject.contains`) and the table's top and legs (boxes grown by the radius);
:attr:`ActiveSource.collisions` lists them and :meth:`ActiveSource.report` sums them up.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator
from typing import Any

import numpy as np

from cans.config.errors import InputError
from cans.config.mission import ActiveConfig
from cans.imaging.frames import FrameHandle, RGBDFrame
from cans.imaging.sources.synthetic.scene import Scene, SyntheticSource, look_at

__all__ = ["ActivePath", "ActiveSource", "mission_source", "scene_collision", "sweep_path"]

_DT = 1e-3  # s: the integration step (the IMU's central-difference step)
_TRACK_TAU_S = 1.0
_STREAM_TRACK = 7


def scene_collision(scene: Scene, point_m: Any, radius_m: float) -> str:
    """What the sphere of ``radius_m`` about ``point_m`` (3,) (scene world) hits: ``""`` for
    nothing, else ``"wall"``, ``"object <id>"`` or ``"table"``."""
    p = np.asarray(point_m, dtype=float).reshape(3)
    lo, hi = np.array(scene.room_lo_m), np.array(scene.room_hi_m)
    if np.any(p < lo + radius_m) or np.any(p > hi - radius_m):
        return "wall"
    for o in scene.objects:
        if (
            np.linalg.norm(p - o.centre_m) <= o.bounding_radius_m + radius_m
            and o.contains(p[None, :], radius_m)[0]
        ):
            return f"object {o.id}"
    pk = scene._packed  # same package: the table's boxes as the renderer has them
    for j in np.nonzero(pk["labels"] < 0)[0]:
        local = (p - pk["centres"][j]) @ pk["rots"][j]
        if np.all(np.abs(local) <= pk["halves"][j] + radius_m):
            return "table"
    return ""


class ActivePath:
    """A robot path made while it is driven (module docstring); a ``Trajectory``.

    Parameters
    ----------
    config : ActiveConfig
    seed : int
        Seed of the tracking error.
    """

    def __init__(self, config: ActiveConfig, seed: int = 0) -> None:
        if not isinstance(config, ActiveConfig):
            raise InputError(f"config: expected an ActiveConfig, got {type(config).__name__}")
        self.cfg = config
        self._rng = np.random.default_rng([int(seed), _STREAM_TRACK])
        n = int(config.duration_s / _DT) + 2048
        self._p = np.zeros((n, 3))
        self._yaw = np.zeros(n)
        self._p[0] = config.start_m
        self._yaw[0] = config.start_yaw_rad
        self._n = 1  # committed samples at t = j * _DT
        self._v = np.zeros(3)
        self._e = np.zeros(2)
        c, s = math.cos(config.start_yaw_rad), math.sin(config.start_yaw_rad)
        self.R_scene_run = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        self.plan: tuple | None = None  # (t0, t (n,), p (n,3), v (n,3), ok) in the scene world
        self.distance_m = 0.0
        #: every successful plan taken: (stamp_s, (n, 3) positions, scene world), decimated
        self.plans: list[tuple[float, np.ndarray]] = []
        #: (lo (3,), hi (3,)) or None: a solid box the robot cannot leave (the room's walls)
        self.bounds: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def t_last_s(self) -> float:
        return (self._n - 1) * _DT

    def position_at(self, t_s: float) -> np.ndarray:
        """True position (3,) at a committed time (held before 0)."""
        j = min(max(t_s / _DT, 0.0), self._n - 1)
        i = int(math.floor(j))
        f = j - i
        i2 = min(i + 1, self._n - 1)
        return (1 - f) * self._p[i] + f * self._p[i2]

    def to_scene(self, p_run: Any) -> np.ndarray:
        """Run-world points (n, 3) in the scene world (the run's origin is the start)."""
        return np.asarray(p_run, float) @ self.R_scene_run.T + np.asarray(self.cfg.start_m)

    def to_run(self, p_scene: Any) -> np.ndarray:
        """Scene-world points (n, 3) in the run world."""
        return (np.asarray(p_scene, float) - np.asarray(self.cfg.start_m)) @ self.R_scene_run

    def follow(self, stamp_s: float, t_s: Any, position_m: Any, velocity_mps: Any, success: bool):
        """Take a plan of the run world (see the module docstring)."""
        t = np.asarray(t_s, float).reshape(-1)
        p = np.asarray(position_m, float).reshape(-1, 3)
        v = np.asarray(velocity_mps, float).reshape(-1, 3)
        if not (len(t) == len(p) == len(v)) or len(t) < 2:
            self.plan = (float(stamp_s), None, None, None, False)
            return
        anchor = self.position_at(min(float(stamp_s), self.t_last_s))
        ps = (p - p[0]) @ self.R_scene_run.T + anchor
        vs = v @ self.R_scene_run.T
        self.plan = (float(stamp_s), t - t[0], ps, vs, bool(success))
        if success:
            self.plans.append((float(stamp_s), ps[:: max(1, len(ps) // 20)].copy()))

    def follow_scene(self, t0_s: float, t_s: Any, position_m: Any, velocity_mps: Any) -> None:
        """Take a plan already in the scene world (absolute positions; a fixed sweep)."""
        self.plan = (
            float(t0_s),
            np.asarray(t_s, float) - float(np.asarray(t_s, float)[0]),
            np.asarray(position_m, float).reshape(-1, 3),
            np.asarray(velocity_mps, float).reshape(-1, 3),
            True,
        )

    def _target(self, t: float) -> tuple[np.ndarray | None, np.ndarray]:
        if self.plan is None:
            return None, np.zeros(3)
        t0, tt, pp, vv, ok = self.plan
        if not ok or tt is None:
            return None, np.zeros(3)
        tau = t - t0
        if tau >= tt[-1]:
            return pp[-1], np.zeros(3)
        tau = max(tau, 0.0)
        j = int(np.searchsorted(tt, tau, side="right")) - 1
        j = min(max(j, 0), len(tt) - 2)
        f = (tau - tt[j]) / max(tt[j + 1] - tt[j], 1e-12)
        return (1 - f) * pp[j] + f * pp[j + 1], (1 - f) * vv[j] + f * vv[j + 1]

    def advance(self, t_s: float) -> None:
        """Commit the motion up to ``t_s`` (plus one step, for central differences)."""
        cfg = self.cfg
        want = int(math.ceil(t_s / _DT - 1e-9)) + 2
        if want <= self._n:
            return
        if want > len(self._p):
            grow = want + 4096
            self._p = np.concatenate([self._p, np.zeros((grow - len(self._p), 3))])
            self._yaw = np.concatenate([self._yaw, np.zeros(grow - len(self._yaw))])
        steps = want - self._n
        noise = self._rng.standard_normal((steps, 2))
        a_s = math.sqrt(2 * _DT / _TRACK_TAU_S) * cfg.tracking_error_m
        vmax, amax, k = cfg.speed_limit_mps, cfg.accel_limit_mps2, cfg.tracking_gain_per_s
        wmax = cfg.yaw_rate_limit_rps
        look = np.asarray(cfg.look_at_m, float)
        p = self._p[self._n - 1].copy()
        yaw = float(self._yaw[self._n - 1])
        v = self._v
        for s in range(steps):
            t = (self._n + s) * _DT
            self._e += -self._e * (_DT / _TRACK_TAU_S) + a_s * noise[s]
            target, vplan = self._target(t)
            if target is None:
                vcmd = np.zeros(3)
            else:
                err = target - p
                err[:2] += self._e
                vcmd = vplan + k * err
                n = float(np.linalg.norm(vcmd))
                if n > vmax:
                    vcmd *= vmax / n
            dv = vcmd - v
            n = float(np.linalg.norm(dv))
            if n > amax * _DT:
                dv *= amax * _DT / n
            v = v + dv
            step = v * _DT
            q = p + step
            if self.bounds is not None:  # a wall stops the robot (the collision is reported)
                inside = np.clip(q, self.bounds[0], self.bounds[1])
                v = np.where(inside != q, 0.0, v)
                q = inside
            step = q - p
            p = q
            self.distance_m += float(np.linalg.norm(step))
            if cfg.look == "point":
                d = look[:2] - p[:2]
                want_yaw = math.atan2(d[1], d[0]) if np.hypot(*d) > 0.05 else yaw
            elif math.hypot(vplan[0], vplan[1]) > 0.05:
                # the plan's direction, not the measured velocity: the tracking error would
                # make the heading jitter
                want_yaw = math.atan2(vplan[1], vplan[0])
            else:
                want_yaw = yaw
            dy = (want_yaw - yaw + math.pi) % (2 * math.pi) - math.pi
            yaw += max(-wmax * _DT, min(wmax * _DT, dy))
            self._p[self._n + s] = p
            self._yaw[self._n + s] = yaw
        self._v = v
        self._n = want

    def poses(self, times_s: np.ndarray) -> np.ndarray:
        """(n,) times -> (n, 4, 4) ``T_world_camera`` (scene world), advancing as needed."""
        t = np.asarray(times_s, float).reshape(-1)
        if len(t) and t.max() > self.t_last_s:
            self.advance(float(t.max()))
        j = np.clip(t / _DT, 0.0, self._n - 1)
        i = np.floor(j).astype(int)
        i2 = np.minimum(i + 1, self._n - 1)
        f = (j - i)[:, None]
        p = (1 - f) * self._p[i] + f * self._p[i2]
        y0, y1 = self._yaw[i], self._yaw[i2]
        yaw = y0 + (j - i) * ((y1 - y0 + math.pi) % (2 * math.pi) - math.pi)
        out = np.empty((len(t), 4, 4))
        for n in range(len(t)):
            fwd = np.array([math.cos(yaw[n]), math.sin(yaw[n]), 0.0])
            out[n] = look_at(p[n], p[n] + fwd)
        return out


def sweep_path(
    lo_m: Any, hi_m: Any, z_m: float, lane_m: float, speed_mps: float, start_m: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A lawn-mower sweep over the box ``lo_m``..``hi_m`` (x, y; scene world) at height
    ``z_m``: lanes along x ``lane_m`` apart, from the corner nearest ``start_m`` (reached first
    in a straight line), at constant ``speed_mps``.

    Returns
    -------
    t_s (n,), position_m (n, 3), velocity_mps (n, 3)
        Sampled every 0.05 s.
    """
    lo, hi = np.asarray(lo_m, float), np.asarray(hi_m, float)
    if lane_m <= 0 or speed_mps <= 0:
        raise InputError(f"lane_m and speed_mps > 0 expected, got {lane_m}, {speed_mps}")
    ys = np.arange(lo[1], hi[1] + 1e-9, lane_m)
    pts = [np.asarray(start_m, float)[:3]]
    for j, y in enumerate(ys):
        xa, xb = (lo[0], hi[0]) if j % 2 == 0 else (hi[0], lo[0])
        pts += [np.array([xa, y, z_m]), np.array([xb, y, z_m])]
    pts = np.array(pts)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    t_end = cum[-1] / speed_mps
    t = np.arange(0.0, t_end + 0.05, 0.05)
    s = np.minimum(t * speed_mps, cum[-1])
    pos = np.stack([np.interp(s, cum, pts[:, a]) for a in range(3)], axis=1)
    j = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    d = np.diff(pts, axis=0)[j] / np.maximum(seg[j], 1e-12)[:, None]
    vel = d * speed_mps
    vel[s >= cum[-1]] = 0.0
    return t, pos, vel


class ActiveSource(SyntheticSource):
    """``synthetic:SEED`` with the camera driven by plans (module docstring).

    Parameters
    ----------
    seed : int
    config : CansConfig or SyntheticConfig, optional
    active : ActiveConfig, optional
        Motion, heading and duration (``frames = duration_s * rate_hz``).
    robot_radius_m : float
        Collisions: the camera inside an object, the table or a wall grown by this.
    width, height : int
    scene : Scene, optional
    """

    def __init__(
        self,
        seed: int = 0,
        config: Any = None,
        *,
        active: ActiveConfig | None = None,
        robot_radius_m: float = 0.2,
        width: int = 640,
        height: int = 480,
        scene: Scene | None = None,
    ) -> None:
        act = ActiveConfig() if active is None else active
        path = ActivePath(act, seed)
        super().__init__(seed, config, frames=1, width=width, height=height, scene=scene,
                         trajectory=path)  # fmt: skip
        self.n_frames = max(1, int(round(act.duration_s * self.config.rate_hz)))
        if not (np.isfinite(robot_radius_m) and robot_radius_m > 0):
            raise InputError(f"robot_radius_m: expected a number > 0, got {robot_radius_m!r}")
        self.active = act
        self.path = path
        lo, hi = np.array(self.scene.room_lo_m), np.array(self.scene.room_hi_m)
        path.bounds = (lo + 0.02, hi - 0.02)
        self.radius_m = float(robot_radius_m)
        where = scene_collision(self.scene, act.start_m, self.radius_m)
        if where:
            raise InputError(
                f"active.start_m {act.start_m}: the robot starts in collision ({where})"
            )
        self.collisions: list[dict[str, Any]] = []
        self.positions: list[np.ndarray] = []  # true camera position of every frame made
        self.last_frame: RGBDFrame | None = None
        self.fixed = False  # True: plans from follow() are ignored (a fixed sweep)

    def follow(self, stamp_s, t_s, position_m, velocity_mps, success) -> None:
        """Take the newest plan (run world), unless this source runs a fixed path."""
        if not self.fixed:
            self.path.follow(stamp_s, t_s, position_m, velocity_mps, success)

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth of the frames made so far (the rest is not decided yet)."""
        stamps = self.stamps_s[: len(self.positions)]
        return self.path.poses(stamps), stamps

    def handles(self) -> Iterator[FrameHandle]:
        """Per frame: drive the robot to the frame's time, check collisions, then the handle."""
        for k in range(self.n_frames):
            stamp = k / self.config.rate_hz
            self.path.advance(stamp)
            p = self.path.position_at(stamp)
            self.positions.append(p)
            hit = scene_collision(self.scene, p, self.radius_m)
            if hit:
                self.collisions.append(
                    {"frame": k, "stamp_s": round(stamp, 4), "position_m": p.round(4).tolist(),
                     "with": hit}
                )  # fmt: skip
            yield FrameHandle(k, stamp, self.imu_for_frame(k), functools.partial(self._make, k))

    def _make(self, k: int) -> RGBDFrame:
        f = self.frame(k)
        self.last_frame = f
        return f

    def report(self) -> dict[str, Any]:
        """Collisions, distance travelled and the path (scene world) so far."""
        P = np.array(self.positions) if self.positions else np.zeros((0, 3))
        return {
            "frames": len(self.positions),
            "collisions": len(self.collisions),
            "collision_frames": self.collisions[:100],
            "distance_m": round(float(self.path.distance_m), 4),
            "robot_radius_m": self.radius_m,
            "start_m": list(self.active.start_m),
            "final_position_m": P[-1].round(4).tolist() if len(P) else None,
        }


def mission_source(source: str, config: Any, mission: Any) -> ActiveSource | None:
    """The source a mission drives for ``SRC`` = ``synthetic[:SEED]``: an :class:`ActiveSource`
    with the mission's ``[active]`` settings and robot radius; None for any other source (a
    recording cannot be steered: the mission then only chooses goals).

    Raises
    ------
    InputError
        ``synthetic:SEED`` with a seed that is not an integer >= 0.
    """
    from cans.imaging.sources import parse_src

    spec = parse_src(source)
    if spec.scheme != "synthetic":
        return None
    try:
        seed = int(spec.arg) if spec.arg else 0
    except ValueError:
        raise InputError(f"{source!r}: expected synthetic:SEED with an integer SEED") from None
    return ActiveSource(seed, config, active=mission.active, robot_radius_m=mission.robot.radius_m)
