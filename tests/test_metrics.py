"""Metrics on synthetic trajectories, depths and point clouds with known answers."""

import math

import numpy as np
import pytest

from regvggt.app.metrics import depth as D
from regvggt.app.metrics import points as P
from regvggt.app.metrics import trajectory as T


def _rot(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def _trajectory(n=20, seed=0):
    """A smooth camera-to-world trajectory with rotation and translation."""
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        poses[i, :3, :3] = _rot([0.2, 1.0, 0.1], 0.05 * i) @ _rot([1, 0, 0], 0.02 * i)
        poses[i, :3, 3] = [math.cos(0.3 * i), 0.1 * i, math.sin(0.2 * i)] + 0.01 * rng.normal(size=3)
    return T.Trajectory(np.arange(n, dtype=float), poses)


def test_quaternion_roundtrip():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    # include the hard cases: identity and 180-degree turns
    q[0] = [0, 0, 0, 1]
    q[1] = [1, 0, 0, 0]
    q[2] = [0, math.sqrt(0.5), math.sqrt(0.5), 0]
    r = T.quat_to_rotmat(q)
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.tile(np.eye(3), (50, 1, 1)), atol=1e-12)
    q2 = T.rotmat_to_quat(r)
    # q and -q are the same rotation; compare up to sign
    sign = np.sign(np.sum(q * q2, axis=1, keepdims=True))
    np.testing.assert_allclose(q2 * sign, q, atol=1e-12)


def test_tum_roundtrip(tmp_path):
    traj = _trajectory()
    T.write_tum(tmp_path / "t.txt", traj)
    back = T.read_tum(tmp_path / "t.txt")
    np.testing.assert_allclose(back.timestamps, traj.timestamps)
    np.testing.assert_allclose(back.poses, traj.poses, atol=1e-8)


def test_read_tum_errors(tmp_path):
    p = tmp_path / "bad.txt"
    p.write_text("# header\n0 1 2 3 0 0 0\n")
    with pytest.raises(ValueError, match="bad.txt:2"):
        T.read_tum(p)
    p.write_text("# only a comment\n")
    with pytest.raises(ValueError, match="no poses"):
        T.read_tum(p)


def test_umeyama_recovers_sim3():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(30, 3))
    r = _rot([1, 2, 3], 0.7)
    dst = 2.5 * src @ r.T + np.array([1.0, -2.0, 0.5])
    s, r2, t2 = T.umeyama(src, dst)
    assert s == pytest.approx(2.5)
    np.testing.assert_allclose(r2, r, atol=1e-12)
    np.testing.assert_allclose(t2, [1.0, -2.0, 0.5], atol=1e-12)


def test_known_sim3_gives_zero_ate_and_rpe():
    gt = _trajectory()
    s, r, t = 0.37, _rot([0.3, -1, 0.5], 1.1), np.array([3.0, 1.0, -2.0])
    # est = gt seen in another world frame at another scale
    est = T.Trajectory(gt.timestamps.copy(), T.apply_sim3(gt.poses, 1 / s, r.T, -(r.T @ t) / s))
    out = T.trajectory_metrics(est, gt)
    assert out["ate"] == pytest.approx(0, abs=1e-9)
    assert out["rpe_trans"] == pytest.approx(0, abs=1e-9)
    assert out["rpe_rot"] == pytest.approx(0, abs=1e-5)
    assert out["scale"] == pytest.approx(s)
    assert out["pairs"] == len(gt)


def test_ate_hand_computed_with_scale():
    # GT on a cross in the z=0 plane; estimate lifted +-d in z with zero mean
    # and zero cross-covariance, so the optimal rotation is I, the shift 0
    # and the scale a^2 / (a^2 + d^2).
    a, d = 1.0, 0.1
    pos_gt = np.array([[a, 0, 0], [-a, 0, 0], [0, a, 0], [0, -a, 0]])
    pos_est = pos_gt + np.array([[0, 0, d], [0, 0, d], [0, 0, -d], [0, 0, -d]])
    gt = np.tile(np.eye(4), (4, 1, 1))
    est = gt.copy()
    gt[:, :3, 3], est[:, :3, 3] = pos_gt, pos_est
    out = T.trajectory_metrics(T.Trajectory(np.arange(4.0), est), T.Trajectory(np.arange(4.0), gt))
    s = a * a / (a * a + d * d)
    assert out["scale"] == pytest.approx(s)
    assert out["ate"] == pytest.approx(math.sqrt((s - 1) ** 2 * a * a + s * s * d * d))


def test_rpe_rotation_hand_computed():
    # Rotating one camera (positions unchanged) leaves the alignment at
    # identity and perturbs exactly the two pairs around it by theta.
    gt = _trajectory(n=11)
    est = gt.poses.copy()
    theta = math.radians(3.0)
    est[5, :3, :3] = est[5, :3, :3] @ _rot([0, 0, 1], theta)
    out = T.trajectory_metrics(T.Trajectory(gt.timestamps, est), gt)
    assert out["ate"] == pytest.approx(0, abs=1e-9)
    assert out["rpe_rot"] == pytest.approx(3.0 * math.sqrt(2 / 10), rel=1e-6)


def test_rpe_translation_hand_computed():
    # Without alignment: a straight line with frame 3 displaced by e gives
    # error e on pairs (2,3) and (3,4) -> RMSE e*sqrt(2/(n-1)).
    n, e = 9, 0.2
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, 0, 3] = np.arange(n)
    est = gt.copy()
    est[3, 1, 3] += e
    ts = np.arange(n, dtype=float)
    out = T.trajectory_metrics(T.Trajectory(ts, est), T.Trajectory(ts, gt), align="none")
    assert out["rpe_trans"] == pytest.approx(e * math.sqrt(2 / (n - 1)))
    assert out["ate"] == pytest.approx(e / math.sqrt(n))


