"""Air runs (a real robot's driver against the RAPID server emulator, the world simulated), robot URLs,
confirmation, every failed device reported at once, and the ``cell robot`` commands."""

import json
from pathlib import Path

import pytest
from helpers import MINI

from cell.cli import main
from cell.devices import check_vacuum_inputs, connect_all, parse_robot_url
from drivers.abb import ABBRobot
from drivers.emulators.rapid_server import RapidServer
from drivers.errors import DeviceError
from recipes.loader import load_recipe

PROFILE = "recipes/cells/sim_abb_irb4600.yaml"


@pytest.fixture
def server():
    with RapidServer(accept_delay_s=0.01, time_scale=0.0, logger_wait_s=0.02) as s:
        yield s


def _url(server) -> str:
    return f"abb://127.0.0.1:{server.port}"


def _last_json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def _codes(server) -> list[str]:
    return [b.split(b" ")[0].decode() for b in server.requests]


@pytest.mark.parametrize(
    ("url", "kind", "host", "port"),
    [
        ("sim", "sim", "", None),
        ("abb://192.168.125.1", "abb", "192.168.125.1", 5000),
        ("abb://robot-7.lab:5010", "abb", "robot-7.lab", 5010),
        ("ur://10.0.0.3", "ur", "10.0.0.3", None),
    ],
)
def test_robot_urls(url, kind, host, port):
    u = parse_robot_url(url)
    assert (u.kind, u.host, u.port) == (kind, host, port)


@pytest.mark.parametrize("url", ["abb:/x", "kuka://a", "ur://a:30004", "abb://a:99999", "abb://", "192.168.0.1"])
def test_bad_robot_urls_say_what_is_expected(url):
    with pytest.raises(DeviceError, match=r"abb://HOST|ur://HOST|out of range"):
        parse_robot_url(url)


@pytest.mark.slow
def test_an_air_run_moves_the_robot_through_the_recipe_while_the_world_and_vacuum_stay_simulated(
    server, tmp_path, capsys
):
    argv = ["run", MINI, "--sim", "--robot", _url(server), "--yes", "--json", "--runs", str(tmp_path), "--seed", "3"]
    assert main(argv) == 0
    s = _last_json(capsys)
    assert s["state"] == "Done" and s["placed"] == s["planned"] == 5
    assert "air run" in s["robot"]
    moves = [m for m in server.moves if m[0] == 1]
    assert len(moves) > 40  # every approach, grasp, transfer and place went to the robot
    assert "97" not in _codes(server)  # the real vacuum was never switched
    t = s["sim_truth"]
    assert t["missing"] == [] and t["double_placed"] == []
    assert t["placement_error_mm"]["max"] < 1.5
    info = json.loads((Path(s["run_dir"]) / "run.json").read_text())
    assert info["robot"] == _url(server) and info["sim"] is True


@pytest.mark.slow
def test_speed_scale_slows_the_real_robot(server, tmp_path, capsys):
    argv = ["run", MINI, "--sim", "--robot", _url(server), "--yes", "--json", "--runs", str(tmp_path)]
    assert main([*argv, "--speed-scale", "0.25"]) == 0
    limit = load_recipe(MINI).profile.speeds.max_mm_s
    speeds = {m[2][0] for m in server.moves}
    assert max(speeds) <= 0.25 * limit + 0.1


def test_a_real_robot_does_not_move_without_confirmation(server, tmp_path, capsys):
    code = main(["run", MINI, "--sim", "--robot", _url(server), "--runs", str(tmp_path)])
    assert code == 2
    err = capsys.readouterr().err
    assert "real robot" in err and "--yes" in err
    assert server.requests == [] and not list(tmp_path.iterdir())


@pytest.mark.slow
def test_a_disconnect_mid_run_ends_in_fault_and_resume_finishes_with_nothing_placed_twice(server, tmp_path, capsys):
    server.inject("drop", code=1, after=30)  # the connection drops at the 31st linear move
    argv = ["run", MINI, "--sim", "--robot", _url(server), "--yes", "--json", "--runs", str(tmp_path), "--seed", "3"]
    assert main(argv) == 1
    s = _last_json(capsys)
    assert s["state"] == "Fault"
    assert any("ConnectionLost" in f for f in s["faults"])
    run_dir = s["run_dir"]
    ckpt = json.loads((Path(run_dir) / "checkpoint.json").read_text())
    assert ckpt["state"] == "Fault"
    placed_before = len(ckpt["progress"]["placements"])
    assert 0 < placed_before < 5
    assert main(["resume", run_dir, "--yes", "--json"]) == 0
    r = _last_json(capsys)
    assert r["state"] == "Done" and r["placed"] == 5
    assert r["sim_truth"]["double_placed"] == [] and r["sim_truth"]["missing"] == []


