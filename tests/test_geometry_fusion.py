"""KinectFusion: ICP known answers, lost-tracking detection, and 7-Scenes real-data tracking."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from appfusion.core.geometry.fusion import FusionParams, KinectFusion, drop_depth_edges, newton_depth, rigid_power
from appfusion.core.geometry.icp import anchor_terms, icp_point_to_plane, normal_map, vertex_map
from appfusion.core.geometry.markers import fit_rigid
from appfusion.core.geometry.tracking import coasted_pose
from conftest import shared_path
from test_geometry_scene import K_DEPTH, Scene, bunny_vertices_faces, look_at, orbit, render_depth


@pytest.fixture(scope="module")
def scene():
    v, f = bunny_vertices_faces(shared_path("data", "meshes"))
    return Scene(meshes=[(v, f, (0.6, 0.6, 0.6))]).build()


def test_normals_of_a_tilted_plane():
    K = K_DEPTH
    u, v = np.meshgrid(np.arange(64), np.arange(48))
    # Plane z = 0.6 + 0.5 x: normal (0.5, 0, -1) / |.| toward the camera.
    x = (u - 31.5) / 580
    z = 0.6 / (1 - 0.5 * x)
    n = normal_map(vertex_map(z.astype(np.float32), np.array([[580, 0, 31.5], [0, 580, 23.5], [0, 0, 1]])))
    ok = np.abs(n).sum(-1) > 0
    np.testing.assert_allclose(n[ok], np.tile(np.array([0.5, 0, -1]) / np.sqrt(1.25), (ok.sum(), 1)), atol=1e-3)
    assert K.shape == (3, 3)


def test_anchor_offsets_and_jacobian_against_finite_differences():
    rng = np.random.default_rng(3)
    T = look_at([0.3, -0.4, 0.5], [0, 0, 0.05])
    O = rng.normal(size=(4, 3)) * 0.02
    D = rng.normal(size=(4, 3)) + [0, 0, 3]
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    Y = rng.normal(size=(4, 3)) * 0.2
    r, J = (np.asarray(a, np.float64) for a in anchor_terms(T, O, D, Y))
    # r is the point's offset across its ray: orthogonal to the ray, and zero for a point on it.
    e = D @ T[:3, :3].T
    np.testing.assert_allclose((r * e).sum(1), 0, atol=1e-9)
    on_ray = (O + 0.4 * D) @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(np.asarray(anchor_terms(T, O, D, on_ray)[0]), 0, atol=1e-9)

    def moved(x):
        w, v = x[:3], x[3:]
        th = np.linalg.norm(w)
        W = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        R = np.eye(3) + np.sin(th) / th * W + (1 - np.cos(th)) / th ** 2 * W @ W if th > 0 else np.eye(3)
        D4 = np.eye(4)
        D4[:3, :3], D4[:3, 3] = R, v
        return np.asarray(anchor_terms(D4 @ T, O, D, Y)[0], np.float64)

    h = 1e-6
    J_fd = np.stack([(moved(h * np.eye(6)[k]) - moved(-h * np.eye(6)[k])) / (2 * h) for k in range(6)], -1)
    np.testing.assert_allclose(J, J_fd, atol=1e-6)


def test_icp_recovers_a_known_motion(scene):
    poses = orbit(300, 0.6, 40, target=(0, 0, 0.06))
    d0, d1 = render_depth(scene, poses[0]), render_depth(scene, poses[2])
    K2 = K_DEPTH.copy()
    K2[:2] /= 2
    r = icp_point_to_plane(d1[::2, ::2], d0[::2, ::2], K2, np.eye(4), (4, 4, 6))
    err = np.linalg.norm((poses[0] @ r["T"])[:3, 3] - poses[2][:3, 3])
    assert err < 0.0005 and r["fitness"] > 0.9 and r["weak_dims"] <= 1


def test_tracking_an_orbit_and_detecting_loss(scene):
    poses = orbit(300, 0.6, 40, target=(0, 0, 0.06))[:12]
    rng = np.random.default_rng(0)
    kf = KinectFusion(K_DEPTH, (480, 640), FusionParams(), poses[0])
    for T in poses:
        d = render_depth(scene, T, 0.002, rng)
        res = kf.track(d)
        assert res.ok, res.reason
        kf.integrate(d)
    assert np.linalg.norm(res.T_world_cam[:3, 3] - poses[-1][:3, 3]) < 0.006
    # A view of bare board (no object) leaves sliding along the plane unconstrained.
    bare = Scene().build()
    T_flat = look_at([-0.17, -0.17, 0.25], [-0.17, -0.17, 0.0], up=(0, 1, 0))
    lost = kf.track(render_depth(bare, T_flat), T_flat)
    assert not lost.ok and "singular" in lost.reason
    # A hand over the lens: a surface at 0.3 m where the model is 0.6 m away fits nothing.
    res_far = kf.track(np.full((480, 640), 0.3, np.float32))
    assert not res_far.ok and "of the pixels fit the model" in res_far.reason
    np.testing.assert_allclose(kf.T_world_cam, res.T_world_cam)      # the pose was kept
    # Recovery: from a pose given by the markers, it locks on again.
    T_true = orbit(300, 0.6, 40, target=(0, 0, 0.06))[12]
    guess = T_true.copy()
    guess[:3, 3] += [0.004, -0.003, 0.002]
    back = kf.track(render_depth(scene, T_true), guess)
    assert back.ok and np.linalg.norm(back.T_world_cam[:3, 3] - T_true[:3, 3]) < 0.006


def test_7scenes_tracks_all_150_frames(sevenscenes_dir):
    """Real Kinect v1 data (room scale: 1 cm voxels, 4 m range). ATE after rigid alignment."""
    K = np.loadtxt(sevenscenes_dir / "camera-intrinsics.txt")
    p = FusionParams(voxel_m=0.01, depth_max_m=4.0, depth_min_m=0.3, block_count=40000,
                     outlier_m=0.1, huber_m=0.02, max_rmse_m=0.05)
    kf, est, gt = None, [], []
    for i in range(150):
        d = cv2.imread(str(sevenscenes_dir / f"frame-{i:06d}.depth.png"), cv2.IMREAD_UNCHANGED)
        d = np.where(d < 65535, d, 0).astype(np.float32) / 1000
        T = np.loadtxt(sevenscenes_dir / f"frame-{i:06d}.pose.txt")
        kf = kf or KinectFusion(K, d.shape, p, T)
        res = kf.track(d)
        assert res.ok, f"frame {i}: {res.reason}"
        kf.integrate(d)
        est.append(res.T_world_cam[:3, 3])
        gt.append(T[:3, 3])
    est, gt = np.array(est), np.array(gt)
    A = fit_rigid(est, gt)
    ate = np.sqrt((np.linalg.norm(est @ A[:3, :3].T + A[:3, 3] - gt, axis=1) ** 2).mean())
    assert ate < 0.03, ate


def test_ray_cast_at_a_quarter_resolution_is_the_same_every_time(scene):
    # open3d 0.20's CPU ray cast with a range-map step of 8 on a 160-wide image differed from
    # run to run by whole hits; anchored tracking casts at that size.
    T = orbit(300, 0.6, 40, target=(0, 0, 0.06))[0]
    d = render_depth(scene, T, 0.002, np.random.default_rng(0))
    K4 = K_DEPTH.copy()
    K4[:2] /= 4
    casts = []
    for _ in range(3):
        kf = KinectFusion(K_DEPTH, (480, 640), FusionParams(), T)
        kf.integrate(d)
        casts.append(kf.raycast(T, K4, (120, 160)))
    assert (casts[0] > 0).mean() > 0.5
    np.testing.assert_array_equal(casts[0], casts[1])
    np.testing.assert_array_equal(casts[0], casts[2])


def _plane_depth(T: np.ndarray, z0: float) -> np.ndarray:
    """Depth (480, 640) float32 of the plane z = z0 seen from T_world_cam (K_DEPTH)."""
    u, v = np.meshgrid(np.arange(640), np.arange(480))
    r = np.stack([(u - K_DEPTH[0, 2]) / K_DEPTH[0, 0], (v - K_DEPTH[1, 2]) / K_DEPTH[1, 1], np.ones((480, 640))], -1)
    t = (z0 - T[2, 3]) / (r @ T[:3, :3].T)[..., 2]
    return np.where(t > 0, t, 0).astype(np.float32)


def test_a_plane_fused_from_oblique_views_is_meshed_and_cast_where_it_is():
    # Known answers: open3d reads a voxel's depth at the pixel its projection truncates to, so
    # by default this plane meshes 0.4-0.8 mm low and casts 0.7-1.1 mm deep; centred_tsdf puts both
    # in place.
    z0 = 0.0007
    cams = [look_at(np.array([0.5 * np.cos(a), 0.5 * np.sin(a), 0.45]), np.zeros(3))
            for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
    for centred, mesh_off, cast_off, tol in ((False, -0.0006, 0.0009, 2.5e-4), (True, 0.0, 0.0, 1e-4)):
        kf = KinectFusion(K_DEPTH, (480, 640), FusionParams(centred_tsdf=centred), cams[0])
        for T in cams:
            kf.integrate(_plane_depth(T, z0), T)
        V, _ = kf.extract_mesh()
        assert abs(np.median(V[:, 2]) - z0 - mesh_off) < tol, centred
        for T in cams[:2] + ([look_at(np.array([0.01, 0.0, 0.6]), np.zeros(3))] if centred else []):
            cast, truth = kf.raycast(T), _plane_depth(T, z0)
            both = (cast > 0) & (truth > 0)
            assert both.mean() > 0.3
            assert abs(np.median((cast - truth)[both]) - cast_off) < tol, centred


def test_newton_depth_on_a_linear_field():
    # A projective TSDF changes faster than the true distance: f = k (c - n.x) / trunc with k = 1.6,
    # positive on the camera's side as open3d's.
    voxel, trunc, k = 0.003, 0.012, 1.6
    n = np.array([0.3, -0.2, 0.93]); n /= np.linalg.norm(n)
    c = 0.0011
    ray = np.array([0.2, 0.1, 1.0]); ray /= np.linalg.norm(ray)
    R = np.eye(3)
    origin = np.array([0.004, -0.002, -0.5]) + 0.0
    s_true = (c - n @ origin) / (n @ ray)
    s_hit = s_true - 0.0009                      # the ray cast's crossing, 0.9 mm short
    x = origin + s_hit * ray
    cell = np.floor(x / voxel)
    r = x / voxel - cell
    corners = np.array([[kk & 1, (kk >> 1) & 1, (kk >> 2) & 1] for kk in range(8)], float)
    vals = k * (c - ((cell + corners) * voxel) @ n) / trunc
    w = np.prod(np.where(corners > 0, r, 1 - r), 1)
    depth = np.array([[s_hit * ray[2]]])
    out = newton_depth(depth, vals[None, None], w[None, None], ray[None, None], R, voxel, trunc)
    np.testing.assert_allclose(out[0, 0], s_true * ray[2], atol=1e-7)
    # the plain step (value times trunc, along z) misses by more than half the error it corrects
    plain = depth[0, 0] + (vals * w).sum() * trunc
    assert abs(plain - s_true * ray[2]) > 0.00045
    # an unobserved corner: the plain step stands
    w_masked = w.copy()
    w_masked[3] = 0.0
    out_m = newton_depth(depth, vals[None, None], w_masked[None, None], ray[None, None], R, voxel, trunc)
    np.testing.assert_allclose(out_m[0, 0], depth[0, 0] + (vals * w_masked).sum() / w_masked.sum() * trunc, rtol=1e-5)
    # no hit stays no hit
    assert newton_depth(np.zeros((1, 1)), vals[None, None], w[None, None], ray[None, None], R, voxel, trunc)[0, 0] == 0


def test_drop_depth_edges_clears_the_pixels_beside_holes_and_jumps():
    d = np.full((6, 7), 0.5, np.float32)
    d[:, 5:] = 0.53            # a 3 cm step between columns 4 and 5
    d[2, 2] = 0.0              # a hole
    d[4, 1] = 0.51             # a 1 cm bump: kept at a 2 cm limit
    out = drop_depth_edges(d, 0.02)
    dropped = (out == 0) & (d > 0)
    expect = np.zeros_like(dropped)
    expect[:, 4:6] = True                                  # both sides of the step
    expect[1, 2] = expect[3, 2] = expect[2, 1] = expect[2, 3] = True   # the hole's 4-neighbours
    np.testing.assert_array_equal(dropped, expect)
    np.testing.assert_array_equal(out[~dropped], d[~dropped])
    assert out.dtype == np.float32 and out[2, 2] == 0
    # a looser limit keeps the step; the hole's neighbours go at any limit
    loose = drop_depth_edges(d, 0.05)
    assert (loose[:, 4:6] > 0).all() and loose[1, 2] == 0


def test_rings_of_depth_edges_reach_as_many_pixels_from_a_hole():
    d = np.full((11, 11), 0.5, np.float32)
    d[5, 5] = 0.0
    r, c = np.mgrid[0:11, 0:11]
    for rings in (1, 2, 3):
        dropped = drop_depth_edges(d, 0.02, rings) == 0
        # each ring takes the 4-neighbours of the holes so far: a diamond of that radius
        np.testing.assert_array_equal(dropped, np.abs(r - 5) + np.abs(c - 5) <= rings)


def test_rigid_power_carries_a_screw_motion_on():
    R = cv2.Rodrigues(np.array([0.3, -0.5, 0.8]))[0]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.05, -0.02, 0.11]
    np.testing.assert_allclose(rigid_power(T, 1.0), T, atol=1e-12)
    np.testing.assert_allclose(rigid_power(T, 0.0), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(rigid_power(T, 3.0), T @ T @ T, atol=1e-12)
    half = rigid_power(T, 0.5)
    np.testing.assert_allclose(half @ half, T, atol=1e-12)
    np.testing.assert_allclose(rigid_power(T, -1.0), np.linalg.inv(T), atol=1e-12)
    # a pure translation, and a turn too small for the closed form
    S = np.eye(4)
    S[:3, 3] = [0.1, 0.2, -0.3]
    np.testing.assert_allclose(rigid_power(S, 2.5)[:3, 3], 2.5 * S[:3, 3], atol=1e-12)
    S[:3, :3] = cv2.Rodrigues(np.array([1e-8, 0.0, 0.0]))[0]
    np.testing.assert_allclose(rigid_power(S, 2.0), S @ S, atol=1e-7)   # Rodrigues' own precision there


def test_a_lost_sensor_is_expected_where_its_sweep_carries_it():
    # A steady orbit at 4 degrees a frame: from the last 0.5 s of tracked poses, the pose
    # 1.5 s on (60 degrees of orbit) is where the orbit puts it, not where tracking stopped.
    poses = orbit(90, 0.6, 40, target=(0, 0, 0.07))
    times = list(np.arange(len(poses)) / 30.0)
    T = coasted_pose(times[:20], list(poses[:20]), times[64])
    assert np.linalg.norm(T[:3, 3] - poses[64][:3, 3]) < 1e-6
    # fewer than two tracked poses: the last one
    np.testing.assert_allclose(coasted_pose(times[:1], list(poses[:1]), times[30]), poses[0])
