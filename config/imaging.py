"""Image-processing settings (thesis chapter III; defaults from Table V.1)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from cans.config.base import Section
from cans.config.metrics import AREA_CLASSES

__all__ = [
    "AREA_VARIABLES",
    "AreaConfig",
    "AreaRule",
    "ChannelConfig",
    "ChannelLimits",
    "ExtractionConfig",
    "MergeConfig",
    "ImagingConfig",
    "PredicateConfig",
    "SegmentationConfig",
    "SigmoidLevels",
    "SourceConfig",
    "SyntheticConfig",
]

#: Channel names the imaging package can produce (X Y Z in metres, camera frame; R G B and
#: L u v in 0..255 levels; the GIS metrics dimensionless or in 1/m).
#: The ten curvatures after Shary (1995) and Florinsky (2017), 1/m (cans.imaging.gis).
CURVATURE_NAMES = (
    "tangential_curvature",
    "planimetric_curvature",
    "profile_curvature",
    "unsphericity_curvature",
    "difference_curvature",
    "minimal_curvature",
    "maximal_curvature",
    "horizontal_excess_curvature",
    "vertical_excess_curvature",
    "mean_curvature",
)

CHANNEL_NAMES = (
    "X",
    "Y",
    "Z",
    "R",
    "G",
    "B",
    "L",
    "u",
    "v",
    "slope_azimuth_divergence",
    "slope_azimuth_convergence",
    "slope_azimuth_homogeneity",
    "surface_roughness",
    *CURVATURE_NAMES,
)

ChannelName = Literal[CHANNEL_NAMES]  # type: ignore[valid-type]


class SyntheticConfig(Section):
    """The synthetic RGB-D scene generator (cans.imaging.sources.synthetic; docs/synthetic.md)."""

    frames: int = Field(300, ge=1, le=1_000_000, description="Frames of a sequence (300 = 10 s)")
    rate_hz: int = Field(30, ge=1, le=1000, description="Frame rate, Hz")
    imu_rate_hz: int = Field(100, ge=1, le=10000, description="IMU sample rate, Hz")
    loop_period_s: float = Field(
        10.0, gt=0, le=3600, description="Time of one camera loop around the scene, seconds"
    )
    depth_noise: bool = Field(True, description="Apply the Kinect-like depth noise model")
    axial_sigma_m: tuple[float, float, float] = Field(
        (0.0012, 0.0019, 0.4),
        description="Axial noise sigma = a + b (z - z0)^2 metres (Nguyen et al. 2012): a, b, z0",
    )
    depth_min_m: float = Field(0.5, ge=0, description="Nearest valid depth, metres")
    depth_max_m: float = Field(4.5, gt=0, description="Farthest valid depth, metres")
    edge_jump_m: float = Field(
        0.05, gt=0, description="Depth jump to a 4-neighbour that marks a depth edge, metres"
    )
    edge_dropout: float = Field(
        0.6, ge=0, le=1, description="Probability that a depth-edge pixel is invalid"
    )
    random_dropout: float = Field(
        0.002, ge=0, le=1, description="Probability that any pixel's depth is invalid"
    )
    grazing_cos_min: float = Field(
        0.1, ge=0, lt=1, description="Depth invalid where cos(incidence angle) is below this"
    )
    colour_noise: float = Field(
        2.0, ge=0, le=50, description="Gaussian colour noise sigma, 8-bit levels"
    )
    colour_gain_sigma: float = Field(
        0.02,
        ge=0,
        le=0.5,
        description="Sigma of the log of a per-frame colour gain (auto exposure), 0 = none",
    )
    gyro_noise_density: float = Field(
        8.7e-5, ge=0, description="Gyro white noise density, rad/s/sqrt(Hz)"
    )
    accel_noise_density: float = Field(
        3.9e-3, ge=0, description="Accelerometer white noise density, m/s^2/sqrt(Hz)"
    )
    gyro_bias_sigma: float = Field(
        0.005, ge=0, description="Sigma of the constant gyro bias per axis, rad/s"
    )
    accel_bias_sigma: float = Field(
        0.05, ge=0, description="Sigma of the constant accelerometer bias per axis, m/s^2"
    )

    @model_validator(mode="after")
    def _range(self) -> SyntheticConfig:
        if self.depth_min_m >= self.depth_max_m:
            raise ValueError(
                f"depth_min_m ({self.depth_min_m}) must be below depth_max_m ({self.depth_max_m})"
            )
        return self


class SourceConfig(Section):
    """How RGB-D sources are read."""

    max_association_dt_s: float = Field(
        0.02, gt=0, le=1.0, description="Largest rgb-depth timestamp difference paired, seconds"
    )
    skip_bad: bool = Field(
        False, description="Skip (and count) unreadable frames instead of raising"
    )
    undistort: bool = Field(
        True, description="Undistort colour and depth where distortion coefficients are known"
    )
    oni_timeout_s: float = Field(
        1.0, gt=0, le=60, description="Wait for the next OpenNI frame at most this long, seconds"
    )
    synthetic: SyntheticConfig = Field(
        default_factory=SyntheticConfig, description="The synthetic scene generator"
    )


class SigmoidLevels(Section):
    """Sigmoid difference levels of one channel (eqs. 3.20–3.23), in the channel's own units."""

    noise: float = Field(gt=0, description="Difference mapped to 0.1 (noise level)")
    saturation: float = Field(gt=0, description="Difference mapped to 0.9 (saturation level)")
    range_L: float = Field(gt=0, description="Range L; L/2 is the midrange, S(L) = 1")

    @model_validator(mode="after")
    def _ordered(self) -> SigmoidLevels:
        if not self.noise < self.saturation < self.range_L:
            raise ValueError(
                f"expected noise < saturation < range_L, got {self.noise}, {self.saturation}, "
                f"{self.range_L}"
            )
        return self


