"""The synthetic RGB-D generator against closed forms, its own ground truth and its noise model."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cans.config import CansConfig
from cans.config.errors import InputError
from cans.config.imaging import SyntheticConfig
from cans.imaging.frames import RGBDFrame
from cans.imaging.sources.synthetic import (
    GRAVITY_M_S2,
    OrbitTrajectory,
    Scene,
    SceneObject,
    StaticTrajectory,
    SyntheticSource,
    kinect_depth_noise,
    look_at,
    object_pixels,
    render_view,
    synthetic_intrinsics,
)

W, H = 160, 120  # small frames keep the tests fast; intrinsics scale with them


def _sigma(z: float) -> float:
    """Nguyen et al. (2012) axial noise, the model the generator claims to follow."""
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


def _backproject(frame: RGBDFrame, mask: np.ndarray) -> np.ndarray:
    """World points (n, 3) of the pixels in ``mask`` (independent of the generator's code)."""
    K = frame.intrinsics
    v, u = np.nonzero(mask)
    z = frame.depth_m[v, u].astype(np.float64)
    pc = np.column_stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z])
    T = frame.T_world_camera_gt
    return pc @ T[:3, :3].T + T[:3, 3]


def _wall_source(distance_m: float, **kw) -> SyntheticSource:
    """An empty room, the camera 1.5 m high looking straight at the wall x = 3 from ``distance_m``.

    The room is made 7 m tall so that the wall fills the view even from 4.7 m.
    """
    eye = np.array([3.0 - distance_m, 0.0, 1.5])
    traj = StaticTrajectory(look_at(eye, eye + [1.0, 0.0, 0.0]))
    scene = Scene(table=False, room_lo_m=(-3.0, -3.0, -2.0), room_hi_m=(3.0, 3.0, 5.0))
    return SyntheticSource(0, frames=3, width=W, height=H, scene=scene, trajectory=traj, **kw)


def _sample_inside(o: SceneObject, n: int) -> np.ndarray:
    """``n`` world points inside object ``o`` (rejection sampling in its own frame)."""
    rng = np.random.default_rng(o.id)
    local = rng.uniform(-1.0, 1.0, size=(4 * n, 3))
    if o.kind == "ellipsoid":
        local = local[np.einsum("ij,ij->i", local, local) <= 1.0]
    local = local[:n] * o.axes_m
    return local @ o.rotation.T + o.centre_m


def _frame_hash(f: RGBDFrame) -> str:
    h = hashlib.sha256()
    for a in (f.rgb, f.depth_m, f.labels_gt, f.imu, f.T_world_camera_gt):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------- camera, frames, determinism


def test_intrinsics_default_and_scaled():
    src = SyntheticSource(0, frames=1)
    K = src.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (525.0, 525.0, 319.5, 239.5, 640, 480)
    assert K.depth_scale == 5000.0 and K.distortion == ()
    k2 = synthetic_intrinsics(320, 240)
    # The same field of view: the image edges map to the same ray angles.
    assert k2.fx == 262.5 and k2.cx == 159.5 and k2.cy == 119.5
    assert (0 - 0.5 - k2.cx) / k2.fx == pytest.approx((0 - 0.5 - K.cx) / K.fx)


def test_frame_contents_and_types():
    src = SyntheticSource(1, frames=5, width=W, height=H)
    assert len(src) == 5
    frames = list(src)
    assert [f.index for f in frames] == list(range(5))
    assert [f.stamp_s for f in frames] == pytest.approx([k / 30 for k in range(5)])
    f = frames[2]
    assert f.rgb.dtype == np.uint8 and f.rgb.shape == (H, W, 3)
    assert f.depth_m.dtype == np.float32 and f.depth_m.shape == (H, W)
    assert f.labels_gt.dtype == np.int32 and f.labels_gt.min() >= -1
    assert f.labels_gt.max() < len(src.objects)
    assert 0.6 < f.valid_depth_fraction < 1.0
    np.testing.assert_allclose(f.T_world_camera_gt, src.trajectory()[0][2])
    np.testing.assert_allclose(src.camera_path.poses(np.array([2 / 30]))[0], f.T_world_camera_gt)
    assert f.imu.shape[1] == 7 and f.imu.shape[0] in (3, 4)