def test_association_by_timestamp():
    gt = _trajectory(n=10)
    # estimate: every second frame, timestamps jittered by 1 ms, plus an unmatched stamp
    keep = np.arange(0, 10, 2)
    ts = np.concatenate([gt.timestamps[keep] + 0.001, [100.0]])
    poses = np.concatenate([gt.poses[keep], gt.poses[:1]])
    ie, ig = T.associate(ts, gt.timestamps, max_diff=0.01)
    np.testing.assert_array_equal(ie, np.arange(5))
    np.testing.assert_array_equal(ig, keep)
    out = T.trajectory_metrics(T.Trajectory(ts, poses), gt)
    assert out["pairs"] == 5 and out["ate"] == pytest.approx(0, abs=1e-9)
    with pytest.raises(ValueError, match="matched"):
        T.trajectory_metrics(T.Trajectory(ts + 50, poses), gt)


def test_depth_known_scale():
    rng = np.random.default_rng(3)
    gt = rng.uniform(0.5, 10, size=(4, 12, 16))
    gt[:, 0, :] = 0  # invalid rows must be ignored
    out = D.depth_metrics(list(gt * 0.2), list(gt))
    assert out["abs_rel"] == pytest.approx(0, abs=1e-12)
    assert out["delta_1.25"] == 1.0
    assert out["scale"] == pytest.approx(5.0)
    assert out["pixels"] == 4 * 11 * 16
    # scale & shift fit an affine prediction exactly
    out = D.depth_metrics(list(gt * 0.5 + 3), list(gt))
    assert out["abs_rel_ss"] == pytest.approx(0, abs=1e-9)
    assert out["delta_1.25_ss"] == 1.0


def test_depth_hand_computed_and_resize():
    # Half the pixels predicted 1.5x too deep, half exact: median ratio is
    # ambiguous, so use 3 exact : 1 off -> scale 1, AbsRel = 0.5/4.
    gt = np.ones((1, 2, 2))
    pred = np.array([[[1.0, 1.0], [1.0, 1.5]]])
    out = D.depth_metrics(pred, gt)
    assert out["scale"] == pytest.approx(1.0)
    assert out["abs_rel"] == pytest.approx(0.125)
    assert out["delta_1.25"] == pytest.approx(0.75)
    # a prediction at half resolution is resized to the GT's
    out = D.depth_metrics([np.full((3, 4), 2.0)], [np.full((6, 8), 4.0)])
    assert out["abs_rel"] == pytest.approx(0, abs=1e-12)
    with pytest.raises(ValueError, match="no valid"):
        D.depth_metrics([np.ones((2, 2))], [np.zeros((2, 2))])


def _sphere(n, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def test_points_identical_and_shifted():
    p = _sphere(2000)
    out = P.point_cloud_metrics(p, p.copy())
    assert out["acc"] == pytest.approx(0, abs=1e-12)
    assert out["comp"] == pytest.approx(0, abs=1e-12)
    assert out["nc"] == pytest.approx(1.0)
    assert out["nc_med"] == pytest.approx(1.0)
    # a plane shifted along its normal: every nearest neighbour is the point below
    g = np.stack(np.meshgrid(np.arange(20.0), np.arange(20.0)), -1).reshape(-1, 2)
    plane = np.concatenate([g, np.zeros((len(g), 1))], 1)
    out = P.point_cloud_metrics(plane + [0, 0, 0.3], plane)
    assert out["acc"] == pytest.approx(0.3)
    assert out["comp"] == pytest.approx(0.3)
    assert out["acc_med"] == pytest.approx(0.3)
    assert out["nc"] == pytest.approx(1.0)


def test_estimated_normals_of_sphere_are_radial():
    p = _sphere(3000)
    n = P.estimate_normals(p, k=20)
    assert np.median(np.abs(np.sum(n * p, axis=1))) > 0.99


def test_nearest_neighbors_torch_fallback_matches(monkeypatch):
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(500, 3)), rng.normal(size=(300, 3))
    d1, i1 = P.nearest_neighbors(a, b)
    monkeypatch.setattr(P, "_have_scipy", lambda: False)
    d2, i2 = P.nearest_neighbors(a, b, chunk=64)
    np.testing.assert_allclose(d1, d2, atol=1e-9)
    np.testing.assert_array_equal(i1, i2)
    d3, i3 = P.nearest_neighbors(a, b, k=4, chunk=64)
    assert d3.shape == (500, 4) and np.all(np.diff(d3, axis=1) >= 0)


def test_rpe_pairs_follow_evo():
    assert [tuple(map(int, p)) for p in zip(*T.rpe_pairs(10, 3))] == [(0, 3), (3, 6), (6, 9)]
    assert [tuple(map(int, p)) for p in zip(*T.rpe_pairs(10, 3, all_pairs=True))] == [
        (i, i + 3) for i in range(7)]
    assert [tuple(map(int, p)) for p in zip(*T.rpe_pairs(4, 1))] == [(0, 1), (1, 2), (2, 3)]
    assert len(T.rpe_pairs(3, 3)[0]) == 0


def test_voxel_grid_starts_half_a_voxel_below_the_minimum():
    # Open3D's grid: [-0.05, 0.05) holds 0, [0.05, 0.15) holds 0.06 and 0.12 (a grid at 0 would pair 0 and 0.06)
    pts = np.array([[0.0, 0.0, 0.0], [0.06, 0.0, 0.0], [0.12, 0.0, 0.0]])
    out = P.voxel_downsample(pts, 0.1)
    np.testing.assert_allclose(np.sort(out[:, 0]), [0.0, 0.09])