def _default_sigmoid() -> dict[str, SigmoidLevels]:
    # Thesis section III.D and Table V.1: X Y Z noise 120 mm, saturation 400 mm, L 500 mm;
    # colour noise 30, saturation 150, L 180 levels. Channels here are in metres.
    xyz = SigmoidLevels(noise=0.12, saturation=0.4, range_L=0.5)
    rgb = SigmoidLevels(noise=30.0, saturation=150.0, range_L=180.0)
    return {"X": xyz, "Y": xyz, "Z": xyz, "R": rgb, "G": rgb, "B": rgb}


class SegmentationConfig(Section):
    """Segmentation method and its tuning (sections III.B–III.D)."""

    method: Literal["graph", "kmeans", "watershed", "olt"] = Field(
        "graph", description="Segmentation method (Table V.1: graph with the sigmoid difference)"
    )
    channels: list[ChannelName] = Field(  # type: ignore[valid-type]
        default_factory=lambda: ["X", "Y", "Z", "R", "G", "B"],
        min_length=1,
        description="Channels the segmenter compares",
    )
    weights: list[float] = Field(
        default_factory=lambda: [1.0] * 6,
        min_length=1,
        description="Channel weights W of eqs. 3.17/3.18, one per channel",
    )
    difference: Literal["sigmoid", "absolute"] = Field(
        "sigmoid", description="Edge difference: sigmoid (eq. 3.18) or absolute (eq. 3.17)"
    )
    sigmoid: dict[str, SigmoidLevels] = Field(
        default_factory=_default_sigmoid,
        description="Sigmoid noise/saturation/range levels per channel name",
    )
    sigma: float = Field(0.5, ge=0, le=10, description="Gaussian pre-smoothing sigma, pixels")
    k: float = Field(1.0, gt=0, description="Felzenszwalb threshold constant k")
    min_size: int = Field(50, ge=1, description="Smallest region kept, pixels")
    edge_order: Literal["quantised", "exact"] = Field(
        "quantised",
        description="graph: order of the edges; 'exact' sorts by the float32 weight, 'quantised' "
        "(faster) by a 17-bit logarithmic key, equal keys within 1.2e-4 of the weight",
    )
    connectivity: Literal[8, 4] = Field(
        4,
        description="graph: pixel grid, 4 (edges to the right and lower neighbours; default, "
        "faster at the same measured quality, docs/segmentation.md) or 8 (also the "
        "lower-right and lower-left ones, as in Felzenszwalb & Huttenlocher's experiments)",
    )
    kmeans_clusters: int = Field(50, ge=2, le=1000, description="k-means seed points")
    kmeans_attempts: int = Field(10, ge=1, le=100, description="k-means repetitions")
    watershed_channel: ChannelName = Field(  # type: ignore[valid-type]
        "Z", description="Channel the watershed floods"
    )
    watershed_marker_level: float = Field(
        0.05,
        ge=0,
        lt=1,
        description="Watershed markers: connected areas whose gradient magnitude is at most this "
        "fraction of the largest (0: the local minima of the gradient)",
    )
    olt_alpha: float = Field(-0.1, description="OLT threshold factor alpha of eq. 3.11")
    olt_threshold: float = Field(0.0036, ge=0, description="N-cut merge threshold (Table III.1)")
    olt_max_iterations: int = Field(10, ge=1, le=1000, description="N-cut merge iterations")
    olt_strength: Literal["gradient", "magnitude"] = Field(
        "gradient",
        description="OLT edge strength thresholded by eq. 3.11: the gradient magnitude of each "
        "channel (any metric) or the channel's own magnitude (for curvature channels)",
    )
    kmeans_max_iterations: int = Field(
        20, ge=1, le=1000, description="k-means iterations per attempt at most"
    )
    kmeans_epsilon: float = Field(
        1e-3, gt=0, description="k-means stops when centres move less (normalised channel units)"
    )
    kmeans_seed: int = Field(0, ge=0, description="Seed of OpenCV's RNG for k-means (determinism)")

    @model_validator(mode="after")
    def _weights_match(self) -> SegmentationConfig:
        if len(self.weights) != len(self.channels):
            raise ValueError(
                f"weights has {len(self.weights)} entries but channels has "
                f"{len(self.channels)}; give one weight per channel"
            )
        unknown = sorted(set(self.sigmoid) - set(CHANNEL_NAMES))
        if unknown:
            raise ValueError(f"sigmoid names unknown channels {unknown}")
        if self.difference == "sigmoid":
            missing = [c for c in self.channels if c not in self.sigmoid]
            if missing:
                raise ValueError(f"difference = 'sigmoid' needs sigmoid levels for {missing}")
        return self


