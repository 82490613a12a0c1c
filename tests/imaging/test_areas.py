"""Areas of interest (cans.imaging.areas): rules strict in the config, classification against
closed forms, extraction against an analytic plane and the synthetic room's known surfaces."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.spatial.transform import Rotation

from cans.config import CansConfig, ConfigError, InputError, load_config
from cans.config.imaging import AreaConfig, AreaRule, ImagingConfig
from cans.config.metrics import STORE_DEFAULT
from cans.imaging.areas import area_variables, classify_areas, extract_areas
from cans.imaging.channels import compute_channels
from cans.imaging.evaluation.areas import scene_surfaces
from cans.imaging.frames import Intrinsics, RGBDFrame
from cans.imaging.pipeline import ImagingPipeline
from cans.imaging.sources.synthetic import SyntheticSource

M = list(STORE_DEFAULT)
J = {n: j for j, n in enumerate(M)}


def _row(tilt_deg: float, b: float = 0.5, c: float = 0.002, **means: float) -> np.ndarray:
    v = np.zeros(len(M))
    v[J["a"]], v[J["b"]], v[J["c"]] = 1.0, b, c
    # the normal (third axis) tilted by tilt_deg from +z about x
    v[[J["qx"], J["qy"], J["qz"], J["qw"]]] = Rotation.from_euler(
        "x", tilt_deg, degrees=True
    ).as_quat()
    v[J["slope_azimuth_homogeneity"]] = 1.0
    for k, x in means.items():
        v[J[k]] = x
    v[J["area_class"]] = np.nan
    return v


def test_rules_are_validated_with_the_config_strictness(tmp_path):
    with pytest.raises(ValidationError, match="unknown class 'shiny'"):
        AreaConfig(rules=[AreaRule(area_class="shiny", ranges={"tilt_deg": (0, 10)})])
    with pytest.raises(ValidationError, match="unknown variables \\['slope'\\]"):
        AreaRule(area_class="flat", ranges={"slope": (0, 10)})
    with pytest.raises(ValidationError, match="lo <= hi"):
        AreaRule(area_class="flat", ranges={"tilt_deg": (10, 0)})
    with pytest.raises(ValidationError, match="duplicate"):
        AreaConfig(classes=["flat", "flat"])
    with pytest.raises(ValidationError, match="Extra inputs"):
        AreaRule(area_class="flat", ranges={"tilt_deg": (0, 1)}, colour="red")
    # a rule given in the configuration may only name GIS metrics that are computed
    bad = tmp_path / "bad.toml"
    bad.write_text(
        '[[imaging.areas.rules]]\narea_class = "edge"\n'
        "[imaging.areas.rules.ranges]\nmean_curvature = [5, 1000]\n"
    )
    with pytest.raises(ConfigError, match="must be in imaging.gis_metrics"):
        load_config(bad, [], env={})
    with pytest.raises(ConfigError, match="areas.classes"):
        load_config(None, ["imaging.areas.classes=[]"], env={})
    good = tmp_path / "good.toml"
    good.write_text(
        '[[imaging.areas.rules]]\narea_class = "steep"\n'
        "[imaging.areas.rules.ranges]\ntilt_deg = [45, 90]\n"
    )
    ok = load_config(good, [], env={})
    assert ok.imaging.areas.rules[0].area_class == "steep"
    assert ok.imaging.areas.rules[0].ranges == {"tilt_deg": (45.0, 90.0)}
    assert ImagingConfig().areas.code("steep") == 2
    with pytest.raises(ValueError, match="unknown area class 'wet'"):
        ImagingConfig().areas.code("wet")


def test_classification_follows_the_first_rule_that_holds():
    rows = np.array([
        _row(0.0),  # horizontal plane: flat
        _row(14.0),  # within 15 degrees: flat
        _row(30.0),  # neither flat nor steep: no class
        _row(90.0),  # vertical: steep
        _row(120.0),  # a normal pointing down-ish: 60 degrees from the vertical axis: steep? no
        _row(0.0, b=0.1, c=0.01),  # thick for its size (c / b = 0.1): rough, before flat
        _row(90.0, slope_azimuth_homogeneity=0.3),  # azimuths disagree: edge, the first rule
    ])  # fmt: skip
    kinds = ["area"] * len(rows)
    out = classify_areas(rows, kinds, M)
    code = out[:, J["area_class"]]
    # tilt of the fifth: the normal at 120 degrees is 60 degrees from the vertical axis
    assert np.allclose(area_variables(rows, M)["tilt_deg"], [0, 14, 30, 90, 60, 0, 90])
    assert code[0] == 0 and code[1] == 0 and np.isnan(code[2]) and code[3] == 2
    assert code[4] == 2 and code[5] == 1 and code[6] == 3
    # other kinds keep their row; the input is not changed
    e = rows[:1].copy()
    e[0, J["area_class"]] = -1.0
    assert classify_areas(e, ["ellipsoid"], M)[0, J["area_class"]] == -1.0
    assert np.isnan(rows[:, J["area_class"]]).all()
    with pytest.raises(InputError, match="area_class"):
        classify_areas(rows[:, :-1], kinds, M[:-1])
    with pytest.raises(InputError, match="kinds"):
        classify_areas(rows, kinds[:-1], M)


def _plane_frame(depth: float = 2.0, w: int = 160, h: int = 120, f: float = 100.0):
    intr = Intrinsics(fx=f, fy=f, cx=(w - 1) / 2, cy=(h - 1) / 2, width=w, height=h)
    rgb = np.full((h, w, 3), 120, np.uint8)
    return RGBDFrame(0, 0.0, rgb, np.full((h, w), depth, np.float32), intr)


def test_a_plane_facing_the_camera_is_one_area_of_its_closed_form_size():
    z, w, h, f = 2.0, 160, 120, 100.0
    frame = _plane_frame(z, w, h, f)
    p = ImagingPipeline()
    ch = compute_channels(frame, p.channel_names, p.config.channels)
    areas = extract_areas(ch, p.feature_channels, p.config.areas, focal_px=f)
    assert len(areas) == 1
    a = areas[0]
    assert a.kind == "area" and a.n_pixels > 0
    # the valid blocks: all but the border ring (normals need 4 neighbours), each block
    # 8 px: the area spans the inner (w/8 - 2) x (h/8 - 2) blocks
    cell = p.config.areas.cell_px
    half_x = (w // cell - 2) * cell / 2 * z / f
    half_y = (h // cell - 2) * cell / 2 * z / f
    assert np.allclose(a.axes_m[:2], [half_x, half_y], atol=0.01)
    assert a.axes_m[2] == pytest.approx(0.002)  # the floor of the thickness
    assert np.allclose(a.centroid_m, [0.0, 0.0, z], atol=0.01)
    normal = Rotation.from_quat(a.quat_xyzw).as_matrix()[:, 2]
    assert normal == pytest.approx([0, 0, -1], abs=1e-6)  # towards the camera
    assert {"R", "surface_roughness"} <= set(a.means)
    assert a.means["R"] == pytest.approx(120.0)
    assert a.sigmas["area_class"] == 0.0 and "x" in a.sigmas
    # off: nothing
    off = AreaConfig(enabled=False)
    assert extract_areas(ch, p.feature_channels, off, focal_px=f) == []


def test_bad_input_is_refused():
    frame = _plane_frame()
    p = ImagingPipeline()
    ch = compute_channels(frame, p.channel_names, p.config.channels)
    with pytest.raises(InputError, match="channels: expected Channels"):
        extract_areas(np.zeros((4, 4, 3)), focal_px=100.0)
    with pytest.raises(InputError, match="lack \\['mean_curvature'\\]"):
        extract_areas(ch, ["mean_curvature"], focal_px=100.0)
    for bad in (0.0, -1.0, float("nan"), True, "100"):
        with pytest.raises(InputError, match="focal_px"):
            extract_areas(ch, focal_px=bad)
    with pytest.raises(InputError, match="config"):
        extract_areas(ch, config=CansConfig(), focal_px=100.0)


def _world_rows(frame, areas):
    T = frame.T_world_camera_gt
    rows = np.array([a.metric_values(M) for a in areas])
    rows[:, 0:3] = rows[:, 0:3] @ T[:3, :3].T + T[:3, 3]
    R = Rotation.from_matrix(T[:3, :3])
    rows[:, 6:10] = (R * Rotation.from_quat(rows[:, 6:10])).as_quat()
    return classify_areas(rows, ["area"] * len(rows), M)


@pytest.mark.parametrize("k", [0, 100, 200])
def test_the_synthetic_rooms_surfaces_are_areas_of_their_class(k):
    src = SyntheticSource(0)
    frame = src.frame(k)
    p = ImagingPipeline()
    ch = compute_channels(frame, p.channel_names, p.config.channels)
    areas = extract_areas(ch, p.feature_channels, p.config.areas, focal_px=frame.intrinsics.fx)
    rows = _world_rows(frame, areas)
    classes = p.config.areas.classes
    found = {}
    for s in scene_surfaces(src.scene):
        for v, a in zip(rows, areas, strict=True):
            n = Rotation.from_quat(v[6:10]).as_matrix()[:, 2]
            d = (v[:3] - s.centre_m) @ s.axes
            if abs(d[2]) > 0.03 or abs(n @ s.axes[:, 2]) < np.cos(np.radians(10)):
                continue
            if np.any(np.abs(d[:2]) > s.half_m + 0.05) or v[J["b"]] < 0.15:
                continue  # on another surface, or a sliver
            # the class of the surface, the centroid on it, the extent within it
            assert classes[int(v[J["area_class"]])] == s.area_class, (s.name, k)
            assert v[J["a"]] <= max(s.half_m) + 0.1 and v[J["b"]] <= min(s.half_m) + 0.1
            assert a.axes_m[2] < 0.01
            found.setdefault(s.name, 0)
            found[s.name] += 1
    # each view sees the floor, the table top and at least one wall
    assert "floor" in found and "table_top" in found
    assert any(name.startswith("wall") for name in found)
