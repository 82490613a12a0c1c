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
    constant_velocity_time_constant_s: float = Field(
        0.0,
        ge=0,
        description="Without odometry or gyro, the velocity and rate decay toward zero with "
        "this time constant, seconds (0 = constant velocity; docs/slam.md)",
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
    imu_fusion: bool = Field(
        False,
        description="Where the source has a gyro, the IMU drives the prediction and the visual "
        "odometry is a relative-pose measurement (slam/imu.py, InertialUKF); else the "
        "odometry is the process input (PoseUKF). Measured in docs/slam.md ('IMU in the filter')",
    )
    imu_use_accelerometer: bool = Field(
        True,
        description="With imu_fusion: integrate the accelerometer (camera-frame specific force); "
        "false = constant velocity between odometry updates",
    )
    imu_gyro_noise_density: float = Field(
        1.7e-4,
        gt=0,
        description="Gyro white noise, rad/s/sqrt(Hz) (2x the MPU-6050 datasheet's 8.7e-5)",
    )
    imu_accel_noise_density: float = Field(
        7.8e-3,
        gt=0,
        description="Accelerometer white noise, m/s^2/sqrt(Hz) (2x the MPU-6050's 3.9e-3)",
    )
    imu_gyro_bias_walk: float = Field(
        1e-5, ge=0, description="Gyro bias random walk, rad/s/sqrt(s)"
    )
    imu_accel_bias_walk: float = Field(
        1e-4, ge=0, description="Accelerometer bias random walk, m/s^2/sqrt(s)"
    )
    imu_gyro_bias_sigma_rps: float = Field(
        0.01, gt=0, description="Initial gyro bias standard deviation per axis, rad/s"
    )
    imu_accel_bias_sigma_mps2: float = Field(
        0.1, gt=0, description="Initial accelerometer bias standard deviation per axis, m/s^2"
    )
    imu_initial_tilt_sigma_rad: float = Field(
        0.05,
        gt=0,
        description="Initial roll/pitch standard deviation (the world is levelled with the first "
        "accelerometer samples, which a moving camera biases), rad",
    )
    imu_initial_speed_sigma_mps: float = Field(
        1.0, gt=0, description="Initial velocity standard deviation per axis, m/s"
    )
    imu_no_accel_sigma_mps2: float = Field(
        2.0,
        gt=0,
        description="Without accelerometer samples: white acceleration assumed, m/s^2/sqrt(Hz)",
    )
    odometry_covariance_scale: float = Field(
        30.0,
        gt=0,
        description="With imu_fusion: the odometry increment's covariance is this times the "
        "inverse of its Gauss-Newton information. That inverse is consistent frame by frame "
        "(NEES/dof 0.6 on synthetic:3) but the increments' errors are correlated over frames "
        "(landmarks carry them); 30 was the best of 1, 10, 30, 100, 300 on synthetic:3 and 4 "
        "(docs/slam.md)",
    )
    odometry_sigma_floor_m: float = Field(
        2e-4, ge=0, description="Added to the odometry increment's translation sigma, m"
    )
    odometry_sigma_floor_rad: float = Field(
        2e-4, ge=0, description="Added to the odometry increment's rotation sigma, rad"
    )
    odometry_gate_probability: float = Field(
        0.9999,
        gt=0,
        lt=1,
        description="With imu_fusion: chi-square probability (6 dof) of the gate that rejects "
        "an odometry increment disagreeing with the IMU prediction",
    )
    relocalise_on_resume: bool = Field(
        True,
        description="A run that starts on a stored map (--resume) places its first frames in "
        "that map by place recognition (slam/place.py) before it writes to the map; the "
        "trajectory lines held meanwhile are moved into the map's frame",
    )
    relocalise_within_frames: int = Field(
        30,
        ge=1,
        description="Frames (with features) to try relocalising; then the run says so and goes "
        "on in a new frame from its initial pose (never a guessed pose in the old map's)",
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