class PredicateConfig(Section):
    """Predicates P1–P9 (eqs. 3.1–3.5 and 3.7–3.10; Table V.1)."""

    min_pixels: int = Field(230, ge=1, description="P1: more pixels than this")
    max_pixels: int = Field(8000, ge=1, description="P2: fewer pixels than this")
    max_invalid_fraction: float = Field(
        0.25, ge=0, le=1, description="P3: fewer invalid-depth pixels than this fraction"
    )
    max_distance_m: float = Field(2.0, gt=0, description="P4: centroid nearer than this, metres")
    min_distance_m: float = Field(0.2, ge=0, description="P5: centroid farther than this, metres")
    max_aspect_ratio: float = Field(13.0, gt=1, description="P6: major/secondary axis below this")
    max_axis_m: float = Field(0.3, gt=0, description="P7: major axis below this, metres")
    min_axis_m: float = Field(0.001, ge=0, description="P8: minor axis above this, metres")
    min_largest_axis_m: float = Field(0.02, ge=0, description="P9: major axis above this, metres")

    @model_validator(mode="after")
    def _ranges(self) -> PredicateConfig:
        if self.min_pixels >= self.max_pixels:
            raise ValueError(
                f"min_pixels ({self.min_pixels}) must be below max_pixels ({self.max_pixels})"
            )
        if self.min_distance_m >= self.max_distance_m:
            raise ValueError(
                f"min_distance_m ({self.min_distance_m}) must be below max_distance_m "
                f"({self.max_distance_m})"
            )
        return self


