"""Every code and every refusal of the project's ``drivers/rapid/SERVER.mod`` has its twin in the emulator.

The RAPID source is read, not copied into this test:

- the **codes** are the ``CASE`` labels of the ``TEST instructionCode`` dispatch in ``HandleRequest``, and
  the **parameter counts** each accepts are read from the ``IF nParams = ... THEN`` that opens its case;
- the **refusals** are the ``! REFUSE: <tag> - <what>`` markers. The test also checks that the markers
  sit where the code refuses: on every ``RETURN`` and ``allRead := FALSE`` of ``ParseRequest``, every
  ``RETURN`` of ``IoIndexOk``, every condition of the dispatch whose failure leaves ``ok`` at 0 (an
  ``IF`` chain without ``ELSE`` around an ``ok := SERVER_OK``, found from the structure of the code),
  the ``DEFAULT`` case, the ``replyTooLong`` check and ``HandleRequest``'s ``ERROR`` handler. A new
  refusal without a marker fails here, and so does a marker without a twin below;
- a few constants and defaults (buffer size, parameter slots, string limits, the bound I/O names, the
  default speed and zone, the 0.5 s pause, the closing of the listening socket after the accept,
  LOGGER.mod's limits and the order in which it drops decimals) are read and compared with the
  emulator's.

Then, against the emulator in its default (SERVER.mod) flavour: every code is answered with ok 1 and
only these codes are, every other parameter count is refused, and every refusal has a request that
triggers it, is answered ``<code> 0`` with nothing changed, and leaves the session going.
"""

from __future__ import annotations

import contextlib
import inspect
import itertools
import re
import socket
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from drivers.emulators import rapid_server
from drivers.emulators.rapid_server import IDENTITY_FRAME, RapidServer, parse_request

REPO = Path(__file__).resolve().parents[3]
SERVER_MOD = REPO / "drivers/rapid/SERVER.mod"
LOGGER_MOD = REPO / "drivers/rapid/LOGGER.mod"
HOST = "127.0.0.1"
WAIT_S = 10.0
FAST = {"logger_port": None, "accept_delay_s": 0.0, "time_scale": 0.0}
MARKER = re.compile(r"!\s*REFUSE:\s*([a-z0-9][a-z0-9-]*)\s+-\s+\S")


# -- reading RAPID ---------------------------------------------------------------------------------------------------


@dataclass
class Statement:
    """One line of RAPID code (comments stripped), with the REFUSE tags of the comment lines right above it."""

    line: int
    code: str
    tags: list[str] = field(default_factory=list)


def _code_part(text: str) -> str:
    """The text before a ``!`` comment that is not inside a string."""
    quoted = False
    for i, ch in enumerate(text):
        if ch == '"':
            quoted = not quoted
        elif ch == "!" and not quoted:
            return text[:i].strip()
    return text.strip()


def statements(path: Path) -> list[Statement]:
    out: list[Statement] = []
    tags: list[str] = []
    for number, raw in enumerate(path.read_text().splitlines(), start=1):
        text = raw.strip()
        if not text:
            tags = []  # a marker belongs to the statement right below it
            continue
        if text.startswith("!"):
            marker = MARKER.match(text)
            if marker:
                tags.append(marker[1])
            elif "REFUSE" in text and text.startswith("! REFUSE"):
                pytest.fail(f"{path.name}:{number}: malformed marker {text!r} (want '! REFUSE: <tag> - <what>')")
            continue
        out.append(Statement(number, _code_part(text), tags))
        tags = []
    return out


def routine(stmts: list[Statement], name: str) -> list[Statement]:
    """The statements of ``PROC name`` / ``FUNC <type> name``, header to end."""
    head = re.compile(rf"(PROC|FUNC\s+\w+)\s+{name}\s*\(")
    start = next(i for i, s in enumerate(stmts) if head.match(s.code))
    end = next(i for i in range(start, len(stmts)) if re.match(r"END(PROC|FUNC)\b", stmts[i].code))
    return stmts[start : end + 1]


