"""Universal Robots arms over RTDE (the ur-rtde package), with ur-rtde running in a supervised child process.

Why a child process
-------------------
What the project found of ur-rtde 1.6.5 against a controller emulator (``docs/protocols/ur_rtde.md``, section 6):

- When the controller closes the RTDE connection (a controller restart, a cable pull, the RTDE server dropping
  a slow client), ur-rtde's control interface reconnects on its own from a background thread, and the Python
  process died with **SIGSEGV** within 3 s, 5 runs out of 5. In-process, that would take the whole cell
  controller down mid-run, without its checkpoint.
- The control interface's constructor holds the GIL while it waits (up to 60 s in URCap mode): every other thread
  of the process freezes. Its own timeouts are long (300 s for a move), and after a drop its getters keep
  returning the last values without raising.

So :class:`URRobot` runs ur-rtde in a process of its own (:mod:`drivers.ur_worker`), started with the ``spawn``
method (no fork of a threaded parent; a script that makes a :class:`URRobot` needs the usual
``if __name__ == "__main__":`` guard, since the child imports the main module), and talks to it over a pipe
with one request in flight:
``(id, op, args)`` -> ``(id, "ok", value)`` or ``(id, "err", class name, message, fields)``, the error rebuilt
here as the same :mod:`drivers.errors` class. This process never imports an ``rtde_*`` module.

Supervision
-----------
Every request has a deadline; the pipe is polled in short steps while checking that the child lives.

- The child dies (SIGSEGV, killed, any exit) -> :class:`ConnectionLost` naming the exit code or signal.
- The child does not answer in time -> it is killed -> :class:`DriverTimeout`. Killing the child does not stop
  a move the controller is executing, so when a motion was in flight the program on the controller is first
  stopped through the dashboard (``stop`` on port 29999, a plain socket), best effort, and the message says
  whether that worked.
- The child reports :class:`ConnectionLost` itself (an RTDE link down, no fresh data) -> it is killed too.
  ur-rtde's ``reconnect()`` is never used.

After any of these every call raises :class:`ConnectionLost` until :meth:`URRobot.connect` is called again: an
explicit reconnect, a fresh child with fresh interfaces (it uploads the control script again); the tool last
declared with :meth:`URRobot.set_tool` is set again. :meth:`URRobot.close` stops the child cleanly.

Deadlines: ``connect_timeout_s`` for :meth:`~URRobot.connect` (the child's start included);
``command_timeout_s`` for everything quick. A move is two requests: ``plan`` (the child checks the move and
estimates its duration from distance and rotation, speed and acceleration, a trapezoidal profile, divided by
the controller's speed scaling) and the move itself, whose deadline is that duration times
``motion_timeout_factor`` plus ``command_timeout_s``.

Units, channels
---------------
Poses are 4x4 float64 ``T_base_tcp`` in mm here; the child converts to ur-rtde's metres and rotation vectors
at the ur-rtde call and nowhere else. :meth:`~URRobot.move_joint` turns the TCP speed into a conservative
joint speed (:func:`drivers.ur_worker.joint_speed_for_tcp_speed`: the TCP never moves faster than asked; at most
1.05 rad/s). Digital channels follow ur-rtde's ``getDigitalOutState``: 0-7 standard, 8-15 configurable,
16-17 tool (16 = tool output 0); an output is set, then checked in fresh data (the IO interface has no
acknowledgement).

Reachability
------------
Before a move the worker checks the target with the controller where it can: ``getInverseKinematicsHasSolution``
exists in ur-rtde's control script only on PolyScope 5.10 and later (e-Series) and 3.15 and later (CB3), so the
version is read from the dashboard (``PolyscopeVersion``) at connect; on any other version the target is checked
against the limits the driver knows (the flange within ``reach_mm`` of the base, the joints of a joint move within
±360°) and the controller's safety limits, and :meth:`URRobot.connect` logs once (a warning) that the controller
cannot tell reachability. :attr:`URRobot.reachability_check` says which it is (:mod:`drivers.ur_worker`, and
``docs/protocols/ur_rtde.md``, section 5, for the versions).

Recovery
--------
A protective stop surfaces as :class:`SafetyStop` (kind "protective"), an emergency stop as kind "emergency",
a stopped control script (the pendant took control; an unreachable pose or a singularity on the way) as
:class:`DriverError` / :class:`MotionRefused` saying so. Recovery is the operator's, never automatic: find the
cause, then :meth:`~URRobot.unlock` (``cell robot unlock``): close the safety popup, unlock the protective stop
(the controller refuses for 5 s after the stop: retried for about 6 s), upload the control script again, check
that it runs. An emergency stop is refused: release the e-stop, power on and release the brakes at the pendant,
then unlock. A lost connection needs :meth:`~URRobot.connect`.
"""