class ExtractionConfig(Section):
    """Ellipsoid and prism extraction (section III.A.5)."""

    point_exclusion: float = Field(
        0.25, ge=0, lt=1, description="Fraction of points farthest from the centroid excluded"
    )
    alpha: float = Field(
        1.75,
        gt=0,
        le=10,
        description="Axis magnitude = alpha x the RMS extent in the axis's region (1.75 recovers "
        "the semi-axes of surface samples within about 20 %)",
    )
    min_points: int = Field(4, ge=4, description="A region needs at least this many valid points")
    centroid_view_sigma: float = Field(
        0.3,
        ge=0,
        le=10,
        description="View dependence of an observed centroid: this times the largest semi-axis "
        "is added to its uncertainty (dimensionless)",
    )
    max_fit_points: int = Field(
        2000,
        ge=16,
        description="Ellipsoids are fitted to a regular subsample of at most this many points",
    )
    min_patch_points: int = Field(
        150,
        ge=4,
        description="A patch (segment failing P1-P5) becomes a prism from this many points",
    )
    max_patches: int = Field(
        40,
        ge=0,
        le=100000,
        description="At most this many patches per frame become prisms: the largest by pixel "
        "count (the planner's obstacles; bounds the work per frame)",
    )
    prism_fit: Literal["planes", "box"] = Field(
        "planes",
        description="How a patch becomes prisms: 'planes' = thin boxes on its planar parts "
        "(RANSAC, then principal axes of the inliers; surfaces stay as thin as they are), 'box' "
        "= one box on the principal axes of all its points spanning every point (fat for "
        "non-planar patches and stray points)",
    )
    prism_max_planes: int = Field(
        3, ge=1, le=8, description="At most this many planar parts (prisms) per patch"
    )
    prism_ransac_iterations: int = Field(
        32, ge=1, le=1000, description="RANSAC plane hypotheses per planar part"
    )
    prism_plane_sigmas: float = Field(
        3.0,
        gt=0,
        le=20,
        description="A point belongs to a plane within this many axial noise sigmas (at its depth)",
    )
    prism_plane_floor_m: float = Field(
        0.003,
        ge=0,
        le=0.5,
        description="Added to the inlier tolerance of a plane, metres (surface roughness)",
    )
    prism_noise_m: tuple[float, float, float] = Field(
        (0.0012, 0.0019, 0.4),
        description="Axial depth noise a + b (max(z, z0) - z0)^2 metres assumed for plane "
        "inliers and taken out of a prism's thickness: a, b (1/m), z0 (Nguyen et al. 2012)",
    )
    prism_quantile: float = Field(
        0.01,
        ge=0,
        lt=0.25,
        description="In-plane extents span the q .. 1-q quantiles of the inliers (robust to "
        "stray points), scaled by 1 / (1 - 2q) (the span of uniform samples)",
    )
    prism_min_half_m: float = Field(
        0.005, ge=0, le=0.5, description="Smallest half thickness of a prism, metres"
    )
    invalid_radius_px: int = Field(
        1,
        ge=0,
        le=50,
        description="Invalid-depth pixels within this many pixels of a segment count toward its "
        "invalid pixels (predicate P3); the segmenters leave invalid pixels unlabelled",
    )


class MergeConfig(Section):
    """Optional merging of adjacent segments of equal chromaticity (cans.imaging.merge)."""

    enabled: bool = Field(
        True,
        description="Merge adjacent segments whose mean rg-chromaticity agrees across continuous "
        "depth, after segmentation (joins the differently shaded faces of an object)",
    )
    max_chroma_distance: float = Field(
        0.02, gt=0, le=1, description="Largest distance of mean (r, g) chromaticities merged"
    )
    max_depth_step_m: float = Field(
        0.02, gt=0, description="Largest depth step across a contact pixel pair, metres"
    )
    min_contact: int = Field(3, ge=1, description="Contact pixel pairs a merge needs")
    min_level: float = Field(
        20.0, ge=0, le=255, description="Smallest mean (R+G+B)/3 of a segment that may merge"
    )


class ChannelLimits(Section):
    """Saturation and noise limits of one channel, in the channel's own units.

    Values are clipped to ``[lo, hi]`` (saturation); values whose magnitude is at most ``noise``
    are set to 0 (a dead band for noise around zero). Clipping keeps the heavy tails of the
    curvatures (which grow as 1/slope near flat points) from dominating channel statistics.
    """

    lo: float = Field(-1e30, description="Values below this are clipped to it (channel units)")
    hi: float = Field(1e30, description="Values above this are clipped to it (channel units)")
    noise: float = Field(0.0, ge=0, description="|value| <= noise is set to 0 (channel units)")

    @model_validator(mode="after")
    def _ordered(self) -> ChannelLimits:
        if not self.lo < self.hi:
            raise ValueError(f"expected lo < hi, got lo={self.lo}, hi={self.hi}")
        return self


#: Channels in 1/m that the default limits clip to +-100 1/m (a radius of 1 cm).
_CURVATURE_CHANNELS = ("slope_azimuth_divergence", *CURVATURE_NAMES)


def _default_limits() -> dict[str, ChannelLimits]:
    return {name: ChannelLimits(lo=-100.0, hi=100.0) for name in _CURVATURE_CHANNELS}


