"""Pose interpolation between timestamped samples, and profiles placed in the base frame with it."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vision.errors import VisionError
from vision.poses import make_pose, pose_from_xyzrpy
from vision.profiles import ProfileBatch
from vision.trajectory import (
    SPAN_TOLERANCE_S,
    interpolate_poses,
    profile_recording,
    profiles_to_base,
    scan_poses,
    sensor_poses,
)


def _samples(m=7, seed=0):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.01, 0.03, m)) + 5.0  # irregular, as a logger's timestamps are
    R = Rotation.random(m, random_state=seed)
    T = np.stack([make_pose(R[i], rng.uniform(-500, 500, 3)) for i in range(m)])
    return t, T


def test_slerp_and_linear_position_between_samples_match_the_definition():
    t, T = _samples()
    rng = np.random.default_rng(1)
    tq = np.sort(rng.uniform(t[0], t[-1], 50))
    out = interpolate_poses(t, T, tq)
    for q, Tq in zip(tq, out, strict=True):
        j = int(np.searchsorted(t, q, side="right") - 1)
        j = min(j, len(t) - 2)
        f = (q - t[j]) / (t[j + 1] - t[j])
        # truth: slerp is the first rotation turned by the fraction f of the relative rotation's rotation vector
        R0, R1 = Rotation.from_matrix(T[j, :3, :3]), Rotation.from_matrix(T[j + 1, :3, :3])
        truth = R0 * Rotation.from_rotvec(f * (R0.inv() * R1).as_rotvec())
        assert (Rotation.from_matrix(Tq[:3, :3]).inv() * truth).magnitude() < 1e-9
        assert np.allclose(Tq[:3, 3], (1 - f) * T[j, :3, 3] + f * T[j + 1, :3, 3], atol=1e-9)
        assert np.allclose(Tq[3], [0, 0, 0, 1])


def test_at_the_samples_the_samples_come_back():
    t, T = _samples()
    assert np.allclose(interpolate_poses(t, T, t), T, atol=1e-9)


def test_a_quarter_turn_halfway_is_an_eighth_turn():
    T0 = pose_from_xyzrpy([0, 0, 100, 180, 0, 0])
    T1 = pose_from_xyzrpy([100, 20, 100, 180, 0, 90])
    mid = interpolate_poses(np.array([0.0, 2.0]), np.stack([T0, T1]), np.array([1.0]))[0]
    assert np.allclose(mid[:3, 3], [50, 10, 100])
    angle = Rotation.from_matrix(T0[:3, :3].T @ mid[:3, :3]).magnitude()
    assert np.degrees(angle) == pytest.approx(45.0)


def test_queries_just_past_the_ends_hold_the_end_pose_and_further_out_are_refused():
    t, T = _samples()
    eps = 0.5 * SPAN_TOLERANCE_S
    out = interpolate_poses(t, T, np.array([t[0] - eps, t[-1] + eps]))
    assert np.allclose(out[0], T[0]) and np.allclose(out[1], T[-1])
    with pytest.raises(VisionError, match="outside the sampled span"):
        interpolate_poses(t, T, np.array([t[0], t[-1] + 3 * SPAN_TOLERANCE_S]))
    with pytest.raises(VisionError, match="outside the sampled span"):
        interpolate_poses(t, T, np.array([t[0] - 0.1]))
    # a caller that knows better may widen it
    assert interpolate_poses(t, T, np.array([t[-1] + 0.05]), tolerance_s=0.1).shape == (1, 4, 4)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda t, T: (t[::-1].copy(), T), "not strictly increasing"),
        (lambda t, T: (np.r_[t[:3], t[2], t[4:]], T), "not strictly increasing"),
        (lambda t, T: (np.r_[np.nan, t[1:]], T), "NaN"),
        (lambda t, T: (t, T[:-1]), "to match"),
        (lambda t, T: (t, T[:, :3, :]), "to match"),
        (lambda t, T: (t, np.where(np.arange(len(t))[:, None, None] == 2, 2 * T, T)), "sample 2 is not a rigid"),
        (lambda t, T: (t[:0], T[:0]), "M >= 1"),
    ],
)
def test_bad_samples_are_refused(change, match):
    t, T = _samples()
    t2, T2 = change(t, T)
    with pytest.raises(VisionError, match=match):
        interpolate_poses(t2, T2, np.array([t[1]]))


def test_one_sample_answers_at_its_time_only():
    t, T = _samples(1)
    assert np.allclose(interpolate_poses(t, T, t), T)
    with pytest.raises(VisionError, match="outside"):
        interpolate_poses(t, T, t + 0.01)


def test_profiles_to_base_on_a_known_pose_and_nan_stays_nan():
    # the TCP straight above (100, 50) looking down; the sensor 30 mm further along TCP x, its line along TCP -y
    T_base_tcp = pose_from_xyzrpy([100, 50, 300, 180, 0, 0])
    T_tcp_sensor = pose_from_xyzrpy([30, 0, 0, 0, 0, -90])
    t_pose = np.array([0.0, 1.0])
    T_pose = np.stack([T_base_tcp, T_base_tcp])
    xz = np.array([[[2.0, 65.0], [-1.0, 70.0], [np.nan, np.nan], [3.0, np.nan]]])
    pts = profiles_to_base(ProfileBatch(np.array([0.5]), xz), t_pose, T_pose, T_tcp_sensor)
    # TCP x = base x, TCP y = base -y, TCP z = base -z; sensor x = TCP -y = base +y
    assert np.allclose(pts[0, 0], [130, 52, 235])
    assert np.allclose(pts[0, 1], [130, 49, 230])
    assert np.all(np.isnan(pts[0, 2])) and np.all(np.isnan(pts[0, 3]))
    T_s = sensor_poses(np.array([0.5]), t_pose, T_pose, T_tcp_sensor)[0]
    assert np.allclose(T_s, T_base_tcp @ T_tcp_sensor)


def test_a_moving_sensor_places_each_profile_with_its_own_pose():
    t_pose = np.array([0.0, 1.0])
    T_pose = np.stack([pose_from_xyzrpy([0, 0, 100, 180, 0, 0]), pose_from_xyzrpy([50, 0, 100, 180, 0, 0])])
    batch = ProfileBatch(np.array([0.0, 0.5, 1.0]), np.tile([[[0.0, 100.0]]], (3, 1, 1)))
    rec = profile_recording(batch, t_pose, T_pose, np.eye(4))
    assert np.allclose(rec.points[:, 0], [[0, 0, 0], [25, 0, 0], [50, 0, 0]])
    assert rec.xz is not None and np.array_equal(rec.xz, batch.xz)
    assert rec.T_base_sensor is not None and np.allclose(rec.T_base_sensor[1, :3, 3], [25, 0, 100])


def test_a_bad_mounting_is_refused():
    batch = ProfileBatch(np.array([0.5]), np.zeros((1, 3, 2)))
    with pytest.raises(VisionError, match="T_tcp_sensor"):
        profiles_to_base(batch, np.array([0.0, 1.0]), np.stack([np.eye(4)] * 2), np.ones((4, 4)))


def test_scan_poses_follow_a_bent_path_looking_down_the_line_across_it():
    path = np.array([[0.0, 0.0, 5.0], [100.0, 0.0, 5.0], [100.0, 100.0, 15.0]])
    poses = scan_poses(path, 80.0, lead_mm=10.0)
    assert len(poses) == 3
    # led 10 mm beyond the ends along the path, at the ends' height; the corner at its own point
    assert np.allclose([T[:3, 3] for T in poses], [[-10.0, 0.0, 85.0], [100.0, 0.0, 85.0], [100.0, 110.0, 95.0]])
    for T, along in zip(poses, ([1.0, 0.0], np.array([1.0, 1.0]) / np.sqrt(2.0), [0.0, 1.0]), strict=True):
        assert np.allclose(T[:3, 1], [*along, 0.0])  # sensor y along the path (the corner: the mean)
        assert np.allclose(T[:3, 0], [-along[1], along[0], 0.0])  # the laser line across it, pointing left
        assert np.allclose(T[:3, 2], [0.0, 0.0, -1.0])  # looking down


def test_scan_poses_over_a_surface_in_steps_and_a_range():
    path = np.array([[0.0, 0.0], [60.0, 0.0]])

    def surface(x, y):
        return 10.0 - x**2 / 4000.0

    poses = scan_poses(path, 65.0, surface_z=surface, step_mm=10.0, s_range=(5.0, 55.0))
    assert np.allclose([T[0, 3] for T in poses], [5, 15, 25, 35, 45, 55])
    assert np.allclose([T[2, 3] for T in poses], [surface(T[0, 3], 0.0) + 65.0 for T in poses])
    assert len(scan_poses(path, 65.0)) == 2  # not cut without a step


@pytest.mark.parametrize(
    ("path", "kw", "match"),
    [
        ([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [10.0, 0.0, 0.0]], {}, "repeated point"),
        ([[0.0, 0.0, 0.0]], {}, "K >= 2"),
        ([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]], {"s_range": (-1.0, 5.0)}, "not within the path's 0..10 mm"),
    ],
)
def test_scan_poses_refuse_a_bad_path_or_range(path, kw, match):
    with pytest.raises(VisionError, match=match):
        scan_poses(np.array(path), 80.0, **kw)