def dispatch(handle: list[Statement]) -> list[Statement]:
    """The statements of HandleRequest's ``TEST instructionCode`` ... its ``ENDTEST``."""
    start = next(i for i, s in enumerate(handle) if s.code == "TEST instructionCode")
    depth = 0
    for i in range(start, len(handle)):
        if re.match(r"TEST\b", handle[i].code):
            depth += 1
        elif handle[i].code == "ENDTEST":
            depth -= 1
            if depth == 0:
                return handle[start : i + 1]
    raise AssertionError("no ENDTEST for TEST instructionCode")


@dataclass
class Case:
    codes: list[int]
    body: list[Statement]
    counts: set[int] | None = None  # None for DEFAULT


def cases(block: list[Statement]) -> list[Case]:
    out: list[Case] = []
    for s in block[1:-1]:
        label = re.fullmatch(r"CASE\s+([\d\s,]+):", s.code)
        if label:
            out.append(Case([int(c) for c in label[1].split(",")], []))
        elif s.code == "DEFAULT:":
            out.append(Case([], []))
        else:
            assert out, f"SERVER.mod:{s.line}: a statement before the first CASE"
            assert not re.match(r"TEST\b", s.code), f"SERVER.mod:{s.line}: a TEST inside the dispatch"
            out[-1].body.append(s)
    for case in out:
        if case.codes:
            first = case.body[0].code
            count_check = re.fullmatch(r"IF\s+(nParams\s*=\s*\d+(?:\s+OR\s+nParams\s*=\s*\d+)*)\s+THEN", first)
            assert count_check, f"SERVER.mod: CASE {case.codes} does not open with IF nParams = ... THEN: {first!r}"
            case.counts = {int(n) for n in re.findall(r"nParams\s*=\s*(\d+)", count_check[1])}
    return out


@dataclass
class Chain:
    """One ``IF ... (ELSEIF ...)* (ELSE)? ... ENDIF``."""

    conditions: list[Statement]
    has_else: bool = False
    sets_ok: bool = False


def chains(body: list[Statement]) -> list[Chain]:
    """Every IF chain of a CASE body, in order of their IF."""
    done: list[Chain] = []
    stack: list[Chain] = []
    for s in body:
        if re.match(r"IF\b", s.code):
            assert s.code.endswith("THEN"), f"SERVER.mod:{s.line}: a compact IF the twin test cannot read"
            stack.append(Chain([s]))
            done.append(stack[-1])
        elif re.match(r"ELSEIF\b", s.code):
            stack[-1].conditions.append(s)
        elif s.code == "ELSE":
            stack[-1].has_else = True
        elif s.code == "ENDIF":
            stack.pop()
        elif "ok := SERVER_OK" in s.code:
            for chain in stack:
                chain.sets_ok = True
    assert not stack, "unbalanced IF / ENDIF in a CASE"
    return done


@dataclass
class ServerMod:
    codes: dict[int, set[int]]  # code -> the parameter counts it accepts
    tags: dict[str, int]  # REFUSE tag -> its line
    constants: dict[str, str]


def read_server_mod() -> ServerMod:
    stmts = statements(SERVER_MOD)
    all_tags = [(tag, s.line) for s in stmts for tag in s.tags]
    tags = dict(all_tags)
    assert len(tags) == len(all_tags), f"a REFUSE tag used twice: {sorted(t for t, _ in all_tags)}"
    placed: set[int] = set()  # lines where a marker is required (and found)

    def require(s: Statement, where: str) -> None:
        assert s.tags, f"SERVER.mod:{s.line}: {where} {s.code!r} refuses but has no '! REFUSE:' marker above it"
        placed.add(s.line)

    handle = routine(stmts, "HandleRequest")
    block = dispatch(handle)
    codes: dict[int, set[int]] = {}
    for case in cases(block):
        if not case.codes:  # DEFAULT: the unknown codes
            require(case.body[0], "the DEFAULT case")
            continue
        for code in case.codes:
            assert code not in codes, f"code {code} has two CASEs"
            codes[code] = case.counts or set()
        for chain in chains(case.body)[1:]:  # the first chain is the count check
            if chain.sets_ok and not chain.has_else:
                require(chain.conditions[-1], f"the condition of CASE {case.codes}")
    require(next(s for s in handle if s.code == "IF replyTooLong THEN"), "HandleRequest")
    error = next(i for i, s in enumerate(handle) if s.code == "ERROR")
    require(handle[error + 1], "HandleRequest's ERROR handler")
    for s in routine(stmts, "ParseRequest"):
        if s.code in ("RETURN;", "allRead := FALSE;"):
            require(s, "ParseRequest")
    for s in routine(stmts, "IoIndexOk"):
        if s.code.startswith("RETURN"):
            require(s, "IoIndexOk")
    stray = {tag: line for tag, line in tags.items() if line not in placed}
    assert not stray, f"REFUSE markers where nothing refuses: {stray}"
    constants = {}
    for s in stmts:
        m = re.fullmatch(r"(?:CONST|PERS)\s+\w+\s+(\w+)\s*:=\s*(.+);", s.code)
        if m:
            constants[m[1]] = m[2]
    return ServerMod(codes, tags, constants)


