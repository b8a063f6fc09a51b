"""Known answers for the per-frame ball fit in depth and the pose moved onto it."""
import numpy as np

from appfusion.core.lighting.ball_in_depth import T_board_cam_on_ball, ball_points, ball_radius, fit_ball

K = np.array([[580.0, 0, 320], [0, 580.0, 240], [0, 0, 1]])


def sphere_depth(centre, radius, noise_m=0.0015, seed=0, shape=(480, 640)):
    """Depth (H, W) metres of a sphere seen by K (0 where the ray misses), with noise."""
    h, w = shape
    uu, vv = np.meshgrid(np.arange(w), np.arange(h))
    d = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones(uu.shape)], -1)
    dn = d / np.linalg.norm(d, axis=-1, keepdims=True)
    b = dn @ centre
    disc = b * b - (centre @ centre - radius ** 2)
    t = b - np.sqrt(np.maximum(disc, 0))
    z = np.where(disc > 0, t * dn[..., 2], 0.0)
    rng = np.random.default_rng(seed)
    return np.where(z > 0, z + rng.normal(0, noise_m, z.shape), 0.0)


def test_ball_centre_and_radius_from_one_noisy_depth_frame():
    c, r = np.array([0.03, -0.02, 0.55]), 0.05
    z = sphere_depth(c, r)
    pred = c + np.array([0.004, -0.003, 0.005])        # where tracking put it
    P = ball_points(z, K, pred, r * 0.98)
    assert len(P) > 3000
    fixed = fit_ball(P, pred, r)
    assert np.linalg.norm(fixed.centre_m - c) < 1e-4, fixed
    assert 0.0008 < fixed.rms_m < 0.0015        # depth noise seen along the normals
    # Free radii: within 0.2% from clean depth (0.4 mm), so the stage takes their median;
    # biased small from noisy depth (1.5 mm), so it keeps the fused radius.
    for noise_m, want in ((0.0004, None), (0.0015, 0.0497)):
        free = [fit_ball(ball_points(sphere_depth(c, r, noise_m, seed=s), K, pred, r * 0.98), pred, r * 0.98,
                         free_radius=True) for s in range(5)]
        got = ball_radius(free, 0.0497)
        assert (abs(got - r) / r < 0.002) if want is None else got == want, (noise_m, got)
    # Outliers (a hand in front) are trimmed.
    P2 = P.copy()
    P2[:300, 2] -= 0.05
    assert np.linalg.norm(fit_ball(P2, pred, r).centre_m - c) < 1.5e-4
    # Too few pixels: no fit.
    assert fit_ball(P[:50], pred, r) is None
    assert len(ball_points(z, K, np.array([0, 0, 0.01]), r)) == 0       # behind the camera


def test_pose_moved_onto_the_measured_ball_keeps_its_rotation():
    th = np.radians(30)
    R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.1, 0.2, 0.3]
    c_board, c_cam = np.array([0.0, 0.0, 0.05]), np.array([0.01, 0.02, 0.5])
    T2 = T_board_cam_on_ball(T, c_board, c_cam)
    assert np.allclose(T2[:3, :3], R)
    assert np.allclose(T2[:3, :3] @ c_cam + T2[:3, 3], c_board)