class ChannelConfig(Section):
    """How channels are computed from a frame (section III.A.2; cans.imaging.channels, docs/gis.md)."""

    depth_min_m: float = Field(
        0.0, ge=0, description="Depth below this is treated as invalid, metres"
    )
    depth_max_m: float = Field(
        10.0, gt=0, description="Depth above this is treated as invalid, metres"
    )
    gis_decimation: int = Field(
        2,
        ge=1,
        le=8,
        description="The GIS metrics are computed on every n-th row and column and each value "
        "is repeated over its n x n block (1 = full resolution; 2 quarters the cost)",
    )
    gis_step_px: int = Field(
        1,
        ge=1,
        le=16,
        description="Spacing of the 3x3 GIS stencil in pixels of the decimated grid (neighbours "
        "at +-step rows/columns; full-resolution spacing = step x gis_decimation)",
    )
    gis_smoothing_px: float = Field(
        2.0,
        ge=0,
        le=20,
        description="Gaussian sigma of the mask-normalised depth smoothing before the GIS "
        "derivatives, pixels of the decimated grid (0 = none)",
    )
    gis_max_depth_step: float = Field(
        0.05,
        gt=0,
        description="A stencil neighbour whose raw depth differs from the centre's by more than "
        "this fraction of the centre depth per pixel of offset marks a depth edge: the GIS "
        "metrics there are invalid (dimensionless)",
    )
    limits: dict[ChannelName, ChannelLimits] = Field(  # type: ignore[valid-type]
        default_factory=_default_limits,
        description="Saturation (clip) and noise (dead band) limits per channel name",
    )

    @model_validator(mode="after")
    def _range(self) -> ChannelConfig:
        if self.depth_min_m >= self.depth_max_m:
            raise ValueError(
                f"depth_min_m ({self.depth_min_m}) must be below depth_max_m ({self.depth_max_m})"
            )
        return self


#: What an area rule may test besides the area's GIS metric means (imaging.gis_metrics):
#: ``tilt_deg``, the angle between the area's normal and the world's up (+z), degrees;
#: ``a`` and ``b``, its half extents, and ``c``, its half thickness (the RMS distance of its
#: points from its plane), metres; ``thinness``, ``c / b`` (dimensionless).
AREA_VARIABLES = ("tilt_deg", "a", "b", "c", "thinness")


class AreaRule(Section):
    """One classification rule of areas of interest: every range must hold (docs/gis.md).

    ``ranges`` maps a variable (one of :data:`AREA_VARIABLES` or a GIS metric of
    ``imaging.gis_metrics``) to ``[lo, hi]``, inclusive; the mean of a GIS metric over the area
    is what is tested."""

    area_class: str = Field(description="Class given to an area every range of this rule holds for")
    ranges: dict[str, tuple[float, float]] = Field(
        min_length=1, description="Variable -> [lo, hi], inclusive (units of the variable)"
    )

    @model_validator(mode="after")
    def _ordered(self) -> AreaRule:
        bad = sorted(set(self.ranges) - set(AREA_VARIABLES) - set(CHANNEL_NAMES[9:]))
        if bad:
            raise ValueError(
                f"ranges: unknown variables {bad}; known: {', '.join(AREA_VARIABLES)} and the "
                "GIS metrics of imaging.gis_metrics"
            )
        for name, (lo, hi) in self.ranges.items():
            if not lo <= hi:
                raise ValueError(f"ranges.{name}: expected lo <= hi, got [{lo}, {hi}]")
        return self


def _default_area_rules() -> list[AreaRule]:
    # measured on the synthetic room (docs/gis.md "Areas of interest", docs/decisions.md): the
    # first rule that holds gives the class
    return [
        AreaRule(area_class="edge", ranges={"slope_azimuth_homogeneity": (0.0, 0.6)}),
        AreaRule(area_class="rough", ranges={"thinness": (0.04, 1e9), "c": (0.008, 1e9)}),
        AreaRule(area_class="flat", ranges={"tilt_deg": (0.0, 15.0)}),
        AreaRule(area_class="steep", ranges={"tilt_deg": (60.0, 180.0)}),
    ]