SERVER = read_server_mod()


def pers_array(path: Path, name: str) -> list[str]:
    """The strings of a ``PERS string name{n} := [...];`` that may span lines."""
    text = path.read_text()
    m = re.search(rf"PERS\s+string\s+{name}\{{\d+\}}\s*:=\s*\[(.*?)\];", text, re.S)
    assert m, f"no PERS string {name} in {path.name}"
    return re.findall(r'"([^"]*)"', m[1])


def rapid_record(text: str) -> list[str]:
    return [v.strip() for v in text.strip("[]").split(",")]


# -- the wire --------------------------------------------------------------------------------------------------------


def connect(port: int) -> socket.socket:
    sock = socket.create_connection((HOST, port), timeout=WAIT_S)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


def ask(sock: socket.socket, request: str) -> str:
    sock.sendall(request.encode("latin-1"))
    data = sock.recv(4096)
    assert data, f"no reply to {request!r}"
    return data.decode("latin-1")


def params_of(request: str) -> int:
    """The parameter count of a well-formed request."""
    return len(request.split()) - 2


@pytest.fixture
def served():
    """``served(**kwargs)`` -> (server, client) in SERVER.mod's flavour, closed after the test."""
    with contextlib.ExitStack() as stack:

        def open_(**kwargs) -> tuple[RapidServer, socket.socket]:
            server = stack.enter_context(RapidServer(**(FAST | kwargs)))
            return server, stack.enter_context(contextlib.closing(connect(server.port)))

        yield open_


# -- the codes -------------------------------------------------------------------------------------------------------

# One request each code accepts, for every parameter count it accepts, in an order that works from the
# program's start (35 before 36; 99 last: it ends the session without a reply).
ACCEPTED = [
    "00 #",
    "03 #",
    "04 #",
    "05 #",
    "06 0 0 100 1 0 0 0 #",
    "07 0 0 0 1 0 0 0 #",
    "08 200 60 #",
    "08 100 50 0 0 #",
    "09 1 0 0 0 #",
    "35 1100 100 900 0 0 1 0 #",
    "36 1200 0 900 0 0 1 0 #",
    "01 1100 0 900 0 0 1 0 #",
    "02 0 10 20 0 60 0 #",
    "30 1000 0 900 0 0 1 0 #",
    "32 #",
    "33 #",
    "31 #",
    "34 0 0 0 0 0 0 #",
    "96 #",
    "96 1 #",
    "97 1 #",
    "97 0 1 #",
    "98 #",
    "99 #",
]


def test_the_dispatch_is_read_from_server_mod():
    assert {0, 1, 2, 3, 30, 96, 97, 99} <= set(SERVER.codes)  # the reading found the dispatch
    assert SERVER.codes[8] == {2, 4} and SERVER.codes[97] == {1, 2}


def test_every_code_of_server_mod_is_answered_with_ok_1(served):
    covered = {(int(r.split()[0]), params_of(r)) for r in ACCEPTED}
    wanted = {(code, n) for code, counts in SERVER.codes.items() for n in counts}
    assert covered == wanted, "ACCEPTED must hold one request for each code and parameter count of SERVER.mod"
    _server, client = served(flavour="server_mod")
    for request in ACCEPTED[:-1]:
        code = int(request.split()[0])
        assert ask(client, request).startswith(f"{code} 1 "), request
    client.sendall(b"99 #")
    assert client.recv(4096) == b""  # 99: no reply, the session ends