from __future__ import annotations

import logging
import multiprocessing
import signal
import socket
import threading
import time
from typing import Any

import numpy as np

from drivers import ur_worker
from drivers.errors import (
    ConnectionLost,
    DriverError,
    DriverTimeout,
    MotionRefused,
    ProtocolError,
    SafetyStop,
)

log = logging.getLogger(__name__)

POLL_S = 0.05  # how often a waiting request checks that the child lives
UNLOCK_WAIT_S = 6.0  # the controller refuses to unlock for 5 s after a protective stop
SCRIPT_START_TIMEOUT_S = 5.0
DASHBOARD_PORT = 29999
_SIMPLE_ERRORS: dict[str, type[DriverError]] = {
    "DriverError": DriverError,
    "ConnectionLost": ConnectionLost,
    "DriverTimeout": DriverTimeout,
}


def rebuild_error(class_name: str, message: str, fields: dict, device: str) -> DriverError:
    """The project's error for a worker's ``("err", class name, message, fields)`` reply."""
    if class_name == "MotionRefused":
        return MotionRefused(message, device, pose=fields.get("pose"))
    if class_name == "SafetyStop":
        return SafetyStop(message, device, kind=fields.get("kind", "protective"))
    if class_name == "ProtocolError":
        return ProtocolError(message, device, request=fields.get("request", ""), reply=fields.get("reply", ""))
    if class_name in _SIMPLE_ERRORS:
        return _SIMPLE_ERRORS[class_name](message, device)
    if fields.get("traceback"):
        log.error("%s: the UR worker failed:\n%s", device, fields["traceback"])
    return DriverError(f"the UR worker failed: {class_name}: {message}", device)


def describe_exit(exitcode: int | None) -> str:
    """A child's exit code in words: ``killed by signal SIGSEGV``, ``exit code 1``."""
    if exitcode is None:
        return "its pipe closed while it still ran"
    if exitcode < 0:
        try:
            return f"killed by signal {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exit code {exitcode}"


