"""Views for a multi-pose hand-eye calibration (``vision.calibration_poses``) and the solve's report
(``vision.calibration``: the motions' conditioning, the residuals per view and method, the refusals, the pictures),
on exact synthetic poses."""

import itertools
import json
import math

import numpy as np
import pytest

from vision.calibration import (
    BoardSpec,
    SolveLimits,
    draw_calibration_view,
    draw_residual_table,
    hand_eye_report,
    load_calibration,
    motion_conditioning,
    refusals,
    reprojection_px,
    save_calibration,
    solve_hand_eye,
)
from vision.calibration_poses import (
    TURNS_DEG,
    ViewSpec,
    board_centre,
    board_margin_px,
    fit_view,
    look_frame,
    plan_views,
    view_pose,
    view_specs,
)
from vision.camera import intrinsics, project
from vision.errors import CalibrationError
from vision.poses import invert, pose_difference, pose_from_xyzrpy, transform_points

BOARD = BoardSpec((9, 6), 25.0)
T_BASE_BOARD = pose_from_xyzrpy([450.0, -100.0, 4.0, 0.0, 0.0, 15.0])
CENTRE = (T_BASE_BOARD @ [100.0, 62.5, 0.0, 1.0])[:3]
#: A camera looking straight down over the board, its x along base x (the profile's calibration view).
T_REF = pose_from_xyzrpy([CENTRE[0], CENTRE[1], 424.0, 180.0, 0.0, 0.0])
K, W, H = intrinsics(909.0, 909.0, 639.5, 359.5), 1280, 720
T_TCP_CAM = pose_from_xyzrpy([32.0, -61.5, -118.0, 0.4, -0.3, 90.2])


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(np.clip(c, -1.0, 1.0)))


# -- the views ---------------------------------------------------------------------------------------
def test_the_look_frame_sits_at_the_board_centre_looking_into_it_aligned_with_the_reference_camera():
    look = look_frame(T_BASE_BOARD, BOARD, T_REF)
    assert np.allclose(look[:3, 3], CENTRE)
    assert np.allclose(look[:3, 2], -T_BASE_BOARD[:3, 2])  # into the printed face
    assert np.allclose(look[:3, 0], T_REF[:3, 0], atol=1e-12)  # the reference looks along the normal already
    assert np.allclose(board_centre(BOARD), [100.0, 62.5, 0.0])
    with pytest.raises(CalibrationError, match="along the board's normal"):
        look_frame(T_BASE_BOARD, BOARD, pose_from_xyzrpy([0, 0, 0, 0, 90, 0]))  # its x axis straight down


@pytest.mark.parametrize(
    "spec", [ViewSpec(0.0, 0.0, 0.0, 400.0), ViewSpec(25.0, 60.0, 45.0, 500.0), ViewSpec(15.0, 200.0, -90.0, 350.0)]
)
def test_a_view_looks_at_the_board_centre_from_its_distance_tilted_from_the_normal_by_its_tilt(spec):
    T = view_pose(look_frame(T_BASE_BOARD, BOARD, T_REF), spec)
    to_centre = CENTRE - T[:3, 3]
    assert np.linalg.norm(to_centre) == pytest.approx(spec.distance_mm)
    assert _angle_deg(T[:3, 2], to_centre) < 1e-6  # the optical axis goes through the board's centre
    assert _angle_deg(T[:3, 2], -T_BASE_BOARD[:3, 2]) == pytest.approx(spec.tilt_deg)


def test_the_turn_is_about_the_optical_axis_and_the_azimuth_says_which_way_the_camera_swings():
    look = look_frame(T_BASE_BOARD, BOARD, T_REF)
    a, b = view_pose(look, ViewSpec(20.0, 30.0, 0.0, 400.0)), view_pose(look, ViewSpec(20.0, 30.0, 70.0, 400.0))
    assert np.allclose(a[:3, 3], b[:3, 3]) and np.allclose(a[:3, 2], b[:3, 2])
    assert pose_difference(a, b)[1] == pytest.approx(70.0)
    # a swing about the look frame's x axis (azimuth 0) moves the camera along its y axis, not its x axis
    swung = view_pose(look, ViewSpec(20.0, 0.0, 0.0, 400.0))[:3, 3] - view_pose(look, ViewSpec(0, 0, 0, 400.0))[:3, 3]
    assert abs(swung @ look[:3, 0]) < 1e-9 and abs(swung @ look[:3, 1]) > 100.0


