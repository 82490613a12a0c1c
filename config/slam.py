"""SLAM settings (thesis section V.A; Q and R from Table V.1)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from cans.config.base import Section

__all__ = ["SlamConfig"]


class SlamConfig(Section):
    """UKF process (Q) and observation (R) variances and data association."""

    motion: Literal["auto", "imu", "odometry", "constant_velocity"] = Field(
        "auto",
        description="Motion input: IMU, visual odometry, constant velocity, or the best available",
    )
    odometry_motion_prior_m: float = Field(
        0.0007,
        ge=0,
        le=0.1,
        description="Visual odometry: sigma of a frame's displacement from the constant-velocity "
        "prediction, metres (0.7 mm per frame at 30 Hz is about 0.6 m/s^2 of acceleration; "
        "0 = no prior; docs/odometry.md)",
    )
    q_position: float = Field(4.1e-8, gt=0, description="Q: position variance per step, m^2")
    q_velocity: list[float] = Field(
        default_factory=lambda: [1.2e-3, 1.2e-3, 1.225e-6],
        min_length=3,
        max_length=3,
        description="Q: velocity variances vx vy vz per step, (m/s)^2",
    )
    q_attitude: float = Field(3.6e-6, gt=0, description="Q: attitude variance per step, rad^2")
    q_rate: float = Field(1.6e-1, gt=0, description="Q: angular-rate variance per step, (rad/s)^2")
    r_position: float = Field(4.1e-3, gt=0, description="R: feature centroid variance, m^2")
    r_axes: list[float] = Field(
        default_factory=lambda: [6.4e-4, 6.4e-4, 6.4e-7],
        min_length=3,
        max_length=3,
        description="R: axis magnitude variances, m^2",
    )
    r_attitude: float = Field(3.6e-7, gt=0, description="R: attitude variance, rad^2")
    r_rate: float = Field(6.4e-5, gt=0, description="R: angular-rate variance, (rad/s)^2")
    gate_probability: float = Field(
        0.997, gt=0, lt=1, description="Innovation gate: chi-square probability of a match"
    )
    initial_attitude: Literal["camera", "gravity"] = Field(
        "camera",
        description="World frame of a run: 'camera' = the first camera frame turned z-up "
        "assuming a level camera (x forward, y left, z up); 'gravity' = levelled with the "
        "first frame's accelerometer samples (camera-frame specific force)",
    )
    update_map_features: bool = Field(
        False,
        description="Correct the pose with the centroids of matched map ellipsoids. Off by "
        "default: measured on the 300-frame synthetic loop, the view-dependent bias of observed "
        "centroids (a camera sees an object's near side) costs more than it corrects (ATE "
        "0.64 cm without, 3.4-6.6 cm with; docs/slam.md)",
    )
    max_update_features: int = Field(
        30, ge=1, le=1000, description="At most this many matched ellipsoids per UKF update"
    )
    merge_reach: float = Field(
        1.0,
        ge=0,
        description="dbutil merges confirmed ellipsoids closer than this many largest semi-axes "
        "with the same colour (0 = never)",
    )
    merge_colour_tol: float = Field(
        25.0, ge=0, description="Largest colour-mean difference of merged ellipsoids, levels"
    )
    carve_radius_m: float = Field(
        0.1,
        ge=0,
        le=2.0,
        description="dbutil keeps a ball of this radius about every camera position out of the "
        "map: a feature reaching into it is cut back or removed (the space the camera went "
        "through is free; 0 = off), metres",
    )
    prune_after_s: float = Field(
        2.0,
        ge=0,
        description="dbutil removes map features seen only once and not for this long, seconds",
    )