class AreaConfig(Section):
    """Areas of interest: surface regions classified from the GIS channels (cans.imaging.areas).

    Each frame, the depth is reduced to a grid of ``cell_px`` blocks; neighbouring blocks
    whose normals agree within ``max_normal_angle_deg`` and whose points lie within
    ``max_plane_step_m`` (plus ``plane_step_rel`` x depth) of each other's plane join one
    region; a region of at least ``min_cells`` blocks becomes an ``area`` feature (centroid,
    half extents, half thickness, orientation, GIS means), classified in the world frame by the
    first rule that holds (no rule: not stored). The class is the store metric
    ``area_class``: its index in ``classes``."""

    enabled: bool = Field(True, description="Extract areas of interest every frame")
    classes: list[str] = Field(
        default_factory=lambda: list(AREA_CLASSES),
        min_length=1,
        description="Area class names; a class's code (store metric area_class) is its index",
    )
    rules: list[AreaRule] = Field(
        default_factory=_default_area_rules,
        description="Classification rules, tried in order; the first that holds gives the class",
    )
    cell_px: int = Field(8, ge=2, le=64, description="Block size of the area grid, pixels")
    min_valid_fraction: float = Field(
        0.75, gt=0, le=1, description="A block needs this fraction of pixels with valid depth"
    )
    max_normal_angle_deg: float = Field(
        12.0, gt=0, lt=90, description="Largest angle between the normals of joined blocks, degrees"
    )
    max_plane_step_m: float = Field(
        0.01, ge=0, description="Largest distance of a block from its neighbour's plane, metres"
    )
    plane_step_rel: float = Field(
        0.01, ge=0, le=1, description="... plus this fraction of the depth (dimensionless)"
    )
    min_cells: int = Field(24, ge=3, description="Smallest region kept as an area, blocks")
    planar_fraction: float = Field(
        0.8,
        gt=0,
        le=1,
        description="A region with this fraction of its blocks within twice the join "
        "tolerance of its plane is planar: its blocks off the plane are left out",
    )
    max_areas: int = Field(
        12, ge=0, le=1000, description="At most this many areas per frame (the largest)"
    )
    centroid_view_sigma: float = Field(
        1.0,
        ge=0,
        le=10,
        description="The visible part of a surface changes with the view: this times the larger "
        "half extent is added to an area's centroid uncertainty (and to its extents') "
        "(dimensionless)",
    )
    search_reach_m: float = Field(
        1.5,
        ge=0,
        le=100,
        description="... plus this, metres: the search range of an observed area reaches the "
        "centre of a mapped area this much larger (its part of the surface is then confirmed "
        "by kvdb.area_max_angle_deg and area_max_offset_m)",
    )

    @model_validator(mode="after")
    def _rules_known(self) -> AreaConfig:
        dup = sorted({c for c in self.classes if self.classes.count(c) > 1})
        if dup:
            raise ValueError(f"classes: duplicate names {dup}")
        for k, rule in enumerate(self.rules):
            if rule.area_class not in self.classes:
                raise ValueError(
                    f"rules[{k}].area_class: unknown class {rule.area_class!r}; known: "
                    f"{', '.join(self.classes)}"
                )
        return self

    def code(self, name: str) -> int:
        """The ``area_class`` code of class ``name`` (:class:`ValueError` naming the known ones)."""
        if name not in self.classes:
            raise ValueError(f"unknown area class {name!r}; known: {', '.join(self.classes)}")
        return self.classes.index(name)


class ImagingConfig(Section):
    """Everything the imaging package is tuned by."""

    sources: SourceConfig = Field(default_factory=SourceConfig)
    segmentation: SegmentationConfig = Field(default_factory=SegmentationConfig)
    predicates: PredicateConfig = Field(default_factory=PredicateConfig)
    extraction: ExtractionConfig = Field(default_factory=ExtractionConfig)
    merge: MergeConfig = Field(
        default_factory=MergeConfig, description="Chromaticity merging of adjacent segments"
    )
    channels: ChannelConfig = Field(
        default_factory=ChannelConfig,
        description="Channel computation: depth range, GIS stencil, limits",
    )
    gis_metrics: list[ChannelName] = Field(  # type: ignore[valid-type]
        default_factory=lambda: [
            "slope_azimuth_divergence",
            "slope_azimuth_convergence",
            "slope_azimuth_homogeneity",
            "surface_roughness",
        ],
        description="GIS metrics computed per frame (Table III.4 uses these four)",
    )
    areas: AreaConfig = Field(
        default_factory=AreaConfig, description="Areas of interest (docs/gis.md)"
    )

    @model_validator(mode="after")
    def _area_rules_name_known_variables(self) -> ImagingConfig:
        # rules given in the configuration may only name GIS metrics that are computed; the
        # default rules are checked against every GIS channel (AreaRule), and one naming a
        # metric imaging.gis_metrics leaves out never holds (cans.imaging.areas)
        if self.areas.rules == _default_area_rules():
            return self
        known = (*AREA_VARIABLES, *self.gis_metrics)
        for k, rule in enumerate(self.areas.rules):
            bad = sorted(set(rule.ranges) - set(known))
            if bad:
                raise ValueError(
                    f"areas.rules[{k}].ranges: unknown variables {bad}; known: "
                    f"{', '.join(known)} (a GIS metric must be in imaging.gis_metrics)"
                )
        return self