def test_a_robot_that_cannot_be_reached_leaves_no_run_folder(tmp_path, capsys):
    argv = ["run", MINI, "--sim", "--robot", "abb://127.0.0.1:1", "--yes", "--runs", str(tmp_path)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("DeviceError: cannot connect robot") and "127.0.0.1:1" in err
    assert not list(tmp_path.iterdir())


def test_every_device_that_fails_to_connect_is_reported_at_once(server):
    ok = ABBRobot("127.0.0.1", server.port, logger_port=None)
    bad1 = ABBRobot("127.0.0.1", 1, connect_attempts=1, name="abb://127.0.0.1:1")
    bad2 = ABBRobot("127.0.0.1", 2, connect_attempts=1, name="abb://127.0.0.1:2")
    with pytest.raises(DeviceError) as err:
        connect_all({"robot": bad1, "camera": ok, "extruder": bad2})
    msg = str(err.value)
    assert "robot (abb://127.0.0.1:1)" in msg and "extruder (abb://127.0.0.1:2)" in msg
    assert "camera" not in msg
    assert ok._sock is None  # the one that connected was closed again


def test_a_recipe_that_needs_the_vacuum_is_stopped_at_start_on_a_server_without_io():
    loaded = load_recipe(MINI)
    with RapidServer(accept_delay_s=0.01, time_scale=0.0, logger_port=None, io_codes=False) as s:
        robot = ABBRobot("127.0.0.1", s.port)
        robot.connect()
        with pytest.raises(DeviceError, match=r"vacuum sensor of tool 'panel_gripper'.*drivers/rapid/SERVER\.mod"):
            check_vacuum_inputs(robot, loaded)
        robot.close()
    with RapidServer(accept_delay_s=0.01, time_scale=0.0, logger_port=None) as s:
        robot = ABBRobot("127.0.0.1", s.port)
        robot.connect()
        check_vacuum_inputs(robot, loaded)  # the project's server reads them
        robot.close()


def test_an_air_run_reads_the_real_vacuum_sensors_before_the_arm_moves(tmp_path, capsys):
    # the controller's diNames bind index 0 only: the panel gripper's sensor (index 1) has no signal
    with RapidServer(accept_delay_s=0.01, time_scale=0.0, logger_port=None, bound_inputs=(0,)) as s:
        argv = ["run", MINI, "--sim", "--robot", f"abb://127.0.0.1:{s.port}", "--yes", "--runs", str(tmp_path)]
        assert main(argv) == 2
        assert "the vacuum sensor of tool 'panel_gripper' cannot be read" in capsys.readouterr().err
        assert s.moves == []  # nothing moved
        assert not any(b.startswith(b"97") for b in s.requests)  # and no output was switched


# -- cell robot --------------------------------------------------------------------------------------
def test_robot_ping_and_pose(server, capsys):
    assert main(["robot", "ping", _url(server)]) == 0
    out = _last_json(capsys)
    assert out["robot"] == _url(server) and out["digital_io"] is True and out["round_trip_ms"] < 100
    assert main(["robot", "pose", _url(server)]) == 0
    pose = _last_json(capsys)
    assert set(pose) == {"x", "y", "z", "roll", "pitch", "yaw"}
    assert (pose["x"], pose["y"], pose["z"]) == pytest.approx((1000.0, 0.0, 1000.0), abs=0.01)  # the flange
    assert main(["robot", "pose", _url(server), "--cell", PROFILE, "--tool", "panel_gripper"]) == 0
    assert _last_json(capsys)["z"] == pytest.approx(780.0, abs=0.01)  # the gripper's TCP, 220 mm below


def test_robot_move_checks_the_cell_limits_before_anything_moves(server, capsys):
    base = ["robot", "move", _url(server), "--cell", PROFILE, "--tool", "panel_gripper", "--yes"]
    assert main([*base, "900", "100", "600", "180", "0", "0", "--speed-mm-s", "100"]) == 0
    pose = _last_json(capsys)
    assert (pose["x"], pose["y"], pose["z"]) == pytest.approx((900, 100, 600), abs=0.02)
    n = len(server.moves)
    assert main([*base, "900", "100", "-20", "180", "0", "0"]) == 2
    assert "z = -20.0 mm is below the minimum 0" in capsys.readouterr().err
    assert main([*base, "900", "100", "600", "180", "0", "0", "--speed-mm-s", "900"]) == 2
    assert "above the cell's limit of 500 mm/s" in capsys.readouterr().err
    assert len(server.moves) == n


def test_robot_move_asks_before_moving(server, capsys):
    code = main(
        [
            "robot",
            "move",
            _url(server),
            "--cell",
            PROFILE,
            "--tool",
            "panel_gripper",
            "900",
            "0",
            "600",
            "180",
            "0",
            "0",
        ]
    )
    assert code == 2
    assert "pass --yes" in capsys.readouterr().err
    assert server.moves == []


def test_robot_unlock_is_for_ur(capsys):
    assert main(["robot", "unlock", "abb://127.0.0.1:5000"]) == 2
    assert "FlexPendant" in capsys.readouterr().err