def test_the_views_start_at_the_centre_then_two_small_perpendicular_tilts_then_spread_tilts_and_turns():
    specs = view_specs(40, 420.0)
    assert len(specs) == 40 and all(s.distance_mm == 420.0 for s in specs)
    assert specs[0] == ViewSpec(0.0, 0.0, 0.0, 420.0)
    assert [(s.tilt_deg, s.azimuth_deg, s.turn_deg) for s in specs[1:3]] == [(15.0, 0.0, 0.0), (15.0, 90.0, 0.0)]
    rest = specs[3:]
    assert all(15.0 <= s.tilt_deg <= 30.0 for s in rest) and all(abs(s.turn_deg) <= 90.0 for s in rest)
    assert max(s.tilt_deg for s in rest) - min(s.tilt_deg for s in rest) > 12.0
    # any three successive views come from all round the board (no gap of 180 degrees between them), any
    # eight within 55 degrees of each other
    for window, gap in ((3, 140.0), (8, 55.0)):
        for k in range(len(rest) - window + 1):
            a = np.sort([s.azimuth_deg for s in rest[k : k + window]])
            assert np.diff(np.r_[a, a[0] + 360.0]).max() < gap
    turns = [s.turn_deg for s in rest[: len(TURNS_DEG)]]
    assert max(abs(a - b) for a, b in itertools.pairwise(turns)) <= 60.0  # the wrist turns gently
    assert view_specs(2, 420.0) == specs[:2]
    with pytest.raises(CalibrationError):
        view_specs(0)


def test_the_board_margin_is_how_far_inside_the_image_the_board_lies():
    look = look_frame(T_BASE_BOARD, BOARD)  # the camera's x along the board's
    T = view_pose(look, ViewSpec(0.0, 0.0, 0.0, 420.0))
    margin = board_margin_px(T, T_BASE_BOARD, BOARD, K, W, H)
    # the squares with a quiet zone of half a square: 275 x 200 mm, seen from 420 mm: 200 mm across 720 px
    expected = min((W - 1 - 909.0 * 275.0 / 420.0) / 2.0, (H - 1 - 909.0 * 200.0 / 420.0) / 2.0)
    assert margin == pytest.approx(expected, abs=1e-6)
    shifted = T.copy()
    shifted[:3, 3] += [0.0, 150.0, 0.0]  # the board half out of the image
    assert board_margin_px(shifted, T_BASE_BOARD, BOARD, K, W, H) < 0
    behind = view_pose(look, ViewSpec(0.0, 0.0, 0.0, -420.0))  # the camera under the table, looking away
    assert board_margin_px(behind, T_BASE_BOARD, BOARD, K, W, H) == -math.inf
    back = T_BASE_BOARD @ pose_from_xyzrpy([100, 62.5, -420, 0, 0, 0])  # seeing the board's back
    assert board_margin_px(back, T_BASE_BOARD, BOARD, K, W, H) == -math.inf


def test_a_view_the_board_does_not_fit_in_is_backed_off_or_given_up():
    look = look_frame(T_BASE_BOARD, BOARD, T_REF)
    steep = ViewSpec(30.0, 45.0, 45.0, 330.0)
    assert board_margin_px(view_pose(look, steep), T_BASE_BOARD, BOARD, K, W, H) < 0
    fitted = fit_view(steep, look, T_BASE_BOARD, BOARD, K, W, H, margin_mm=10.0)
    assert fitted is not None
    spec, T = fitted
    assert steep.distance_mm < spec.distance_mm <= 1.6 * steep.distance_mm
    assert (spec.tilt_deg, spec.azimuth_deg, spec.turn_deg) == (30.0, 45.0, 45.0)
    assert board_margin_px(T, T_BASE_BOARD, BOARD, K, W, H) >= 909.0 * 10.0 / spec.distance_mm
    assert fit_view(steep, look, T_BASE_BOARD, BOARD, K, W, H, margin_mm=10.0, max_backoff=1.0) is None
    easy = ViewSpec(0.0, 0.0, 0.0, 420.0)
    assert fit_view(easy, look, T_BASE_BOARD, BOARD, K, W, H, margin_mm=10.0)[0] == easy


