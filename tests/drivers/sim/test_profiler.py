"""The simulated laser line profiler and pose stream scanning a simulated tape, analysed by vision.tape."""

import numpy as np
import pytest
from makers.scan_rig import DEFAULT_T_TCP_SENSOR, build_scan_cell, scan_poses

from drivers.errors import ConnectionLost, DriverError
from drivers.sim.profiler import motion_pose
from drivers.world.tape import Mould, SimTape, TapeDefect, TapeLayup, random_layup
from vision.poses import invert, pose_difference, pose_from_xyzrpy
from vision.profiles import windows
from vision.tape import analyse_window

YAW = np.radians(30.0)
DIR = np.array([np.cos(YAW), np.sin(YAW), 0.0])
START = np.array([200.0, -150.0, 10.0])


def _tape(length=100.0, **kw):
    kw.setdefault("offset_mm", 0.3)
    kw.setdefault("tool_z", 10.0)
    return SimTape(np.array([START, START + length * DIR]), **kw)


def _background(rec, tape):
    """Per point: height above the bare tool and whether it lies clear of the tape (1 mm margin)."""
    x, y, z = rec.points[..., 0], rec.points[..., 1], rec.points[..., 2]
    s, u = tape.along(x, y)
    h = z - tape.surface_z(x, y)
    clear = np.isfinite(z) & (np.abs(u - tape.offset_mm) > tape.width_mm / 2 + 1.0)
    return h, clear, s, u


@pytest.fixture(scope="module")
def flat():
    tape = _tape(tool_slope=(0.001, 0.0005))
    cell = build_scan_cell(tape, seed=1)
    t_start = cell.world.clock_s
    rec = cell.scan(standoff_mm=65.0, speed_mm_s=25.0)
    return tape, cell, rec, t_start


def test_a_straight_scan_of_a_flat_tape_gives_width_thickness_and_offset(flat):
    tape, _, rec, _ = flat
    assert rec.points.shape[1:] == (1280, 3) and len(rec) > 390
    ws = windows(rec.t)
    assert len(ws) == 2
    for sl in ws:
        w = analyse_window(rec.t[sl], rec.points[sl], path=tape.path)
        assert w.defects == []
        assert w.width_mm == pytest.approx(25.4, abs=0.030)
        assert w.thickness_mm == pytest.approx(0.18, abs=0.010)
        assert w.lateral_offset_mm == pytest.approx(0.3, abs=0.050)  # left of the path, as laid


def test_timestamps_increase_at_the_rate_and_the_poses_share_the_clock(flat):
    _, cell, rec, t_start = flat
    assert np.all(np.diff(rec.t) > 0)
    assert np.allclose(np.diff(rec.t), 1 / 100.0, atol=1e-9)
    assert t_start < rec.t[0] and rec.t[-1] <= cell.world.clock_s + 1e-9
    cell.pose_stream.start()
    cell.profiler.start()
    t0 = cell.world.clock_s
    cell.robot.move_linear(cell.robot.tcp_pose() @ pose_from_xyzrpy([10, 0, 0, 0, 0, 0]), 20.0)
    batch = cell.profiler.stop()
    t, T = cell.pose_stream.stop()
    assert np.allclose(np.diff(t), 1 / 50.0) and np.allclose(np.diff(batch.t), 1 / 100.0)
    assert batch.t[0] == t[0] == t0  # both grids start when the streams were started
    assert np.allclose(batch.t[::2][: len(t)], t)
    assert T.shape == (len(t), 4, 4) and batch.xz.shape == (len(batch), 1280, 2)