class URRobot:
    """A UR arm (the :class:`~drivers.protocols.Robot` protocol) driven through ur-rtde in a child process.

    Parameters
    ----------
    host:
        The controller's address (ur-rtde's ports are fixed: 30004 RTDE, 29999 dashboard, 30003 script).
    name:
        The device name in errors and logs; ``ur@<host>`` by default.
    connect_timeout_s:
        Deadline of :meth:`connect`, the child's start included.
    command_timeout_s:
        Deadline of every quick request, and the margin added to a move's estimated duration.
    acceleration_mm_s2:
        TCP acceleration of linear moves (joint moves derive theirs from it, see :meth:`move_joint`).
    motion_timeout_factor:
        A move's deadline is its estimated duration times this, plus ``command_timeout_s``.
    reach_mm:
        The arm's reach (1300 for a UR10/UR10e, 850 for a UR5e), the lever arm of the joint speed conversion, and
        on a controller that cannot tell reachability the farthest a target's flange may be from the base.
    frequency_hz:
        RTDE frequency; -1 lets ur-rtde choose (500 Hz e-Series, 125 Hz CB3).
    """

    def __init__(
        self,
        host: str,
        *,
        name: str | None = None,
        connect_timeout_s: float = 20.0,
        command_timeout_s: float = 5.0,
        acceleration_mm_s2: float = 500.0,
        motion_timeout_factor: float = 1.5,
        reach_mm: float = 1300.0,
        frequency_hz: float = -1.0,
    ) -> None:
        self.host = host
        self.name = name or f"ur@{host}"
        self.connect_timeout_s = float(connect_timeout_s)
        self.command_timeout_s = float(command_timeout_s)
        self.acceleration_mm_s2 = float(acceleration_mm_s2)
        self.motion_timeout_factor = float(motion_timeout_factor)
        self.reach_mm = float(reach_mm)
        self.frequency_hz = float(frequency_hz)
        self.controller_version: str | None = None
        self.reachability_check: str | None = None  # "inverse kinematics" or "safety limits", once connected
        self._reachability_logged: str | None = None
        self._lock = threading.RLock()
        self._process: Any = None
        self._conn: Any = None
        self._next_id = 0
        self._state = "new"  # new | connected | lost | closed
        self._reason = ""
        self._tool: tuple[str, np.ndarray] | None = None

    def __repr__(self) -> str:
        return f"URRobot({self.host!r}, name={self.name!r}, state={self._state!r})"

    def __enter__(self) -> URRobot:
        self.connect()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -- lifecycle -------------------------------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        """True while a session is up and its child process lives."""
        proc = self._process
        return self._state == "connected" and proc is not None and proc.is_alive()

    @property
    def worker_pid(self) -> int | None:
        """The child process's id while there is one."""
        proc = self._process
        return None if proc is None else proc.pid

    def connect(self) -> None:
        """Start a child process and connect it to the controller; again after a lost connection, a fresh one.

        Raises :class:`ConnectionLost` with ur-rtde's reason (nothing listens, remote control off, the control
        script does not start...) and :class:`DriverTimeout` when the controller does not answer in time.
        """
        with self._lock:
            if self._state == "closed":
                raise ConnectionLost("connect() after close(): make a new URRobot", self.name)
            if self.connected:
                return
            self._discard("replaced by a new session")
            self._start_worker()
            try:
                info = self._request("connect", (), self.connect_timeout_s)
            except DriverError as exc:
                self._discard(f"connect() failed: {exc}")
                self._state, self._reason = "new", f"the last connect() failed: {exc}"
                raise
            self._state, self._reason = "connected", ""
            self._note_controller(info)
            log.info(
                "%s: connected (controller %s, worker pid %s)", self.name, self.controller_version, self.worker_pid
            )
            if self._tool is not None:  # a fresh session: the controller's TCP is the installation's again
                self._request("set_tool", self._tool, self.command_timeout_s)

    def _note_controller(self, info: dict) -> None:
        """Keep the controller's version and how targets are checked; say once why the controller cannot tell."""
        self.controller_version = info.get("controller_version")
        self.reachability_check = info.get("reachability_check")
        note = info.get("reachability_note")
        if note and note != self._reachability_logged:
            log.warning("%s: %s", self.name, note)
        self._reachability_logged = note

    def close(self) -> None:
        """Stop the child cleanly (it disconnects every interface); safe to call twice, and after a crash."""
        with self._lock:
            if self._state == "closed":
                return
            if self.connected:
                try:
                    self._request("close", (), self.command_timeout_s + 3.0)
                except DriverError as exc:
                    log.warning("%s: close: %s", self.name, exc)
            self._state, self._reason = "closed", "closed"
            self._discard("closed", grace_s=3.0)

    def _options(self) -> dict:
        return {
            "name": self.name,
            "frequency_hz": self.frequency_hz,
            "acceleration_mm_s2": self.acceleration_mm_s2,
            "reach_mm": self.reach_mm,
            "unlock_wait_s": UNLOCK_WAIT_S,
            "script_start_timeout_s": SCRIPT_START_TIMEOUT_S,
        }

    def _start_worker(self) -> None:
        ctx = multiprocessing.get_context("spawn")
        parent_conn, child_conn = ctx.Pipe(duplex=True)
        proc = ctx.Process(
            target=ur_worker.serve,
            args=(child_conn, self.host, self._options()),
            name=f"ur-worker[{self.name}]",
            daemon=True,
        )
        try:
            proc.start()
        except OSError as exc:
            parent_conn.close()
            raise DriverError(f"cannot start the UR worker process: {exc}", self.name) from exc
        finally:
            child_conn.close()
        self._process, self._conn = proc, parent_conn

    def _discard(self, reason: str, grace_s: float = 0.0) -> None:
        """End the child (after ``grace_s`` to exit on its own) and forget the session; a live one becomes lost."""
        proc, conn = self._process, self._conn
        self._process = self._conn = None
        if proc is not None:
            if grace_s > 0:
                proc.join(grace_s)
            if proc.is_alive():
                proc.kill()
            proc.join(5.0)
        if conn is not None:
            conn.close()
        if self._state == "connected":
            self._state, self._reason = "lost", reason
            log.warning("%s: session ended: %s", self.name, reason)

    # -- requests --------------------------------------------------------------------------------------------------
    def _require_session(self) -> None:
        if self._state == "closed":
            raise ConnectionLost("the driver is closed: make a new URRobot", self.name)
        if self._state == "new":
            raise ConnectionLost(
                f"not connected: call connect() first{f' ({self._reason})' if self._reason else ''}", self.name
            )
        if self._state == "lost" or self._process is None:
            raise ConnectionLost(
                f"the connection to the robot was lost ({self._reason}): call connect() for a fresh session", self.name
            )

    def _call(self, op: str, *args: Any, timeout_s: float | None = None, motion: bool = False) -> Any:
        with self._lock:
            self._require_session()
            return self._request(op, args, self.command_timeout_s if timeout_s is None else timeout_s, motion)

    def _request(self, op: str, args: tuple, timeout_s: float, motion: bool = False) -> Any:
        """Send one request and wait for its reply, supervising the child; errors rebuilt as the project's."""
        conn, proc = self._conn, self._process
        self._next_id += 1
        request_id = self._next_id
        try:
            conn.send((request_id, op, args))
        except (OSError, ValueError) as exc:
            raise self._died(op, f"sending failed: {exc}") from exc
        deadline = time.monotonic() + timeout_s
        try:
            while True:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise self._timed_out(op, timeout_s, motion)
                try:
                    if conn.poll(min(POLL_S, remaining)):
                        reply = conn.recv()
                        break
                except (EOFError, OSError):
                    raise self._died(op) from None
                if not proc.is_alive():
                    raise self._died(op)
        except (KeyboardInterrupt, SystemExit):  # the reply would come later: the session's state is unknown
            stopped = self._dashboard_stop() if motion else ""
            self._discard(f"interrupted while waiting for {op}{stopped}")
            raise
        if not (isinstance(reply, tuple) and len(reply) >= 3 and reply[0] == request_id and reply[1] in ("ok", "err")):
            self._discard(f"garbled reply to {op}")
            raise ProtocolError(
                "the UR worker sent an unexpected reply", self.name, request=op, reply=repr(reply)[:200]
            )
        if reply[1] == "ok":
            return reply[2]
        _, _, class_name, message, fields = reply
        exc = rebuild_error(class_name, message, fields, self.name)
        if isinstance(exc, ConnectionLost):
            self._discard(message)
        raise exc

    def _died(self, op: str, detail: str = "") -> ConnectionLost:
        proc = self._process
        if proc is not None:
            proc.join(1.0)
        how = describe_exit(None if proc is None else proc.exitcode)
        hint = ""
        if proc is not None and proc.exitcode == -signal.SIGSEGV:
            hint = " (ur-rtde crashes like this when the controller closes the RTDE connection)"
        if detail and proc is not None and proc.exitcode is not None:
            detail = ""  # it died before the request: how it died is the news
        reason = f"the UR worker process died during {op}: {how}{hint}{f'; {detail}' if detail else ''}"
        self._discard(reason)
        return ConnectionLost(f"{reason}; the connection to the robot is lost: connect() again", self.name)

    def _timed_out(self, op: str, timeout_s: float, motion: bool) -> DriverTimeout:
        stopped = self._dashboard_stop() if motion else ""
        reason = f"the UR worker did not answer {op} within {timeout_s:.1f} s and was killed{stopped}"
        self._discard(reason)
        return DriverTimeout(f"{reason}; connect() again for a fresh session", self.name)

    def _dashboard_stop(self) -> str:
        """Stop the program on the controller through the dashboard (a plain socket): the move stops with it."""
        try:
            with socket.create_connection((self.host, DASHBOARD_PORT), timeout=2.0) as sock:
                stream = sock.makefile("rwb", buffering=0)
                stream.readline()  # the banner
                sock.sendall(b"stop\n")
                reply = stream.readline().decode(errors="replace").strip()
        except OSError as exc:
            return f"; stopping the program through the dashboard failed ({exc}): the robot may still move, check it"
        return f"; the program on the controller was stopped through the dashboard (reply {reply!r})"

    # -- motion ----------------------------------------------------------------------------------------------------
    def _move(self, kind: str, T_base_tcp: np.ndarray, speed_mm_s: float) -> None:
        T = np.asarray(T_base_tcp, dtype=float)
        speed = float(speed_mm_s)
        with self._lock:
            self._require_session()
            plan = self._request("plan", (kind, T, speed), self.command_timeout_s)
            deadline_s = plan["duration_s"] * self.motion_timeout_factor + self.command_timeout_s
            if kind == "linear":
                args: tuple = (T, speed)
            else:
                args = (T, speed, plan["joint_speed_rad_s"], plan["joint_acceleration_rad_s2"])
            self._request(f"move_{kind}", args, deadline_s, motion=True)

    def move_linear(self, T_base_tcp: np.ndarray, speed_mm_s: float, tool: str | None = None) -> None:
        """``moveL`` to ``T_base_tcp`` (TCP speed ``speed_mm_s``); returns when the TCP is there (1 mm / 0.5 deg).

        ``tool`` is checked by the safety guard (:mod:`drivers.safety`), not here. Raises :class:`MotionRefused`
        (unreachable, outside the safety limits, the script stopped on the way), :class:`SafetyStop`,
        :class:`DriverError` (the control script is not running), :class:`ConnectionLost`, :class:`DriverTimeout`.
        """
        self._move("linear", T_base_tcp, speed_mm_s)

    def move_joint(self, T_base_tcp: np.ndarray, speed_mm_s: float, tool: str | None = None) -> None:
        """``moveJ_IK`` to ``T_base_tcp``: a joint-space move whose TCP never goes faster than ``speed_mm_s``.

        The leading joint turns at ``ω = v / (lever · Σ|Δq_i| / max|Δq|)``, ``lever`` = ``reach_mm`` plus the
        tool's length, at most 1.05 rad/s (:func:`drivers.ur_worker.joint_speed_for_tcp_speed` derives it: each
        joint moves the TCP at most its speed times the lever). Errors as :meth:`move_linear`.
        """
        self._move("joint", T_base_tcp, speed_mm_s)

    def stop(self) -> None:
        """``stopL``: decelerate to rest; harmless when not moving. :class:`ConnectionLost` if the worker is gone.

        Moves block until they end and requests run one at a time, so a stop from another thread runs after the
        move in flight; what interrupts a move is its deadline (the program is stopped through the dashboard) or
        the pendant.
        """
        self._call("stop", motion=True)

    # -- state -----------------------------------------------------------------------------------------------------
    def tcp_pose(self) -> np.ndarray:
        """The TCP pose (4x4, mm) in fresh data from the controller."""
        return self._call("tcp_pose")

    def joints_deg(self) -> np.ndarray:
        """The six joint positions in degrees, base to wrist 3."""
        return self._call("joints_deg")

    def set_tool(self, name: str, T_flange_tcp: np.ndarray) -> None:
        """Declare the tool on the flange: ``setTcp``, checked with ``getTCPOffset``; set again after a reconnect."""
        T = np.asarray(T_flange_tcp, dtype=float)
        self._call("set_tool", name, T)
        self._tool = (name, T.copy())

    def set_digital_output(self, channel: int, on: bool) -> None:
        """Set a digital output (0-7 standard, 8-15 configurable, 16-17 tool) and check it changed."""
        self._call("set_digital_output", channel, bool(on))

    def digital_output(self, channel: int) -> bool:
        """The level of a digital output, same numbering as :meth:`set_digital_output`."""
        return self._call("digital_output", channel)

    def digital_input(self, channel: int) -> bool:
        """The level of a digital input (0-7 standard, 8-15 configurable, 16-17 tool)."""
        return self._call("digital_input", channel)

    def time_s(self) -> float:
        """Wall time (monotonic): a real robot's clock."""
        return time.monotonic()

    def status(self) -> dict:
        """robot_mode, safety_mode, runtime_state (numbers and names), protective_stopped, emergency_stopped,
        program_running, controller_timestamp_s, connected, fresh, speed_scaling, tool, reachability_check."""
        return self._call("status")

    def ping(self) -> dict:
        """``controller_version`` (when the dashboard gave it), ``reachability_check`` (``"inverse kinematics"`` or
        ``"safety limits"``), ``controller_timestamp_s`` and ``round_trip_ms`` (this process to the child to one
        fresh sample of the controller and back)."""
        t0 = time.monotonic()
        reply = self._call("ping")
        reply["round_trip_ms"] = (time.monotonic() - t0) * 1000.0
        return reply

    def unlock(self) -> dict:
        """The operator's recovery (``cell robot unlock``), never called on its own; returns what was done.

        Closes the safety popup, unlocks a protective stop (retried for about 6 s: the controller refuses for
        5 s after the stop), uploads the control script again when it does not run and checks that it runs.
        Refuses an emergency stop (:class:`SafetyStop`, kind "emergency"): release the e-stop, power on and
        release the brakes at the pendant, then unlock.
        """
        # its own waits, three dashboard replies (ur-rtde waits up to 2.5 s for each), and the usual margin
        timeout_s = UNLOCK_WAIT_S + SCRIPT_START_TIMEOUT_S + 3 * 2.5 + self.command_timeout_s
        with self._lock:
            if not self.connected and self._state != "closed":
                return self._recover(timeout_s + self.connect_timeout_s)
        return self._call("unlock", timeout_s=timeout_s)

    def _recover(self, timeout_s: float) -> dict:
        """Unlock without a session: in a protective stop the control script cannot start, so ``connect``
        fails; the worker releases the stop through the dashboard first, then connects."""
        self._discard("replaced by a recovery session")
        self._start_worker()
        try:
            done = self._request("recover", (), timeout_s)
        except DriverError as exc:
            self._discard(f"recovery failed: {exc}")
            self._state, self._reason = "new", f"the last unlock failed: {exc}"
            raise
        self._state, self._reason = "connected", ""
        self._note_controller(done.pop("controller", {}))
        if self._tool is not None:
            self._request("set_tool", self._tool, self.command_timeout_s)
        return done