def test_plan_views_takes_the_first_that_fit_and_are_not_refused_and_says_why_the_others_are_not():
    look = look_frame(T_BASE_BOARD, BOARD, T_REF)
    specs = view_specs(12, 420.0)

    def refuse(T_base_cam: np.ndarray) -> str | None:
        return "out of reach" if T_base_cam[0, 3] > CENTRE[0] + 100.0 else None

    views, left_out = plan_views(specs, look, T_BASE_BOARD, BOARD, K, W, H, 10.0, n=6, refuse=refuse)
    assert len(views) == 6
    assert all(T[0, 3] <= CENTRE[0] + 100.0 for _, T in views)
    assert left_out and all(why == "out of reach" for _, why in left_out)
    assert [s for s, _ in views][:3] == specs[:3]


def test_a_view_spec_reads_back_what_it_writes_and_nothing_else():
    spec = ViewSpec(22.5, 137.5, -45.0, 431.25)
    assert ViewSpec.from_json(json.loads(json.dumps(spec.to_json()))) == spec
    for bad in (
        None,
        {"tilt_deg": 1},
        spec.to_json() | {"tilt_deg": "x"},
        spec.to_json() | {"tilt_deg": 95.0},
        spec.to_json() | {"distance_mm": 0},
        spec.to_json() | {"turn_deg": True},
        spec.to_json() | {"more": 1},
    ):
        with pytest.raises(CalibrationError):
            ViewSpec.from_json(bad)


# -- the solve's report --------------------------------------------------------------------------------
def _views(specs: list[ViewSpec]) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Exact views: the tool poses, the board in the camera, the corners' pixels."""
    look = look_frame(T_BASE_BOARD, BOARD, T_REF)
    tcps, cams, uvs = [], [], []
    for spec in specs:
        T_cam = view_pose(look, spec)
        tcps.append(T_cam @ invert(T_TCP_CAM))
        cams.append(invert(T_cam) @ T_BASE_BOARD)
        uv, _ = project(transform_points(cams[-1], BOARD.corners_board()), K)
        uvs.append(uv)
    return tcps, cams, uvs


def test_the_conditioning_says_how_far_and_about_how_different_axes_the_tool_turns():
    tcps, _, _ = _views(view_specs(8, 420.0))
    c = motion_conditioning(tcps)
    assert c.rotation_spread_deg > 60.0 and c.axis_angle_deg > 80.0 and c.motions == 28
    about_x = [T_REF @ pose_from_xyzrpy([0, 0, 0, a, 0, 0]) for a in (0.0, 10.0, 20.0, 30.0)]
    c1 = motion_conditioning(about_x)
    assert c1.rotation_spread_deg == pytest.approx(30.0) and c1.axis_angle_deg == pytest.approx(0.0, abs=1e-6)
    assert motion_conditioning(about_x[:1]).motions == 0
    assert c1.summary() == {"rotation_spread_deg": 30.0, "axis_angle_deg": 0.0, "motions": 6}


def test_the_report_gives_every_method_its_residuals_per_view_and_its_reprojection():
    tcps, cams, uvs = _views(view_specs(8, 420.0))
    cal = solve_hand_eye(tcps, cams, BOARD)
    report = hand_eye_report(cal, tcps, cams, uvs, BOARD, K)
    assert set(report.methods) == set(cal.residuals) and report.best.method == cal.method
    for rep in report.methods.values():
        assert rep.ok and rep.view_mm.shape == rep.view_px.shape == (8,)
    for name in ("TSAI", "PARK", "HORAUD", "DANIILIDIS", "SHAH"):  # exact on exact views
        rep = report.methods[name]
        assert rep.reprojection_px < 1e-6 and rep.view_mm.max() < 1e-6 and rep.view_deg.max() < 1e-6
        assert pose_difference(rep.T_base_board, T_BASE_BOARD)[0] < 1e-6
    # Andreff's and Li's linear systems are not, at these lengths in mm: the report shows it, the hold-out passes them
    for name in ("ANDREFF", "LI"):
        rep = report.methods[name]
        assert rep.reprojection_px > 1.0 and rep.score_mm > 100 * report.best.score_mm
    assert report.best.reprojection_px < 1e-6 and refusals(report) == []
    s = json.loads(json.dumps(report.summary()))
    assert s["method"] == cal.method and s["n_views"] == 8
    assert set(s["methods"][cal.method]) >= {"ok", "fit_mm", "fit_deg", "holdout_mm", "holdout_deg", "px", "T_tcp_cam"}
    assert np.allclose(reprojection_px(T_TCP_CAM, T_BASE_BOARD, tcps, uvs, BOARD, K), 0.0, atol=1e-6)