def test_the_vibration_is_in_the_profiles_but_not_in_the_poses(flat):
    tape, _, rec, _ = flat
    h, clear, _, _ = _background(rec, tape)
    per_profile = np.array([np.mean(h[i, clear[i]]) for i in range(len(rec))])
    assert 0.020 < np.std(per_profile) < 0.040  # about 30 um RMS of the sensor shaking along its z
    within = np.array([np.std(h[i, clear[i]]) for i in range(len(rec))])
    assert np.median(within) == pytest.approx(0.002, abs=0.0005)  # the sensor's own noise: 2 um
    # the poses the profiles were placed with are the reported ones: a straight line, standoff exact
    p = rec.T_base_sensor[:, :3, 3]
    assert np.allclose(p[:, 2] - tape.surface_z(p[:, 0], p[:, 1]), 65.0, atol=1e-9)
    s, u = tape.along(p[:, 0], p[:, 1])
    assert np.allclose(u, 0.0, atol=1e-9)
    # 25 mm/s at 100 Hz (in x-y: the tool slopes), once the robot has started; it stands while it settles
    assert np.allclose(np.diff(s)[4:-4], 0.25, atol=1e-5)
    assert np.all(np.diff(s)[:2] < 1e-9)


def test_without_vibration_the_background_is_still():
    tape = _tape(length=30.0)
    rec = build_scan_cell(tape, seed=2, vibration_um=0.0).scan()
    h, clear, _, _ = _background(rec, tape)
    per_profile = np.array([np.mean(h[i, clear[i]]) for i in range(len(rec))])
    assert np.std(per_profile) < 0.0005


@pytest.fixture(scope="module")
def defects():
    tape = _tape(
        length=150.0,
        defects=[
            TapeDefect("gap", 20.0, 3.0),
            TapeDefect("in_plane_buckle", 60.0, 20.0, 1.0),
            TapeDefect("out_of_plane_buckle", 115.0, 5.0, 0.3),
        ],
    )
    rec = build_scan_cell(tape, seed=3).scan()
    ws = windows(rec.t)
    assert len(ws) == 3  # s 0-50, 50-100, 100-150 mm
    return tape, rec, [analyse_window(rec.t[sl], rec.points[sl], path=tape.path) for sl in ws]


def test_the_gap_and_the_out_of_plane_buckle_are_found_where_they_are(defects):
    tape, _, found = defects
    for kind, window, (s0, s1) in (("gap", 0, (20.0, 23.0)), ("out_of_plane_buckle", 2, (115.0, 120.0))):
        hits = [d for d in found[window].defects if d.kind == kind]
        assert hits, kind
        s, _ = tape.along(np.array([d.x for d in hits]), np.array([d.y for d in hits]))
        assert np.all((s > s0 - 1.0) & (s < s1 + 1.0)), (kind, s)
        assert not any(d.kind == kind for i, w in enumerate(found) if i != window for d in w.defects)
    # neither spoils its window's width and thickness
    for w in (found[0], found[2]):
        assert w.width_mm == pytest.approx(25.4, abs=0.03) and w.thickness_mm == pytest.approx(0.18, abs=0.01)


def test_the_in_plane_buckle_shows_in_the_edges_and_in_its_window(defects):
    tape, rec, found = defects
    # the data: the tape's left edge (the last point above half height) bulges 1 mm at the buckle's middle
    h, _, s, u = _background(rec, tape)
    prof_s = np.nanmedian(s, axis=1)
    for s_at, left in ((70.0, 0.3 + 12.7 + 1.0), (65.0, 0.3 + 12.7 + 0.5), (30.0, 0.3 + 12.7)):
        i = int(np.argmin(np.abs(prof_s - s_at)))
        assert np.max(u[i][h[i] > 0.09]) == pytest.approx(left, abs=0.05)
    # the analysis: the edges' curvature passes the limit there, and only there
    hits = [d for w in found for d in w.defects if d.kind == "in_plane_buckle"]
    assert hits
    s_hit, _ = tape.along(np.array([d.x for d in hits]), np.array([d.y for d in hits]))
    assert np.all((s_hit > 60.0 - 5.0) & (s_hit < 80.0 + 5.0)), s_hit


