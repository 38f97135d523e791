"""Eye-in-hand calibration against the simulated D435 (default noise) and on exact synthetic poses.

The rendered views use the D435's 960x540 colour mode with 2x2 anti-aliasing to keep the suite fast;
``bench/calibration.py`` measures the same on the 1280x720 mode with the renderer's defaults.
"""

import json
import re
from datetime import datetime

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivers.world.render import Renderer, default_intrinsics
from drivers.world.scene import Chessboard, Scene
from vision.calibration import (
    ALL_METHODS,
    CALIBRATION_FORMAT,
    BoardSpec,
    board_region_mask,
    calibrate_hand_eye,
    calibrate_single_shot,
    check_motions,
    find_chessboard,
    load_calibration,
    save_calibration,
    solve_hand_eye,
)
from vision.camera import fit_plane, project_from_base
from vision.errors import CalibrationError, NoValidDepth
from vision.frame import Frame
from vision.poses import invert, make_pose, pose_difference, pose_from_xyzrpy, pose_to_xyzrpy

#: Camera on the tool: behind the TCP toward the flange, optical axis along the tool z.
T_TCP_CAM = pose_from_xyzrpy([32.0, -61.5, -118.0, 0.4, -0.3, 90.2])
BOARD = BoardSpec((9, 6), 25.0)
#: The board lies on the table (z = 0); its printed face is the top of a 4 mm plate.
T_BASE_BOARD = pose_from_xyzrpy([450.0, -100.0, 4.0, 0.0, 0.0, 15.0])
SCENE = Scene(chessboard=Chessboard(BOARD.pattern, BOARD.square_mm, T_BASE_BOARD))
BOARD_CENTRE = T_BASE_BOARD @ [100.0, 62.5, 0.0, 1.0]
SCALE = 0.75  # 960x540


def tool_pose(distance: float, tilt: float, tilt_dir: float, spin: float, aim=(0.0, 0.0)) -> np.ndarray:
    """T_base_tcp with the tool pointing down, tilted by `tilt` degrees toward `tilt_dir`, turned by
    `spin` about its axis, and the camera `distance` mm from the board centre (+ `aim`) along its axis."""
    R_tool = (
        Rotation.from_euler("z", tilt_dir, degrees=True)
        * Rotation.from_euler("x", tilt, degrees=True)
        * Rotation.from_euler("x", 180.0, degrees=True)
        * Rotation.from_euler("z", spin, degrees=True)
    )
    R_cam = R_tool * Rotation.from_matrix(T_TCP_CAM[:3, :3])
    centre = BOARD_CENTRE[:3] + np.array([aim[0], aim[1], 0.0]) - distance * R_cam.apply([0.0, 0.0, 1.0])
    return make_pose(R_cam, centre) @ invert(T_TCP_CAM)


def render(T_base_tcp: np.ndarray, seed: int, scene: Scene = SCENE, scale: float = SCALE) -> Frame:
    K, w, h = default_intrinsics()
    K = K.copy()
    K[:2, :2] *= scale
    K[:2, 2] = (K[:2, 2] + 0.5) * scale - 0.5
    r = Renderer(scene).render(
        T_base_tcp @ T_TCP_CAM, K=K, width=round(w * scale), height=round(h * scale), seed=seed, supersample=2
    )
    return r.frame


def true_corners_px(frame: Frame) -> np.ndarray:
    uv, _ = project_from_base(SCENE.chessboard.corners_base(), frame.K, frame.T_base_cam)
    return uv


@pytest.fixture(scope="module")
def views() -> list[tuple[np.ndarray, Frame]]:
    """Ten views 380-520 mm from the board, tilted 12-25 degrees all around, turned all the way round."""
    rng = np.random.default_rng(7)
    out = []
    for k in range(10):
        T = tool_pose(
            rng.uniform(380, 520),
            rng.uniform(12, 25),
            36.0 * k + rng.uniform(-15, 15),
            -180.0 + 72.0 * k + rng.uniform(-10, 10),
            rng.uniform(-15, 15, 2),  # heading 180 - 36 k
        )
        out.append((T, render(T, seed=100 + k)))
    return out