def test_deterministic_by_seed_and_random_access():
    a = SyntheticSource(3, frames=8, width=W, height=H)
    b = SyntheticSource(3, frames=8, width=W, height=H)
    fa = list(a)  # sequential
    fb7 = b.frame(7)  # random access, first thing read
    for x, y in ((fa[7], fb7), (fa[0], b.frame(0))):
        for name in ("rgb", "depth_m", "labels_gt", "imu", "T_world_camera_gt"):
            np.testing.assert_array_equal(getattr(x, name), getattr(y, name), err_msg=name)
    assert a.objects == b.objects and a.imu_bias == b.imu_bias
    c = SyntheticSource(4, frames=8, width=W, height=H)
    assert c.objects != a.objects
    assert not np.array_equal(c.frame(0).rgb, fa[0].rgb)
    # Noise differs from frame to frame, so consecutive frames are not copies of each other.
    s = SyntheticSource(
        3, frames=2, width=W, height=H, trajectory=StaticTrajectory(fa[0].T_world_camera_gt)
    )
    assert not np.array_equal(s.frame(0).depth_m, s.frame(1).depth_m)


def test_identical_across_processes():
    code = (
        "import hashlib, numpy as np\n"
        "from cans.imaging.sources.synthetic import SyntheticSource\n"
        "f = SyntheticSource(5, frames=3, width=160, height=120).frame(2)\n"
        "h = hashlib.sha256()\n"
        "for a in (f.rgb, f.depth_m, f.labels_gt, f.imu, f.T_world_camera_gt):\n"
        "    h.update(np.ascontiguousarray(a).tobytes())\n"
        "print(h.hexdigest())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    here = SyntheticSource(5, frames=3, width=W, height=H).frame(2)
    assert out.stdout.strip() == _frame_hash(here)


def test_config_sets_length_and_noise():
    cfg = CansConfig(imaging={"sources": {"synthetic": {"frames": 7, "depth_noise": False}}})
    src = SyntheticSource(0, cfg, width=W, height=H)
    assert len(src) == 7 and src.config.depth_noise is False
    assert len(SyntheticSource(0, cfg, frames=2)) == 2


# ---------------------------------------------------------------- depth against closed forms


def test_wall_depth_exact_and_noise_statistics():
    for d in (1.0, 3.0):
        src = _wall_source(d)
        T = src.trajectory()[0][0]
        view = render_view(src.scene, T, src.intrinsics)
        # A plane perpendicular to the optical axis at distance d: every pixel's depth is d.
        np.testing.assert_allclose(view.depth_m, d, atol=2e-6)
        assert (view.labels == -1).all()
        np.testing.assert_allclose(view.cos_incidence.max(), 1.0, atol=1e-3)
        f = src.frame(0)
        z = f.depth_m[f.depth_m > 0].astype(np.float64)
        assert z.size > 0.99 * W * H  # only the 0.2 % random dropouts on a plane
        sigma = _sigma(d)
        assert abs(z.mean() - d) < 4 * sigma / np.sqrt(z.size) + 1e-4
        assert z.std() == pytest.approx(np.hypot(sigma, 2e-4 / np.sqrt(12)), rel=0.05)


def test_noise_free_configuration_only_quantises():
    src = _wall_source(2.0, config=SyntheticConfig(depth_noise=False, colour_noise=0.0))
    f = src.frame(0)
    assert (f.depth_m == np.float32(2.0)).all()


def test_valid_range_and_quantisation():
    assert (_wall_source(0.45).frame(0).depth_m == 0).all()  # nearer than 0.5 m
    assert (_wall_source(4.7).frame(0).depth_m == 0).all()  # farther than 4.5 m
    f = _wall_source(4.4).frame(0)
    z = f.depth_m[f.depth_m > 0].astype(np.float64)
    assert z.size > 0.98 * W * H and z.max() <= 4.5
    steps = z * 5000.0
    np.testing.assert_allclose(steps, np.rint(steps), atol=0.01)  # multiples of 1/5000 m


def test_kinect_noise_edges_and_grazing():
    rng = np.random.default_rng(0)
    z = np.full((60, 80), 2.0)
    z[:, 40:] = 1.0  # a 1 m step between columns 39 and 40
    cos = np.ones_like(z)
    cos[:5] = 0.05  # grazing rows
    out = kinect_depth_noise(z, rng, SyntheticConfig(random_dropout=0.0), cos_incidence=cos)
    assert (out[:5] == 0).all()
    edge = out[5:, 39:41]
    assert 0.4 < np.mean(edge == 0) < 0.8  # dropped with probability 0.6
    assert (out[5:, :38] > 0).all() and (out[5:, 42:] > 0).all()  # nothing else dropped
    # The axial noise model, independent of any rendering.
    big = np.full((200, 200), 3.0)
    out = kinect_depth_noise(big, np.random.default_rng(1), SyntheticConfig(random_dropout=0.0))
    assert out.std() == pytest.approx(_sigma(3.0), rel=0.03)
    with pytest.raises(InputError, match="rng"):
        kinect_depth_noise(big, 5)


def _sphere_scene(radius: float, centre: tuple[float, float, float]) -> Scene:
    ball = SceneObject(
        id=0,
        kind="ellipsoid",
        centre_m=np.array(centre),
        axes_m=np.full(3, radius),
        quat_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
    )
    return Scene(objects=(ball,), table=False)


def test_sphere_depth_and_silhouette_closed_form():
    r, D = 0.2, 1.5
    scene = _sphere_scene(r, (0.0, 0.0, 1.5))
    T = look_at([-D, 0.0, 1.5], [0.0, 0.0, 1.5])
    K = synthetic_intrinsics(W, H)
    view = render_view(scene, T, K)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    x, y = (u - K.cx) / K.fx, (v - K.cy) / K.fy
    n2 = x * x + y * y + 1.0
    # Ray t (x, y, 1) meets the sphere |p - (0, 0, D)| = r where n2 t^2 - 2 D t + D^2 - r^2 = 0.
    disc = D * D - n2 * (D * D - r * r)
    inside = disc > 0
    mismatch = np.count_nonzero(inside != (view.labels == 0))
    assert mismatch <= 2  # pixels whose centre ray grazes the rim
    both = inside & (view.labels == 0)
    t = (D - np.sqrt(disc[both])) / n2[both]
    np.testing.assert_allclose(view.depth_m[both], t, atol=2e-6)
    assert view.depth_m[both].min() == pytest.approx(D - r, abs=2e-4)  # the nearest point
    # Through the source with noise: the nearest pixels are within the noise of D - r.
    src = SyntheticSource(
        0, frames=1, width=W, height=H, scene=scene, trajectory=StaticTrajectory(T)
    )
    f = src.frame(0)
    near = both & (view.depth_m < D - r + 0.002) & (f.depth_m > 0)
    assert near.sum() >= 4
    assert abs(f.depth_m[near].mean() - (D - r)) < 4 * _sigma(D - r)


def test_oriented_box_face_depth():
    # A cube turned 30 degrees about the optical axis still shows a face at distance D - h.
    h, D = 0.15, 1.2
    q = Rotation.from_rotvec([0.5235987756, 0.0, 0.0]).as_quat()  # about world x = optical axis
    box = SceneObject(0, "box", np.array([0.0, 0.0, 1.5]), np.full(3, h), q)
    T = look_at([-D, 0.0, 1.5], [0.0, 0.0, 1.5])
    view = render_view(Scene(objects=(box,), table=False), T, synthetic_intrinsics(W, H))
    on = view.labels == 0
    np.testing.assert_allclose(view.depth_m[on], D - h, atol=2e-6)
    # Silhouette area = face area h^2 * 4 at depth D - h, in pixels (fx * fy / z^2).
    K = synthetic_intrinsics(W, H)
    expect = 4 * h * h * K.fx * K.fy / (D - h) ** 2
    assert on.sum() == pytest.approx(expect, rel=0.03)


def _brute_force(scene: Scene, T: np.ndarray, K) -> tuple[np.ndarray, np.ndarray]:
    """Depth and labels by testing every pixel against every object and wall (no culling)."""
    u, v = np.meshgrid(np.arange(K.width), np.arange(K.height))
    d_cam = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones(u.shape)], axis=-1)
    d = d_cam.reshape(-1, 3) @ T[:3, :3].T  # world directions, depth = ray parameter
    o = T[:3, 3]
    lo, hi = np.array(scene.room_lo_m), np.array(scene.room_hi_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_wall = np.where(d > 0, (hi - o) / d, (lo - o) / d)
    best = np.nanmin(np.where(np.isfinite(t_wall) & (t_wall > 0), t_wall, np.inf), axis=1)
    label = np.full(best.shape, -1)
    for obj in scene.objects:
        R = obj.rotation
        ol, dl = R.T @ (o - obj.centre_m), d @ R
        if obj.kind == "ellipsoid":
            ol, dl = ol / obj.axes_m, dl / obj.axes_m
            a, b, c = (dl * dl).sum(1), dl @ ol, ol @ ol - 1.0
            disc = b * b - a * c
            with np.errstate(invalid="ignore"):
                t = np.where(disc >= 0, (-b - np.sqrt(disc)) / a, np.inf)
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = (-obj.axes_m - ol) / dl, (obj.axes_m - ol) / dl
            near = np.nanmax(np.minimum(t1, t2), axis=1)
            far = np.nanmin(np.maximum(t1, t2), axis=1)
            t = np.where(near <= far, near, np.inf)
        closer = (t > 1e-4) & (t < best)
        best[closer], label[closer] = t[closer], obj.id
    return best.reshape(u.shape), label.reshape(u.shape)


def test_render_matches_brute_force_ray_casting():
    scene = Scene.generate(3)
    scene = Scene(objects=scene.objects, table=False, posters=scene.posters)
    K = synthetic_intrinsics(80, 60)
    cases = [(scene, T) for T in OrbitTrajectory.generate(3).poses(np.array([0.0, 2.5, 5.0, 7.5]))]
    # A long ellipsoid whose bounding sphere reaches behind the camera, 0.15 m in front of it.
    rod = SceneObject(0, "ellipsoid", np.array([1.0, 0.0, 1.2]), np.array([0.05, 0.5, 0.05]),
                      np.array([0.0, 0.0, 0.0, 1.0]))  # fmt: skip
    rod_scene = Scene(objects=(rod,), table=False)
    cases.append((rod_scene, look_at([0.85, 0.1, 1.25], [1.0, 0.1, 1.2])))
    cases.append((rod_scene, look_at([0.3, -0.9, 1.25], [1.0, 0.0, 1.2])))
    for scene, T in cases:
        view = render_view(scene, T, K)
        depth, labels = _brute_force(scene, T, K)
        assert (labels >= 0).sum() > 100
        same = labels == view.labels
        assert same.mean() > 0.999  # ties on silhouettes only
        np.testing.assert_allclose(view.depth_m[same], depth[same], rtol=1e-6)


# ---------------------------------------------------------------- ground truth consistency


@pytest.mark.parametrize("k", [0, 120])
def test_labels_back_project_onto_their_objects(k):
    src = SyntheticSource(
        2, frames=300, width=W, height=H, config=SyntheticConfig(depth_noise=False)
    )
    f = src.frame(k)
    objs = src.scene.objects
    seen = 0
    for o in objs:
        m = object_pixels(f, o.id, valid_only=True)
        if m.sum() < 5:
            continue
        seen += 1
        p = _backproject(f, m)
        # On the surface of object k: inside it grown by 3 mm, outside it shrunk by 3 mm.
        assert o.contains(p, 3e-3).all(), o.id
        assert not o.contains(p, -3e-3).any(), o.id
    assert seen >= 5
    # Background pixels are inside no object.
    bg = _backproject(f, (f.labels_gt == -1) & (f.depth_m > 0))
    for o in objs:
        assert not o.contains(bg, -3e-3).any(), o.id
    # With the default noise the same holds within the noise.
    g = SyntheticSource(2, frames=300, width=W, height=H).frame(k)
    for o in objs:
        m = object_pixels(g, o.id, valid_only=True)
        if m.sum() >= 5:
            assert o.contains(_backproject(g, m), 0.03).mean() > 0.99


def test_object_pixels_helper():
    src = SyntheticSource(2, frames=1, width=W, height=H)
    f = src.frame(0)
    k = int(np.bincount(f.labels_gt[f.labels_gt >= 0]).argmax())
    m = object_pixels(f, k)
    np.testing.assert_array_equal(m, f.labels_gt == k)
    mv = object_pixels(f, k, valid_only=True)
    assert (mv <= m).all() and (f.depth_m[mv] > 0).all()
    with pytest.raises(InputError, match="object_id"):
        object_pixels(f, -1)


def test_scene_generation_properties():
    for seed in range(8):
        scene = Scene.generate(seed)
        n = len(scene.objects)
        assert 10 <= n <= 20
        assert [o.id for o in scene.objects] == list(range(n))
        json.dumps([o.to_dict() for o in scene.objects])
        cols = np.array([o.colour_rgb for o in scene.objects], dtype=float)
        dist = np.linalg.norm(cols[:, None] - cols[None], axis=2) + 1e3 * np.eye(n)
        assert dist.min() > 20  # distinct colours
        for o in scene.objects:
            full = 2 * o.axes_m
            assert full.min() >= 0.08 - 1e-9 and full.max() <= 0.45
            # Resting: the lowest surface point touches the support (table top or floor).
            R = o.rotation
            lowest = o.centre_m[2] - (
                np.linalg.norm(o.axes_m * R[2])
                if o.kind == "ellipsoid"
                else np.sum(o.axes_m * np.abs(R[2]))
            )
            support_z = 0.74 if o.support == "table" else 0.0
            assert lowest == pytest.approx(support_z, abs=1e-3)
        # No two objects intersect: points sampled inside one are inside no other.
        for a in scene.objects:
            pts = _sample_inside(a, 3000)
            assert a.contains(pts, 1e-9).all()
            for b in scene.objects:
                if b.id != a.id:
                    assert not b.contains(pts).any(), (a.id, b.id)
        assert sum(o.support == "table" for o in scene.objects) >= n // 2


def test_trajectory_closes_loop_and_keeps_objects_in_range():
    src = SyntheticSource(0)
    poses, stamps = src.trajectory()
    assert poses.shape == (300, 4, 4) and stamps[-1] == pytest.approx(299 / 30)
    loop = OrbitTrajectory.generate(0).poses(np.array([0.0, 10.0]))
    np.testing.assert_allclose(loop[0], loop[1], atol=1e-9)  # a closed loop after 10 s
    path = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum()
    assert path > 2 * np.pi * 1.4
    h = poses[:, 2, 3]
    assert 1.15 < h.min() and h.max() < 1.35
    # Most objects come within 0.5-2 m of the camera, centre in the image, at some point.
    K = src.intrinsics
    hits = 0
    for o in src.scene.objects:
        pc = np.einsum("nji,nj->ni", poses[:, :3, :3], o.centre_m - poses[:, :3, 3])
        u = K.fx * pc[:, 0] / pc[:, 2] + K.cx
        v = K.fy * pc[:, 1] / pc[:, 2] + K.cy
        ok = (pc[:, 2] > 0) & (u > 0) & (u < K.width) & (v > 0) & (v < K.height)
        d = np.linalg.norm(pc, axis=1)
        hits += bool((ok & (d > 0.5) & (d < 2.0)).any())
    assert hits >= 0.6 * len(src.scene.objects)


def test_textures_have_corners():
    f = SyntheticSource(0, frames=1, width=320, height=240).frame(0)
    grey = cv2.cvtColor(f.rgb, cv2.COLOR_RGB2GRAY)
    corners = cv2.goodFeaturesToTrack(grey, maxCorners=1000, qualityLevel=0.01, minDistance=5)
    assert corners is not None and len(corners) > 150
    # Objects are not flat: their pixels vary more than the colour noise (2 levels) alone.
    k = int(np.bincount(f.labels_gt[f.labels_gt >= 0]).argmax())
    assert f.rgb[f.labels_gt == k].astype(float).std(axis=0).max() > 4


# ---------------------------------------------------------------- IMU


def test_imu_partition_and_stamps():
    src = SyntheticSource(0)
    stamps = src.stamps_s
    blocks = [src.imu_for_frame(k) for k in range(0, 300)]
    t = np.concatenate([b[:, 0] for b in blocks])
    np.testing.assert_allclose(t, np.arange(t.size) / 100.0)  # every sample once, in order
    assert t.size == 997
    for k in range(1, 300):
        assert ((blocks[k][:, 0] > stamps[k - 1]) & (blocks[k][:, 0] <= stamps[k] + 1e-12)).all()
    assert blocks[0][:, 0].tolist() == [0.0]


def test_gyro_integrates_to_ground_truth_rotation():
    src = SyntheticSource(0)
    imu = np.concatenate([src.imu_for_frame(k) for k in range(31)])  # t = 0 .. 1 s
    assert imu[-1, 0] == pytest.approx(1.0)
    w = imu[:, 1:4] - src.imu_bias["gyro_rad_s"]
    R = np.eye(3)
    for j in range(len(w) - 1):  # midpoint rule on the body rates
        R = R @ Rotation.from_rotvec(0.5 * (w[j] + w[j + 1]) * 0.01).as_matrix()
    poses, _ = src.trajectory()
    R_gt = poses[0, :3, :3].T @ poses[30, :3, :3]
    angle = np.linalg.norm(Rotation.from_matrix(R_gt).as_rotvec())
    err = np.linalg.norm(Rotation.from_matrix(R.T @ R_gt).as_rotvec())
    assert angle > 0.3  # the camera really turns
    assert err < 1e-3


def test_imu_at_rest_reads_gravity_plus_bias():
    T = look_at([0.5, 0.2, 1.3], [2.0, 1.0, 0.4], roll_rad=0.2)
    src = SyntheticSource(7, frames=60, trajectory=StaticTrajectory(T))
    imu = np.concatenate([src.imu_for_frame(k) for k in range(60)])
    n = len(imu)
    up_cam = T[:3, :3].T @ [0.0, 0.0, GRAVITY_M_S2]
    acc = imu[:, 4:7] - src.imu_bias["accel_m_s2"]
    np.testing.assert_allclose(acc.mean(axis=0), up_cam, atol=4 * 0.039 / np.sqrt(n))
    np.testing.assert_allclose(
        imu[:, 1:4].mean(axis=0), src.imu_bias["gyro_rad_s"], atol=4 * 8.7e-4 / np.sqrt(n)
    )
    # The biases are real (this seed's exceed the averaging error) and the noise has the
    # documented per-sample sigma (density x sqrt(100 Hz)).
    assert np.abs(src.imu_bias["accel_m_s2"]).max() > 4 * 0.039 / np.sqrt(n)
    assert acc.std(axis=0) == pytest.approx([0.039] * 3, rel=0.25)
    assert imu[:, 1:4].std(axis=0) == pytest.approx([8.7e-4] * 3, rel=0.25)


def test_accelerometer_follows_the_orbit():
    src = SyntheticSource(0)
    poses, _ = src.trajectory()
    res, dyn = [], []
    for k in range(3, 298, 3):  # t_k = k / 30 coincides with the IMU sample 10 k / 3
        sample = src.imu_for_frame(k)[-1]
        assert sample[0] == pytest.approx(k / 30)
        a_w = (poses[k + 1, :3, 3] - 2 * poses[k, :3, 3] + poses[k - 1, :3, 3]) * 900.0
        R = poses[k, :3, :3]
        f = R.T @ (a_w + [0.0, 0.0, GRAVITY_M_S2])
        res.append(sample[4:7] - src.imu_bias["accel_m_s2"] - f)
        dyn.append(R.T @ a_w)
    res = np.array(res)
    assert np.sqrt((res**2).mean()) < 2 * 0.039
    assert np.sqrt((np.array(dyn) ** 2).sum(axis=1).mean()) > 0.3  # motion is in the signal


# ---------------------------------------------------------------- bad input


def test_bad_arguments():
    with pytest.raises(InputError, match="seed"):
        SyntheticSource(-1)
    with pytest.raises(InputError, match="seed"):
        SyntheticSource(True)
    with pytest.raises(InputError, match="frames"):
        SyntheticSource(0, frames=0)
    with pytest.raises(InputError, match="width"):
        SyntheticSource(0, width=3)
    with pytest.raises(InputError, match="config"):
        SyntheticSource(0, config={"frames": 3})
    with pytest.raises(InputError, match="trajectory"):
        SyntheticSource(0, trajectory=object())
    src = SyntheticSource(0, frames=2, width=W, height=H)
    with pytest.raises(InputError, match="frame index"):
        src.frame(2)
    with pytest.raises(InputError, match="outside the room"):
        render_view(src.scene, look_at([5.0, 0.0, 1.0], [0.0, 0.0, 1.0]), src.intrinsics)
    with pytest.raises(InputError, match="axes_m"):
        SceneObject(0, "box", np.zeros(3), np.array([0.1, 0.0, 0.1]), np.array([0, 0, 0, 1.0]))
    with pytest.raises(InputError, match="kind"):
        SceneObject(0, "cone", np.zeros(3), np.ones(3), np.array([0, 0, 0, 1.0]))
    with pytest.raises(InputError, match=r"objects\[0\]"):
        Scene(objects=(SceneObject(3, "box", np.zeros(3), np.ones(3), np.array([0, 0, 0, 1.0])),))
    with pytest.raises(InputError, match="vertical"):
        look_at([0.0, 0.0, 1.0], [0.0, 0.0, 0.0])
    frame = src.frame(0)
    bare = RGBDFrame(0, 0.0, frame.rgb, frame.depth_m, frame.intrinsics)
    with pytest.raises(InputError, match="labels"):
        object_pixels(bare, 0)


def test_colour_gain_scales_the_image_per_frame():
    # The gain of frame k is exp(sigma n_k): the image without colour noise is the gain-free one
    # times that factor (within the rounding to levels), and the log gains have sigma's spread.
    plain = SyntheticSource(4, SyntheticConfig(colour_noise=0.0, colour_gain_sigma=0.0), width=W,
                            height=H)  # fmt: skip
    gained = SyntheticSource(4, SyntheticConfig(colour_noise=0.0, colour_gain_sigma=0.05),
                             width=W, height=H)  # fmt: skip
    assert plain.colour_gain(3) == 1.0
    g = gained.colour_gain(3)
    assert g != 1.0 and g == gained.colour_gain(3)  # one draw per frame, random access
    a = plain.frame(3).rgb.astype(np.float64)
    b = gained.frame(3).rgb.astype(np.float64)
    inside = (a * g < 254) & (a > 0)
    assert np.abs(b[inside] - a[inside] * g).max() <= 1.0
    many = SyntheticSource(4, SyntheticConfig(colour_gain_sigma=0.02), frames=400)
    logs = np.log([many.colour_gain(k)
                   for k in range(400)])  # fmt: skip
    assert abs(logs.mean()) < 4 * 0.02 / np.sqrt(400)
    assert logs.std() == pytest.approx(0.02, rel=0.15)
    # depth does not depend on the gain
    np.testing.assert_array_equal(plain.frame(3).depth_m, gained.frame(3).depth_m)