def test_only_the_codes_of_server_mod_are_known(served):
    _server, client = served()
    for code in range(100):
        if code not in SERVER.codes:
            assert ask(client, f"{code:02d} #") == f"{code} 0 ", code


def test_every_other_parameter_count_is_refused(served):
    server, client = served()
    for code, counts in sorted(SERVER.codes.items()):
        for n in range(rapid_server.N_SLOTS + 1):
            if n not in counts:
                assert ask(client, f"{code:02d} " + "0 " * n + "#") == f"{code} 0 ", (code, n)
    assert server.moves == [] and server.outputs == {} and server.tool == IDENTITY_FRAME


# -- the refusals ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Twin:
    """A request that triggers a refusal: sent after ``setup`` (each answered ok 1) to a server made with ``kwargs``."""

    request: str
    reply: str
    setup: tuple[str, ...] = ()
    kwargs: tuple[tuple[str, object], ...] = ()


SPEED_SET = ("08 100 50 #",)  # so that a malformed request echoes 8
FULL_BUFFER = ("30 1000 0 900 0 0 1 0 #",) * rapid_server.BUFFER_CAPACITY
TWINS: dict[str, list[Twin]] = {
    # ParseRequest: malformed, nothing done, the last readable code echoed
    "empty-request": [Twin("", "8 0 ", SPEED_SET)],  # never on the wire: checked on the parser itself
    "no-hash": [Twin("03", "8 0 ", SPEED_SET), Twin("garbage", "8 0 ", SPEED_SET)],
    "leading-space": [Twin(" 03 #", "8 0 ", SPEED_SET)],
    "no-code-token": [Twin("03#", "8 0 ", SPEED_SET), Twin("#", "8 0 ", SPEED_SET)],
    "unreadable-code": [Twin("abc #", "8 0 ", SPEED_SET), Twin("0x3 #", "8 0 ", SPEED_SET)],
    "too-many-params": [Twin("00 1 2 3 4 5 6 7 8 9 10 11 #", "0 0 ")],
    "empty-param": [Twin("08 100  50 #", "8 0 "), Twin("03  #", "3 0 ")],
    "unreadable-param": [Twin("08 abc 55 #", "8 0 ", SPEED_SET), Twin("08 1e39 55 #", "8 0 ")],
    # the dispatch
    "1-orient": [Twin("01 1000 0 1000 0.5 0 0.5 0 #", "1 0 ")],
    "6-orient": [Twin("06 0 0 0 0 0 0 0 #", "6 0 ")],
    "7-orient": [Twin("07 0 0 0 2 0 0 0 #", "7 0 ")],
    "8-speed": [Twin("08 0 50 #", "8 0 "), Twin("08 100 -1 0 0 #", "8 0 ")],
    "8-axis-speed": [Twin("08 100 50 -1 0 #", "8 0 ")],
    "9-zone": [Twin("09 0 -1 1 0.1 #", "9 0 "), Twin("09 0 1 1 -0.1 #", "9 0 ")],
    "30-full": [Twin("30 1000 0 900 0 0 1 0 #", "30 0 ", FULL_BUFFER)],
    "30-orient": [Twin("30 1000 0 900 0 0 0 0 #", "30 0 ")],
    "35-orient": [Twin("35 1100 100 900 0 0.5 0.5 0 #", "35 0 ")],
    "36-no-circle-point": [Twin("36 1200 0 900 0 0 1 0 #", "36 0 ")],
    "36-orient": [Twin("36 1200 0 900 0 0 2 0 #", "36 0 ", ("35 1100 100 900 0 0 1 0 #",))],
    "96-index": [Twin("96 8 #", "96 0 ")],
    "97-value": [Twin("97 2 1 #", "97 0 "), Twin("97 0.5 #", "97 0 ")],
    "97-index": [Twin("97 1 12 #", "97 0 ")],  # the example
    # IoIndexOk
    "io-index-range": [Twin("97 1 8 #", "97 0 "), Twin("96 -1 #", "96 0 ")],
    "io-index-fraction": [Twin("97 1 0.5 #", "97 0 "), Twin("96 2.5 #", "96 0 ")],
    "output-unbound": [Twin("97 1 1 #", "97 0 ", kwargs=(("bound_outputs", (0, 2)),))],
    "input-unbound": [Twin("96 #", "96 0 ", kwargs=(("bound_inputs", (1,)),))],
    "unknown-code": [Twin("42 #", "42 0 "), Twin("3.7 #", "4 0 "), Twin("10 0 #", "10 0 ")],
    "reply-too-long": [Twin("03 #", "3 0 ", ("07 1E13 1E13 1E13 1 0 0 0 #",))],
    "runtime-error": [
        Twin("97 1 1 #", "97 0 ", kwargs=(("io_offline", (1,)),)),
        Twin("96 1 #", "96 0 ", kwargs=(("io_offline", (1,)),)),
    ],
}


