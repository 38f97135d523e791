"""Every driver against its protocol (:mod:`drivers.protocols`), and the fakes' lifecycle (:mod:`drivers.lifecycle`).

For each pair (driver class, protocol): every method of the protocol exists on the class with the same
parameters (names, kinds and defaults, by ``inspect.signature``), and every attribute is there on an
instance: a connected one for the simulated drivers and the wrappers, an unconnected one for the real
drivers (which are checked without hardware). The simulated drivers and the wrappers also follow the one
lifecycle: use before ``connect()`` refused with ``ConnectionLost`` naming the device, use after ``close()``
refused, ``close()`` twice the same as once, ``connect()`` after ``close()`` refused.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest

from cell.air import AirExtruder, AirRobot
from cell.devices import RecordingCamera, guard, sim_drivers
from drivers.abb import ABBRobot
from drivers.errors import ConnectionLost
from drivers.marlin import MarlinExtruder
from drivers.protocols import Camera, Extruder, PoseStream, Profiler, Robot
from drivers.realsense import RealSenseCamera, RecordingWriter
from drivers.safety import GuardedRobot
from drivers.sim.camera import SimBedCamera, SimCamera, SimInspectionCamera
from drivers.sim.extruder import SimExtruder
from drivers.sim.profiler import SimPoseStream, SimProfiler
from drivers.sim.robot import SimRobot
from drivers.ur import URRobot
from drivers.world.build import build_sim
from drivers.world.faults import FaultPlan
from recipes.loader import load_recipe

RECIPES = {
    "panel": "tests/data/mini_panel.yaml",  # the robot and the scene camera
    "print": "tests/data/mini_print.yaml",  # the extruder and the bed camera
    "preform": "tests/data/mini_preform.yaml",  # the inspection camera (a fixed one)
    "tape": "recipes/afp_tape_inspection.yaml",  # the profiler and the pose stream
}


class Cells:
    """Fresh, unconnected simulated drivers of the example cells (one world each, built once)."""

    def __init__(self, tmp_path_factory) -> None:
        self.tmp = tmp_path_factory.mktemp("protocols")
        self._built = {}
        for key, path in RECIPES.items():
            loaded = load_recipe(path)
            self._built[key] = (loaded, build_sim(loaded, 0, FaultPlan.parse(None)))

    def drivers(self, key: str):
        loaded, world = self._built[key]
        return sim_drivers(world, loaded, seed=0)

    def profile(self, key: str):
        return self._built[key][0].profile


@pytest.fixture(scope="module")
def cells(tmp_path_factory) -> Cells:
    return Cells(tmp_path_factory)


@dataclass(frozen=True)
class Case:
    """A driver class, its protocol, and (for a fake or a wrapper) how to make a fresh unconnected one."""

    cls: type
    protocol: type
    make: Callable[[Cells], object] | None = None  # None: a real driver, made unconnected by `real`
    real: Callable[[], object] | None = None


def _air_robot(c: Cells) -> AirRobot:
    return AirRobot(c.drivers("panel").robot, c.drivers("panel").robot)  # a sim robot stands in for the real one


def _air_extruder(c: Cells) -> AirExtruder:
    return AirExtruder(c.drivers("print").extruder, c.drivers("print").extruder)


def _recording(c: Cells) -> RecordingCamera:
    return RecordingCamera(c.drivers("print").cameras["camera"], RecordingWriter(c.tmp / "frames.db3"))


CASES = [
    Case(SimRobot, Robot, lambda c: c.drivers("panel").robot),
    Case(GuardedRobot, Robot, lambda c: guard(c.drivers("panel").robot, c.profile("panel"))),
    Case(AirRobot, Robot, _air_robot),
    Case(ABBRobot, Robot, real=lambda: ABBRobot("127.0.0.1", 1, logger_port=None)),
    Case(URRobot, Robot, real=lambda: URRobot("127.0.0.1")),
    Case(SimCamera, Camera, lambda c: c.drivers("panel").cameras["camera"]),
    Case(SimInspectionCamera, Camera, lambda c: c.drivers("preform").cameras["camera"]),
    Case(SimBedCamera, Camera, lambda c: c.drivers("print").cameras["camera"]),
    Case(RealSenseCamera, Camera, real=lambda: RealSenseCamera()),
    Case(RecordingCamera, Camera, _recording),
    Case(SimExtruder, Extruder, lambda c: c.drivers("print").extruder),
    Case(MarlinExtruder, Extruder, real=lambda: MarlinExtruder("loop://")),
    Case(AirExtruder, Extruder, _air_extruder),
    Case(SimProfiler, Profiler, lambda c: c.drivers("tape").profiler),
    Case(SimPoseStream, PoseStream, lambda c: c.drivers("tape").pose_stream),
]
FAKES = [c for c in CASES if c.make is not None]


def _id(case: Case) -> str:
    return f"{case.cls.__name__}-{case.protocol.__name__}"


def methods(protocol: type) -> dict[str, Callable]:
    return {k: v for k, v in vars(protocol).items() if not k.startswith("_") and inspect.isfunction(v)}


def attributes(protocol: type) -> list[str]:
    return [k for k in vars(protocol).get("__annotations__", {}) if not k.startswith("_")]


def parameters(fn: Callable) -> list[tuple[str, str, object]]:
    return [(p.name, p.kind.name, p.default) for p in inspect.signature(fn).parameters.values()]


def test_every_protocol_has_a_name_and_a_lifecycle():
    for protocol in (Robot, Camera, Extruder, Profiler, PoseStream):
        assert "name" in attributes(protocol), protocol.__name__
        assert {"connect", "close"} <= set(methods(protocol)), protocol.__name__
        assert not set(attributes(protocol)) & set(methods(protocol))


def test_every_driver_class_is_checked():
    checked = {c.cls for c in CASES}
    assert len(checked) == len(CASES)
    for protocol in (Robot, Camera, Extruder, Profiler, PoseStream):
        assert any(c.protocol is protocol for c in CASES), protocol.__name__


@pytest.mark.parametrize("case", CASES, ids=_id)
def test_every_method_has_the_protocols_signature(case):
    for name, proto in methods(case.protocol).items():
        impl = inspect.getattr_static(case.cls, name, None)
        assert impl is not None and callable(getattr(case.cls, name)), f"{case.cls.__name__} has no {name}()"
        assert parameters(getattr(case.cls, name)) == parameters(proto), f"{case.cls.__name__}.{name}"


def _check_attributes(dev: object, protocol: type) -> None:
    for attr in attributes(protocol):
        assert hasattr(dev, attr), f"{type(dev).__name__} has no {attr}"
    assert isinstance(dev.name, str) and dev.name


@pytest.mark.parametrize("case", [c for c in CASES if c.real is not None], ids=_id)
def test_a_real_driver_has_the_protocols_attributes_before_it_connects(case):
    dev = case.real()
    _check_attributes(dev, case.protocol)
    assert isinstance(dev, case.protocol)
    if case.protocol is Camera:  # read from the device when it connects
        assert dev.K is None and dev.width is None and dev.height is None


def _use(dev, protocol: type) -> None:
    """One call of the protocol that needs the connection."""
    if protocol is Robot:
        dev.tcp_pose()
    elif protocol is Camera:
        dev.capture()
    elif protocol is Extruder:
        dev.temperature()
    else:  # a profiler, a pose stream
        dev.start()
        dev.stop()


@pytest.mark.parametrize("case", FAKES, ids=_id)
def test_a_fake_has_the_protocol_and_the_lifecycle(cells, case):
    dev = case.make(cells)
    assert type(dev) is case.cls
    with pytest.raises(ConnectionLost, match="not connected") as refused:
        _use(dev, case.protocol)
    assert refused.value.device == dev.name

    dev.connect()
    _check_attributes(dev, case.protocol)
    assert isinstance(dev, case.protocol)
    if case.protocol is Camera:
        assert dev.K.shape == (3, 3) and dev.width > 0 and dev.height > 0 and isinstance(dev.serial, str)
    _use(dev, case.protocol)

    dev.close()
    dev.close()  # idempotent
    with pytest.raises(ConnectionLost, match=r"not connected.*closed") as refused:
        _use(dev, case.protocol)
    assert refused.value.device == dev.name
    with pytest.raises(ConnectionLost, match=r"connect\(\) after close\(\): make a new driver"):
        dev.connect()


def test_a_wrapper_connects_and_closes_what_it_wraps(cells):
    inner = cells.drivers("panel").robot
    g = guard(inner, cells.profile("panel"))
    g.connect()
    assert inner.connected
    g.close()
    assert inner.closed
    air = _air_robot(cells)
    air.connect()
    assert air.real.connected and air.sim.connected
    air.close()
    assert air.real.closed and air.sim.closed
    rec = _recording(cells)
    rec.connect()
    assert rec.camera.connected and rec.name == rec.camera.name and np.array_equal(rec.K, rec.camera.K)
    rec.close()
    assert rec.camera.closed
