"""The project's synthetic RGB-D world (``synthetic[:SEED]``): scene, trajectories, renderer.

:mod:`~cans.imaging.sources.synthetic.scene` describes the world and its camera and holds the
source; ``_render`` (the ray caster and noise kernels) and ``_rng`` (numpy's PCG64 draws inside
numba) are its private kernels. ``docs/synthetic.md`` gives the numbers.
"""

from cans.imaging.sources.synthetic.scene import (
    GRAVITY_M_S2,
    OrbitTrajectory,
    Scene,
    SceneObject,
    StaticTrajectory,
    SyntheticSource,
    Trajectory,
    View,
    ideal_imu,
    kinect_depth_noise,
    look_at,
    object_pixels,
    render_view,
    synthetic_intrinsics,
)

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