def test_a_doubled_stretch_is_twice_as_thick_in_the_data():
    tape = _tape(length=40.0, defects=[TapeDefect("doubled", 15.0, 10.0)])
    rec = build_scan_cell(tape, seed=4).scan()
    h, _, s, u = _background(rec, tape)
    on = np.abs(u - 0.3) < 10.0
    for s_mid, expected in ((20.0, 0.36), (8.0, 0.18), (32.0, 0.18)):
        sel = on & (np.abs(s - s_mid) < 2.0)
        # heights above the bare tool still carry the vibration: the median over many profiles averages it
        assert np.median(h[sel]) == pytest.approx(expected, abs=0.03)
    assert tape.thickness_at(np.array([20.0]))[0] == pytest.approx(0.36)


def test_the_true_pose_is_interpolated_along_the_move_including_its_rotation():
    """The sensor turns 40 degrees over the tape while crossing 20 mm: the laser line crosses the tape
    obliquely, so the tape's extent along the line is width / cos(turn) at every profile."""
    tape = _tape(length=100.0, offset_mm=0.0)
    cell = build_scan_cell(tape, seed=5, vibration_um=0.0)
    T0 = scan_poses(tape, 65.0)[0] @ pose_from_xyzrpy([0, 20, 0, 0, 0, 0])  # 20 mm along the tape
    T1 = T0 @ pose_from_xyzrpy([0, 20, 0, 0, 0, 0]) @ pose_from_xyzrpy([0, 0, 0, 0, 0, 40])
    to_tcp = invert(DEFAULT_T_TCP_SENSOR)
    cell.robot.move_linear(T0 @ to_tcp, 200.0)
    cell.pose_stream.start()
    cell.profiler.start()
    t_move = cell.world.clock_s
    cell.robot.move_linear(T1 @ to_tcp, 20.0)
    duration = cell.world.clock_s - t_move
    batch = cell.profiler.stop()
    t, T = cell.pose_stream.stop()
    truth = motion_pose(T0 @ to_tcp, T1 @ to_tcp, duration, t - t_move)
    assert np.allclose(T, truth, atol=1e-9)
    mid = T[np.argmin(np.abs(t - (t_move + duration / 2)))] @ DEFAULT_T_TCP_SENSOR
    assert pose_difference(T0, mid)[1] == pytest.approx(20.0, abs=0.5)  # halfway through the turn
    dx = batch.xz[0, 1, 0] - batch.xz[0, 0, 0]
    for i in range(0, len(batch), 10):
        x, z = batch.xz[i, :, 0], batch.xz[i, :, 1]
        on = z < np.median(z[np.abs(x) > 18.0]) - 0.09
        T_i = motion_pose(T0 @ to_tcp, T1 @ to_tcp, duration, np.array([batch.t[i] - t_move]))[0]
        turn = np.radians(pose_difference(T0, T_i @ DEFAULT_T_TCP_SENSOR)[1])
        assert on.sum() * dx == pytest.approx(25.4 / np.cos(turn), abs=2 * dx)


def test_out_of_range_is_nan_and_the_lifecycle_is_checked():
    tape = _tape(length=20.0)
    cell = build_scan_cell(tape, seed=6)
    far = scan_poses(tape, 150.0)[0] @ invert(DEFAULT_T_TCP_SENSOR)  # beyond the 40-90 mm range
    cell.robot.move_linear(far, 100.0)
    cell.profiler.start()
    cell.profiler.start()  # already started: keeps going
    cell.robot.move_linear(far @ pose_from_xyzrpy([5, 0, 0, 0, 0, 0]), 50.0)
    batch = cell.profiler.stop()
    assert len(batch) > 5 and np.all(np.isnan(batch.xz))
    with pytest.raises(DriverError, match="without start"):
        cell.profiler.stop()
    with pytest.raises(DriverError, match="without start"):
        cell.pose_stream.stop()
    cell.profiler.close()
    with pytest.raises(ConnectionLost, match="after close"):
        cell.profiler.connect()
    with pytest.raises(ConnectionLost, match="not connected"):
        cell.profiler.start()
    assert cell.robot.motion_listeners == []