@pytest.fixture(scope="module")
def no_board_frame() -> Frame:
    return render(tool_pose(450, 10, 0, 0), seed=1, scene=Scene(), scale=0.25)


# -- the board and its corners ---------------------------------------------------------------------
def test_board_spec_matches_the_sim_board():
    sim = Chessboard((9, 6), 25.0, np.eye(4))
    assert np.array_equal(BOARD.corners_board(), sim.corners_board())
    assert BOARD.n_corners == 54
    assert BOARD.corners_board()[9].tolist() == [0.0, 25.0, 0.0]


@pytest.mark.parametrize("pattern", [(8, 6), (7, 7), (2, 5)])
def test_board_spec_refuses_patterns_without_one_orientation(pattern):
    with pytest.raises(CalibrationError, match=r"chessboard|pattern"):
        BoardSpec(pattern, 25.0)


def test_corners_are_numbered_like_the_board_at_every_turn_and_sub_pixel(views):
    headings = []
    for T, frame in views:
        found = find_chessboard(frame.color, BOARD.pattern)
        err = np.linalg.norm(found - true_corners_px(frame), axis=1)
        assert err.mean() < 0.1 and err.max() < 0.3
        assert T[2, 2] < -0.9  # the tool points down
        headings.append(np.degrees(np.arctan2(T[1, 0], T[0, 0])))  # of the tool x axis
    gaps = np.diff(np.sort(np.mod(headings, 360.0)))
    assert gaps.max() < 60.0  # the board is seen turned every way in the image


@pytest.mark.parametrize("k", [0, 4, 7])
def test_the_classic_detector_numbers_and_refines_the_same(views, k):
    _, frame = views[k]
    found = find_chessboard(frame.color, BOARD.pattern, detector="classic")
    err = np.linalg.norm(found - true_corners_px(frame), axis=1)
    assert err.mean() < 0.2 and err.max() < 0.5


def test_a_frame_without_a_board_is_refused(no_board_frame):
    with pytest.raises(CalibrationError, match=r"^no chessboard 9x6 found in the colour image$"):
        find_chessboard(no_board_frame.color, (9, 6))
    with pytest.raises(CalibrationError, match="no chessboard"):
        calibrate_single_shot(no_board_frame, np.eye(4), BOARD, T_BASE_BOARD)


# -- single shot ----------------------------------------------------------------------------------
@pytest.mark.parametrize("k", [0, 3, 6])
@pytest.mark.parametrize("method", ["pnp", "depth"])
def test_single_shot_is_within_1_mm_and_0_2_degrees(views, k, method):
    T_base_tcp, frame = views[k]
    result = calibrate_single_shot(frame, T_base_tcp, BOARD, T_BASE_BOARD, method=method)
    d_mm, d_deg = pose_difference(T_TCP_CAM, result.T_tcp_cam)
    assert d_mm < 1.0 and d_deg < 0.2
    assert result.method == method and result.n_corners == 54
    assert pose_difference(T_base_tcp @ T_TCP_CAM, result.T_base_cam)[0] == pytest.approx(d_mm, abs=1e-6)
    assert result.reprojection_rms_px < 0.2
    if method == "depth":
        assert 0.0 < result.rms_mm < 0.5  # depth corners fit the known board to a fraction of a mm
    else:
        assert result.rms_mm < 1e-6  # PnP corners are a rigid copy of the board


def test_depth_path_needs_depth_on_the_board(views):
    T_base_tcp, frame = views[0]
    corners = find_chessboard(frame.color, BOARD.pattern)
    depth = frame.depth_mm.copy()
    depth[board_region_mask(corners, frame.shape)] = 0.0
    holed = Frame(depth_mm=depth, color=frame.color, K=frame.K, T_base_cam=frame.T_base_cam)
    with pytest.raises(NoValidDepth, match="chessboard region"):
        calibrate_single_shot(holed, T_base_tcp, BOARD, T_BASE_BOARD, method="depth", corners_px=corners)
    ok = calibrate_single_shot(holed, T_base_tcp, BOARD, T_BASE_BOARD, method="pnp", corners_px=corners)
    assert pose_difference(T_TCP_CAM, ok.T_tcp_cam)[0] < 1.0


