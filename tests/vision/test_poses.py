import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from vision.poses import (
    axis_angle_difference_deg,
    invert,
    is_rigid,
    pose_difference,
    pose_from_xyzrpy,
    pose_to_xyzrpy,
    transform_points,
    wrap_axis_angle_deg,
)

finite = st.floats(-2000, 2000, allow_nan=False)
angle = st.floats(-179, 179, allow_nan=False)


@given(finite, finite, finite, angle, st.floats(-89, 89), angle)
def test_xyzrpy_round_trip(x, y, z, roll, pitch, yaw):
    T = pose_from_xyzrpy([x, y, z, roll, pitch, yaw])
    assert is_rigid(T)
    back = pose_to_xyzrpy(T)
    assert np.allclose(pose_from_xyzrpy(back), T, atol=1e-9)


def test_fixed_axis_xyz_convention_as_in_ros():
    # roll about x first, then pitch about the fixed y, then yaw about the fixed z
    T = pose_from_xyzrpy([0, 0, 0, 90, 0, 90])
    R = Rotation.from_euler("z", 90, degrees=True) * Rotation.from_euler("x", 90, degrees=True)
    assert np.allclose(T[:3, :3], R.as_matrix())
    # camera looking straight down: its z axis is base -z
    down = pose_from_xyzrpy([0, 0, 1000, 180, 0, 0])
    assert np.allclose(down[:3, 2], [0, 0, -1])


def test_invert_and_compose():
    T = pose_from_xyzrpy([100, -20, 300, 10, 20, 30])
    assert np.allclose(invert(T) @ T, np.eye(4))
    p = np.array([[1.0, 2.0, 3.0], [10.0, 0.0, -5.0]])
    assert np.allclose(transform_points(invert(T), transform_points(T, p)), p)


def test_pose_difference_reports_mm_and_degrees():
    a = pose_from_xyzrpy([0, 0, 0, 0, 0, 0])
    b = pose_from_xyzrpy([3, 4, 0, 0, 0, 2.5])
    dt, dr = pose_difference(a, b)
    assert dt == pytest.approx(5.0)
    assert dr == pytest.approx(2.5)


def test_axis_angles_wrap_into_half_open_interval():
    assert wrap_axis_angle_deg(-90.0) == 90.0
    assert wrap_axis_angle_deg(135.0) == -45.0
    assert wrap_axis_angle_deg(90.0) == 90.0
    assert axis_angle_difference_deg(89.0, -89.0) == pytest.approx(2.0)


def test_is_rigid_rejects_scaled_and_malformed():
    T = np.eye(4)
    T[0, 0] = 1.1
    assert not is_rigid(T)
    assert not is_rigid(np.eye(3))
    bad = np.eye(4)
    bad[3, 0] = 1
    assert not is_rigid(bad)