def test_tape_truth_queries():
    tape = SimTape(
        np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 80.0]]),
        offset_mm=-0.5,
        edge_waviness_mm=0.02,
        defects=[TapeDefect("gap", 30.0, 4.0), TapeDefect("in_plane_buckle", 150.0, 10.0, 0.8)],
    )
    assert tape.length_mm == pytest.approx(180.0)
    s = np.array([10.0, 90.0, 130.0, 170.0])
    u = np.array([1.0, -2.0, 3.0, 0.0])
    p = tape.point(s, u)
    s2, u2 = tape.along(p[:, 0], p[:, 1])
    assert np.allclose(s2, s) and np.allclose(u2, u)
    assert np.allclose(tape.point(np.array(130.0), 3.0), [97.0, 30.0, 0.0])  # left of +y is -x
    assert np.all(np.abs(tape.width_at(np.linspace(0, 180, 50)) - 25.4) <= 0.04 + 1e-12)
    assert tape.centre_offset_at(np.array(155.0)) == pytest.approx(-0.5 + 0.8, abs=0.02)
    assert tape.thickness_at(np.array([32.0, 50.0, -1.0, 181.0])).tolist() == [0.0, 0.18, 0.0, 0.0]
    truth = tape.defect_truth()
    assert [d["kind"] for d in truth] == ["gap", "in_plane_buckle"]
    assert truth[0]["x"] == pytest.approx(32.0) and truth[0]["y"] == pytest.approx(-0.5, abs=0.02)
    # the surface: tool, tape on it, nothing off the ends
    assert tape.height(np.array([50.0, 50.0, 50.0, -5.0]), np.array([0.0, 20.0, -0.5, 0.0])).tolist() == [
        pytest.approx(0.18),
        0.0,
        pytest.approx(0.18),
        0.0,
    ]
    with pytest.raises(ValueError, match="kind"):
        TapeDefect("wrinkle", 0.0, 1.0)


def test_a_gently_curved_tool_is_followed_at_the_standoff():
    # curved along the path (a 2 m radius): the laser line across it stays level
    tape = SimTape(np.array([[0.0, 0.0, 0.0], [60.0, 0.0, 0.0]]), tool_curvature_per_mm=(1 / 2000.0, 0.0))
    poses = scan_poses(tape, 65.0)
    assert len(poses) == 7  # cut into 10 mm pieces
    for T in poses:
        assert T[2, 3] - tape.surface_z(T[0, 3], T[1, 3]) == pytest.approx(65.0)
    rec = build_scan_cell(tape, seed=7).scan()
    w = analyse_window(rec.t[:200], rec.points[:200], path=tape.path)
    assert w.thickness_mm == pytest.approx(0.18, abs=0.01)


def test_a_bent_path_is_followed_and_measured_on_both_legs():
    bend = np.radians(10.0)
    a, b = np.array([0.0, 0.0, 0.0]), np.array([50.0, 0.0, 0.0])
    c = b + 50.0 * np.array([np.cos(bend), np.sin(bend), 0.0])
    tape = SimTape(np.array([a, b, c]), offset_mm=-0.2)
    rec = build_scan_cell(tape, seed=8).scan()
    p = rec.T_base_sensor[:, :3, 3]
    _, u = tape.along(p[:, 0], p[:, 1])
    assert np.max(np.abs(u)) < 0.01  # the sensor stays over the path
    for sl in windows(rec.t):
        w = analyse_window(rec.t[sl], rec.points[sl], path=tape.path)
        assert w.width_mm == pytest.approx(25.4, abs=0.03)
        assert w.lateral_offset_mm == pytest.approx(-0.2, abs=0.05)