def test_every_refusal_marker_has_a_twin_and_every_twin_a_marker():
    assert set(SERVER.tags) == set(TWINS)


def _state(server: RapidServer) -> tuple:
    """What a request can change (read between two replies, while the server waits for the next request)."""
    return (
        server.tool,
        server.wobj,
        server.speed,
        server.zone,
        list(server.buffer),
        dict(server.outputs),
        list(server.moves),
        server.flange_pose(),
        server.program_running,
    )


@pytest.mark.parametrize(
    ("tag", "twin"),
    [(tag, twin) for tag, twins in TWINS.items() for twin in twins],
    ids=[f"{tag}:{twin.request.strip() or 'empty'}" for tag, twins in TWINS.items() for twin in twins],
)
def test_each_refusal_is_refused_by_the_emulator_with_nothing_changed(served, tag, twin):
    if not twin.request:  # a receive is never empty; the parser refuses it as ParseRequest does
        parsed = parse_request(twin.request, 8.0)
        assert (parsed.code, parsed.count) == (8.0, -1)
        return
    server, client = served(**dict(twin.kwargs))
    for request in twin.setup:
        assert ask(client, request).split(" ")[1] == "1", request
    before = _state(server)
    assert ask(client, twin.request) == twin.reply, f"{tag} (SERVER.mod line {SERVER.tags[tag]})"
    assert _state(server) == before
    assert ask(client, "00 #") == "0 1 "  # the session goes on


# -- constants, defaults and the session -----------------------------------------------------------------------------


def test_constants_match():
    c = SERVER.constants
    assert int(c["BUFFER_SIZE"]) == rapid_server.BUFFER_CAPACITY
    assert int(c["MAX_PARAMS"]) == rapid_server.N_SLOTS
    assert int(c["MAX_LINE"]) == rapid_server.MAX_STRING
    assert int(c["MAX_DATA"]) == rapid_server.MAX_DATA
    assert int(c["MAX_IO"]) == rapid_server.IO_SLOTS
    assert int(c["serverPort"]) == rapid_server.SERVER_PORT
    orient = next(s for s in routine(statements(SERVER_MOD), "UsableOrient") if s.code.startswith("RETURN"))
    assert float(re.search(r"<=\s*([\d.]+);", orient.code)[1]) == rapid_server.USABLE_ORIENT
    logger = {}
    for s in statements(LOGGER_MOD):
        m = re.fullmatch(r"(?:CONST|PERS)\s+\w+\s+(\w+)\s*:=\s*(.+);", s.code)
        if m:
            logger[m[1]] = m[2]
    assert int(logger["MAX_LINE"]) == rapid_server.MAX_STRING
    assert float(logger["CLOCK_LIMIT"]) == rapid_server.LOGGER_CLOCK_LIMIT_S
    assert int(logger["loggerPort"]) == rapid_server.LOGGER_PORT
    assert float(logger["loggerWaitTime"]) == rapid_server.LOGGER_WAIT_S["server_mod"]