def test_depth_path_refuses_a_board_of_the_wrong_size(views):
    T_base_tcp, frame = views[0]
    with pytest.raises(CalibrationError, match="residual"):
        calibrate_single_shot(frame, T_base_tcp, BoardSpec((9, 6), 24.0), T_BASE_BOARD, method="depth")


def test_fit_plane_ignores_outliers():
    rng = np.random.default_rng(0)
    n = np.array([0.1, -0.2, -1.0]) / np.linalg.norm([0.1, -0.2, -1.0])
    e1 = np.cross(n, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    p0 = np.array([10.0, 20.0, 450.0])
    ab = rng.uniform(-100, 100, (5000, 2))
    pts = p0 + ab[:, :1] * e1 + ab[:, 1:] * e2 + rng.normal(0, 0.75, (5000, 1)) * n
    pts[:1000] += rng.uniform(5, 60, (1000, 1)) * n  # flying pixels, all on one side
    point, normal = fit_plane(pts)
    assert np.degrees(np.arccos(abs(normal @ n))) < 0.05
    assert abs((point - p0) @ n) < 0.1
    assert normal @ point < 0  # toward the camera at the origin


# -- multi-pose hand-eye ---------------------------------------------------------------------------
def synthetic(T_base_tcp: list[np.ndarray]) -> list[np.ndarray]:
    """Exact board poses in the camera for tool poses (no image, no noise)."""
    return [invert(T @ T_TCP_CAM) @ T_BASE_BOARD for T in T_base_tcp]


def test_every_solver_gets_the_conventions_right_on_exact_poses():
    rng = np.random.default_rng(1)
    tcp = [
        tool_pose(rng.uniform(380, 520), rng.uniform(12, 25), rng.uniform(0, 360), rng.uniform(-100, 100))
        for _ in range(6)
    ]
    result = solve_hand_eye(tcp, synthetic(tcp), BOARD)
    assert set(result.residuals) == set(ALL_METHODS)
    for name, r in result.residuals.items():
        assert r.ok, name
        d_mm, d_deg = pose_difference(T_TCP_CAM, r.T_tcp_cam)
        assert d_mm < 1e-6 and d_deg < 1e-6, name
        assert r.holdout_rms_mm < 1e-6 and r.fit_rms_mm < 1e-6
    assert pose_difference(T_BASE_BOARD, result.T_base_board)[0] < 1e-6
    assert result.n_views == 6


def test_a_solver_that_is_silently_wrong_is_caught_by_the_hold_out():
    # On these exact poses some of OpenCV's solvers (5.1: Andreff, Li) return a translation that is off by
    # more than 100 mm without an error; the held-out views show it and the method is not chosen.
    tcp = [tool_pose(450, t, d, s) for t, d, s in [(0, 0, 0), (20, 0, 40), (20, 120, -50), (25, 240, 60), (15, 60, 90)]]
    result = solve_hand_eye(tcp, synthetic(tcp), BOARD)
    wrong = 0
    for r in result.residuals.values():
        if r.ok and pose_difference(T_TCP_CAM, r.T_tcp_cam)[0] > 1.0:
            wrong += 1
            assert r.holdout_rms_mm > 1.0
    assert wrong >= 1
    assert pose_difference(T_TCP_CAM, result.T_tcp_cam)[0] < 1e-6


def test_a_failing_solver_is_reported_not_raised():
    # Two motions only: OpenCV's Andreff solver cannot normalise its rotation; the others can.
    tcp = [
        pose_from_xyzrpy([500, 0, 400, 180, 0, 0]),
        pose_from_xyzrpy([500, 0, 400, 170, 0, 0]),
        pose_from_xyzrpy([500, 0, 400, 180, 10, 0]),
    ]
    result = solve_hand_eye(tcp, synthetic(tcp), BOARD)
    failed = {name: r for name, r in result.residuals.items() if not r.ok}
    assert "ANDREFF" in failed and failed["ANDREFF"].error
    assert failed["ANDREFF"].summary()["holdout_rms_mm"] is None
    assert result.method not in failed
    assert pose_difference(T_TCP_CAM, result.T_tcp_cam)[0] < 1e-6
    best = result.residuals[result.method]
    assert np.isnan(best.holdout_rms_mm)  # 3 views: ranked by the fit residual


def test_poses_turning_about_one_axis_are_refused():
    tcp = [tool_pose(450, 0, 0, spin) for spin in (0, 30, 60, 90, 120)]
    with pytest.raises(CalibrationError, match="two different axes"):
        solve_hand_eye(tcp, synthetic(tcp), BOARD)
    assert check_motions([tool_pose(450, 20, d, s) for d, s in [(0, 0), (90, 40), (200, -30)]]) > 10.0


def test_ten_views_are_within_0_5_mm_and_0_1_degrees(views):
    result = calibrate_hand_eye(views, BOARD)
    d_mm, d_deg = pose_difference(T_TCP_CAM, result.T_tcp_cam)
    assert d_mm < 0.5 and d_deg < 0.1
    b_mm, b_deg = pose_difference(T_BASE_BOARD, result.T_base_board)
    assert b_mm < 0.5 and b_deg < 0.1
    assert result.n_views == 10 and set(result.residuals) == set(ALL_METHODS)
    ok = {name: r for name, r in result.residuals.items() if r.ok}
    assert result.method == min(ok, key=lambda name: ok[name].holdout_rms_mm)
    best = result.residuals[result.method]
    assert 0.0 < best.holdout_rms_mm < 0.5 and 0.0 < best.holdout_rot_deg < 0.1
    assert best.fit_rms_mm <= best.holdout_rms_mm


def test_a_view_without_the_board_is_named(views, no_board_frame):
    bad = [*views[:3], (views[3][0], no_board_frame)]
    with pytest.raises(CalibrationError, match=r"^view 3: no chessboard 9x6 found"):
        calibrate_hand_eye(bad, BOARD)


# -- the calibration file --------------------------------------------------------------------------
@pytest.fixture
def exact_result():
    tcp = [tool_pose(450, t, d, s) for t, d, s in [(0, 0, 0), (20, 0, 40), (20, 120, -60), (25, 240, 150)]]
    return solve_hand_eye(tcp, synthetic(tcp), BOARD)


def test_file_round_trip(tmp_path, exact_result):
    path = save_calibration(
        tmp_path / "cal" / "hand_eye.json",
        exact_result,
        camera_serial="213622070123",
        tool="vacuum_gripper",
        date="2024-05-02T10:31:00",
    )
    data = json.loads(path.read_text())
    assert data["format"] == CALIBRATION_FORMAT and data["version"] == 1
    assert data["date"] == "2024-05-02T10:31:00" and data["method"] == exact_result.method
    xyzrpy = data["T_tcp_cam_xyzrpy"]
    assert [xyzrpy[k] for k in ("x", "y", "z", "roll", "pitch", "yaw")] == pytest.approx(
        [32.0, -61.5, -118.0, 0.4, -0.3, 90.2], abs=1e-6
    )
    assert data["residuals"]["n_views"] == 4 and set(data["residuals"]["methods"]) == set(ALL_METHODS)
    record = load_calibration(path, camera_serial="213622070123", tool="vacuum_gripper")
    assert np.allclose(record.T_tcp_cam, exact_result.T_tcp_cam, atol=1e-12)
    assert (record.camera_serial, record.tool, record.method) == ("213622070123", "vacuum_gripper", exact_result.method)
    assert record.residuals == data["residuals"]


def test_single_shot_result_is_saved_too(tmp_path, views):
    T_base_tcp, frame = views[0]
    result = calibrate_single_shot(frame, T_base_tcp, BOARD, T_BASE_BOARD, method="depth")
    path = save_calibration(
        tmp_path / "c.json", result, camera_serial="A1", tool="extruder", date=datetime(2024, 5, 2, 10, 31)
    )
    record = load_calibration(path, camera_serial="A1", tool="extruder")
    assert record.method == "depth" and record.date == "2024-05-02T10:31:00"
    assert record.residuals["rms_mm"] == pytest.approx(result.rms_mm)


def test_a_file_for_another_camera_or_tool_is_refused(tmp_path, exact_result):
    path = save_calibration(
        tmp_path / "c.json", exact_result, camera_serial="A1", tool="vacuum_gripper", date="2024-05-02"
    )
    with pytest.raises(CalibrationError, match=r"camera 'A1', not this camera 'B2'"):
        load_calibration(path, camera_serial="B2", tool="vacuum_gripper")
    with pytest.raises(CalibrationError, match=r"tool 'vacuum_gripper', not the current tool 'extruder'"):
        load_calibration(path, camera_serial="A1", tool="extruder")


def _edit(path, **changes):
    data = json.loads(path.read_text())
    for key, value in changes.items():
        if value is None:
            del data[key]
        else:
            data[key] = value
    path.write_text(json.dumps(data))


@pytest.mark.parametrize(
    ("changes", "problem"),
    [
        ({"version": 2}, "unsupported calibration file version 2"),
        ({"format": "something-else"}, "not a calibration file"),
        ({"T_tcp_cam": None}, "missing key"),
        ({"T_tcp_cam": [[1, 0, 0, 0], [0, 2, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "rigid"),
        ({"T_tcp_cam": "eye"}, "4x4"),
        ({"T_tcp_cam_xyzrpy": {"x": 0, "y": 0, "z": 0, "roll": 0, "pitch": 0, "yaw": 0}}, "disagree"),
        ({"T_tcp_cam_xyzrpy": [0, 0, 0, 0, 0, 0]}, "T_tcp_cam_xyzrpy"),
        ({"date": "yesterday"}, "ISO 8601"),
        ({"camera_serial": 42}, "camera_serial"),
    ],
)
def test_a_malformed_file_is_refused_naming_file_and_problem(tmp_path, exact_result, changes, problem):
    path = save_calibration(tmp_path / "c.json", exact_result, camera_serial="A1", tool="t", date="2024-05-02")
    _edit(path, **changes)
    with pytest.raises(CalibrationError) as info:
        load_calibration(path, camera_serial="A1", tool="t")
    assert str(info.value).startswith(f"{path}: ") and problem in str(info.value)


@pytest.mark.parametrize("text", ["", "{not json", "[1, 2]"])
def test_a_file_that_is_not_a_calibration_is_refused(tmp_path, text):
    path = tmp_path / "c.json"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=f"^{re.escape(str(path))}: "):
        load_calibration(path, camera_serial="A1", tool="t")


def test_a_missing_file_is_named(tmp_path):
    path = tmp_path / "missing.json"
    with pytest.raises(CalibrationError, match=f"^{re.escape(str(path))}: no such calibration file$"):
        load_calibration(path, camera_serial="A1", tool="t")


def test_xyzrpy_in_the_file_is_the_person_facing_pose(tmp_path, exact_result):
    path = save_calibration(tmp_path / "c.json", exact_result, camera_serial="A1", tool="t", date="2024-05-02")
    xyzrpy = json.loads(path.read_text())["T_tcp_cam_xyzrpy"]
    assert np.allclose(pose_from_xyzrpy(list(xyzrpy.values())), exact_result.T_tcp_cam, atol=1e-9)
    assert list(xyzrpy.values()) == pytest.approx(pose_to_xyzrpy(exact_result.T_tcp_cam).tolist())