def test_a_course_on_a_tilted_dome_is_laid_along_its_surface_and_measured_so():
    mould = Mould("dome", (400.0, 0.0, 10.0), 150.0, slope=(0.0, 0.15))
    tape = SimTape(np.array([[340.0, 0.0], [460.0, 0.0]]), offset_mm=0.4, tool_z=10.0, mould=mould)
    # the lateral coordinate is the length along the surface: the edges lie further apart in x-y than 25.4
    left, right = tape.edges(np.array(60.0))
    assert np.hypot(*(left - right)[:2]) < 25.4 - 0.1
    _, u = tape.along(left[0:1], left[1:2])
    assert u[0] == pytest.approx(tape.left_u(np.array(60.0)), abs=1e-4)
    # the tape lies along the surface's normal: 0.18 mm over it at the centre, measured along the normal
    c = tape.centreline(np.array(60.0))
    z, gx, gy = mould.z_and_gradient(c[0], c[1])
    assert tape.height(c[0:1], c[1:2])[0] - z == pytest.approx(0.18 * np.sqrt(1 + gx**2 + gy**2), abs=1e-3)
    rec = build_scan_cell(tape, seed=3).scan()
    sl = windows(rec.t)[0]
    w = analyse_window(rec.t[sl], rec.points[sl], path=tape.path)
    sp, _ = tape.along(rec.T_base_sensor[sl, 0, 3], rec.T_base_sensor[sl, 1, 3])
    assert w.defects == []
    assert w.width_mm == pytest.approx(float(np.mean(tape.width_at(sp))), abs=0.03)
    assert w.thickness_mm == pytest.approx(0.18, abs=0.01)
    assert w.lateral_offset_mm == pytest.approx(float(np.mean(tape.centre_offset_xy_at(sp))), abs=0.05)
    back = SimTape.from_json(tape.to_json())
    assert back.mould == mould and np.array_equal(back.height(c[0:1], c[1:2]), tape.height(c[0:1], c[1:2]))
    with pytest.raises(ValueError, match="kind"):
        Mould("cone", radius_mm=100.0)
    with pytest.raises(ValueError, match="radius"):
        Mould("cylinder")


def test_courses_laid_over_each_other_stack_and_are_laid_as_they_are_scanned():
    path = np.array([[0.0, 0.0], [100.0, 0.0]])
    first = SimTape(path, offset_mm=0.0)
    second = SimTape(path + np.array([0.0, 25.0]), offset_mm=0.0)  # 0.4 mm over the first
    layup = TapeLayup([first, second])
    x, y = np.full(3, 50.0), np.array([0.0, 12.5, 25.0])
    assert layup.height(x, y) == pytest.approx([0.18, 0.36, 0.18])  # thicknesses add in the overlap
    assert layup.lay_for(-10.0, 1.0) == 1  # a scan starting at the first course's start: only it is laid
    assert layup.height(x, y) == pytest.approx([0.18, 0.18, 0.0])
    assert layup.lay_for(-10.0, 24.0) == 2
    # scanning the second course: its neighbour is seen under it, 0.4 mm of overlap on its right
    cell = build_scan_cell(second, surface=layup, seed=4)
    rec = cell.scan()
    assert layup.laid == 2
    w = analyse_window(rec.t[:200], rec.points[:200], path=second.path)
    assert w.gap_right_mm == pytest.approx(-0.4, abs=0.05) and w.gap_left_mm is None
    assert [(d.kind, d.side) for d in w.defects] == [("course_overlap", "right")]


def test_a_random_layup_is_what_it_says():
    lay = random_layup(3)
    s = np.linspace(0.0, lay.course.length_mm, 11)
    for side, other in (("left", lay.left), ("right", lay.right)):
        g = lay.gap_at(s, side)
        assert np.all(np.isnan(g)) if other is None else np.all(np.abs(g) < 1.6)
    assert lay.surface.tapes[-1] is lay.course and lay.describe()["mould"] == lay.mould.kind