def test_the_defaults_match_init_defaults_and_the_io_names():
    init = {
        s.code.split(":=")[0].strip(): s.code.split(":=")[1].strip(" ;")
        for s in routine(statements(SERVER_MOD), "InitDefaults")
        if ":=" in s.code
    }
    server = RapidServer(logger_port=None)
    try:
        assert server.flavour == "server_mod"  # the default
        assert [float(v) for v in rapid_record(init["currentSpeed"])] == list(server.speed)
        zone = rapid_record(init["currentZone"])  # finep pzone_tcp pzone_ori pzone_eax zone_ori zone_leax zone_reax
        assert server.zone == pytest.approx((zone[0] == "TRUE", float(zone[1]), float(zone[2]), float(zone[4])))
        for name, bound in (("doNames", server.bound_outputs), ("diNames", server.bound_inputs)):
            names = pers_array(SERVER_MOD, name)
            assert len(names) == rapid_server.IO_SLOTS
            assert bound == {i for i, n in enumerate(names) if n}, name
        assert server.logger_wait_s == rapid_server.LOGGER_WAIT_S["server_mod"]
    finally:
        server.stop()


@pytest.mark.parametrize(
    ("function", "names", "emulator"),
    [
        ("CartesianMessage", ("posDec", "quatDec", "timeDec"), rapid_server.LOGGER_POSE_DECIMALS),
        ("JointMessage", ("jointDec", "timeDec"), rapid_server.LOGGER_JOINT_DECIMALS),
    ],
)
def test_the_logger_drops_decimals_in_the_same_order(function, names, emulator):
    """Each ``IF <...>Length(...) > MAX_LINE THEN <name> := n;`` of LOGGER.mod is one step of the emulator's."""
    body = [s.code for s in routine(statements(LOGGER_MOD), function)]
    step = {}
    for code in body:
        m = re.fullmatch(r"VAR num (\w+) := (\d+);", code)
        if m and m[1] in names:
            step[m[1]] = int(m[2])
    steps = [tuple(step[n] for n in names)]
    for before, code in itertools.pairwise(body):
        m = re.fullmatch(r"(\w+) := (\d+);", code)
        if m and m[1] in names and re.fullmatch(r"IF \w+Length\(.*\) > MAX_LINE THEN", before):
            step[m[1]] = int(m[2])
            steps.append(tuple(step[n] for n in names))
    assert len(steps) > 1 and tuple(steps) == emulator


def test_the_pause_after_the_accept_matches():
    main = [s.code for s in routine(statements(SERVER_MOD), "main")]
    after = main[main.index("IF AcceptClient() THEN") + 1]
    pause = float(re.fullmatch(r"WaitTime\s+([\d.]+);", after)[1])
    default = inspect.signature(RapidServer).parameters["accept_delay_s"].default
    assert default == pause == 0.5


@pytest.mark.parametrize(
    ("module", "accept", "listener"),
    [(SERVER_MOD, "AcceptClient", "serverSocket"), (LOGGER_MOD, "AcceptLoggerClient", "loggerServer")],
)
def test_a_second_client_is_refused_where_the_listening_socket_closes_after_the_accept(
    served, module, accept, listener
):
    body = [s.code for s in routine(statements(module), accept)]
    at = next(i for i, c in enumerate(body) if c.startswith(f"SocketAccept {listener}"))
    assert body[at + 1] == f"SocketClose {listener};", "the module keeps listening: the twin below does not hold"
    server, first = served(logger_port=0)
    port = server.port if module is SERVER_MOD else server.logger_port
    if module is LOGGER_MOD:
        first = connect(port)
        assert first.recv(1)  # the logger serves it
    else:
        assert ask(first, "00 #") == "0 1 "
    with pytest.raises(ConnectionRefusedError):
        connect(port).close()
    first.close()


def test_99_ends_the_session_without_a_reply(served):
    case_99 = [
        s.code
        for s in next(
            c for c in cases(dispatch(routine(statements(SERVER_MOD), "HandleRequest"))) if 99 in c.codes
        ).body
    ]
    assert "reconnected := TRUE;" in case_99
    serve = [s.code for s in routine(statements(SERVER_MOD), "ServeClient")]
    assert "IF NOT reconnected THEN" in serve  # no reply when reconnected
    server, client = served()
    listens = server.listen_count
    client.sendall(b"99 #")
    assert client.recv(4096) == b""
    assert server.wait_until(lambda: server.listen_count > listens)
    with contextlib.closing(connect(server.port)) as again:
        assert ask(again, "00 #") == "0 1 "