def test_a_view_the_robot_reported_wrongly_stands_out_and_a_poor_solve_is_refused_with_the_reason():
    tcps, cams, uvs = _views(view_specs(8, 420.0))
    tcps[5] = tcps[5] @ pose_from_xyzrpy([3.0, 0.0, 0.0, 0.0, 0.3, 0.0])  # the arm was not where it said
    report = hand_eye_report(solve_hand_eye(tcps, cams, BOARD), tcps, cams, uvs, BOARD, K)
    assert int(np.argmax(report.best.view_mm)) == 5 and int(np.argmax(report.best.view_px)) == 5
    reasons = refusals(report, SolveLimits(max_mm=0.5, max_deg=0.05, max_px=0.5))
    assert any("hold-out residual" in r and "limit 0.5 mm" in r for r in reasons)
    assert any("reprojection error" in r for r in reasons)
    # views turned about one axis only do not condition the solve
    about = [T_REF @ pose_from_xyzrpy([0, 0, 0, 0, 0, a]) for a in (0.0, 30.0, 60.0, 90.0)]
    c = [invert(T @ T_TCP_CAM) @ T_BASE_BOARD for T in about]
    with pytest.raises(CalibrationError, match="two different axes"):
        solve_hand_eye(about, c, BOARD)


def test_the_pictures_draw_the_view_and_tabulate_the_residuals():
    tcps, cams, uvs = _views(view_specs(5, 420.0))
    report = hand_eye_report(solve_hand_eye(tcps, cams, BOARD), tcps, cams, uvs, BOARD, K)
    grey = np.full((H, W, 3), 90, np.uint8)
    img = draw_calibration_view(grey, BOARD, K, None, uvs[0], cams[0], "view_00: 0.00 px")
    assert img.shape == grey.shape and img.dtype == np.uint8
    changed = np.any(img != grey, axis=2)
    u, v = np.round(uvs[0][0]).astype(int)
    assert changed[v - 3 : v + 4, u - 3 : u + 4].any()  # a corner is marked where it was found
    assert changed[:60].any()  # the label
    plain = draw_calibration_view(grey, BOARD, K)  # a skipped view: nothing but the image
    assert np.array_equal(plain, grey)
    table = draw_residual_table(report, [f"view_{k:02d}" for k in range(5)])
    assert table.ndim == 3 and table.shape[0] >= 52 + 44 * (len(report.methods) + 1)
    assert table.shape[1] >= 150 + 86 * 5


def test_a_calibration_file_keeps_extra_keys_and_still_reads(tmp_path):
    tcps, cams, _ = _views(view_specs(5, 420.0))
    cal = solve_hand_eye(tcps, cams, BOARD)
    extra = {"T_base_board": T_BASE_BOARD.tolist(), "report": {"method": cal.method}}
    path = save_calibration(
        tmp_path / "c.json", cal, camera_serial="S1", tool="t", date="2025-01-02T03:04:05", extra=extra
    )
    data = json.loads(path.read_text())
    assert data["T_base_board"] == T_BASE_BOARD.tolist() and data["report"] == {"method": cal.method}
    rec = load_calibration(path, camera_serial="S1", tool="t")
    assert pose_difference(rec.T_tcp_cam, cal.T_tcp_cam)[0] < 1e-9
    with pytest.raises(CalibrationError, match="replace"):
        save_calibration(tmp_path / "d.json", cal, camera_serial="S1", tool="t", date="2025-01-02", extra={"tool": "x"})
    assert not (tmp_path / "d.json").exists()
