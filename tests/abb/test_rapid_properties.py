"""Property-based tests of the RAPID codec and client (hypothesis).

- Every command's request and reply round-trips through the codec for any finite float32 values.
- The decoders, fed arbitrary or truncated bytes, return or raise ValueError / RapidError, nothing else.
- The client, answered over a real loopback socket with arbitrary bytes (then a close, or silence),
  agrees with the codec and ends by its deadline; a truncated reply on a connection left open is a
  timeout at the deadline; a valid reply however it is split across packets decodes as if whole.

No upper bound on the wall clock is asserted (how busy the machine is is for ``pbts bench``): a
client that did not end by its deadline would leave the scripted peer waiting past its own 5 s,
which the peer reports as an error. Where the outcome is not a timeout, the client's deadline is
long, so that a loaded machine cannot turn an answer into a timeout.

Run with ``--hypothesis-show-statistics`` for the number of examples each property tried.
"""

import queue
import re
import socket
import struct
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pbts_drake.abb import rapid_protocol as rp
from pbts_drake.abb.rapid_protocol import (
    ACK_SIZE,
    COMMANDS,
    Command,
    RapidClient,
    RapidCommandError,
    RapidConnectionError,
    RapidError,
    RapidProtocolError,
    RapidTimeoutError,
)

pytestmark = pytest.mark.network

CODEC = settings(max_examples=200, deadline=None, database=None)
SOCKET = settings(max_examples=40, deadline=None, database=None)

FLOAT32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
INFO_TEXT = st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=rp.RAPID_STRING_MAX)
REPLY_CODES = sorted(code for code, spec in COMMANDS.items() if spec.has_reply)
FIXED_REPLY_CODES = [code for code in REPLY_CODES if COMMANDS[code].reply_format is not None]
#: The client's timeouts in the socket properties where a timeout is the outcome: short, since
#: those examples wait them out.
TIMEOUT_S = 0.2
#: The client's timeouts where an answer is the outcome: long (a loaded machine).
ANSWER_TIMEOUT_S = 10.0
INFO_IDLE_S = 0.05


@st.composite
def requests(draw):
    """(code, params) of any command, with finite float32 parameters."""
    spec = COMMANDS[draw(st.sampled_from(sorted(COMMANDS)))]
    if spec.code == Command.SET_ZONE:
        return spec.code, (draw(st.booleans()), *draw(st.tuples(FLOAT32, FLOAT32, FLOAT32)))
    return spec.code, tuple(draw(st.lists(FLOAT32, min_size=spec.num_request_values,
                                          max_size=spec.num_request_values)))


@st.composite
def replies(draw, codes=REPLY_CODES):
    """(code, values) of an OK reply to any command that has one."""
    spec = COMMANDS[draw(st.sampled_from(codes))]
    if spec.reply_format is None:
        return spec.code, (draw(INFO_TEXT),)
    n = spec.reply_payload_size // 4
    return spec.code, tuple(draw(st.lists(FLOAT32, min_size=n, max_size=n)))


def _decoded(code, values):
    """What decode_reply gives for the reply encode_reply(code, *values)."""
    spec = COMMANDS[code]
    if spec.reply_format is None:
        return values[0].strip()
    return None if not values else np.array(values, dtype=float)


def _assert_same(actual, expected):
    if isinstance(expected, np.ndarray):
        np.testing.assert_array_equal(actual, expected)
    else:
        assert actual == expected


# ----------------------------------------------------------------------------------------------
# The codec
# ----------------------------------------------------------------------------------------------


@CODEC
@given(requests())
def test_every_request_round_trips(request):
    code, params = request
    data = rp.encode_request(code, *params)
    assert len(data) == COMMANDS[code].request_size
    decoded_code, decoded = rp.decode_request(data)
    assert decoded_code == code
    expected = (int(params[0]), *params[1:]) if code == Command.SET_ZONE else params
    assert decoded == expected  # float32 values survive exactly


@CODEC
@given(replies())
def test_every_reply_round_trips(reply):
    code, values = reply
    data = rp.encode_reply(code, *values)
    assert rp.decode_ack(data[:ACK_SIZE]) == rp.ACK_OK
    _assert_same(rp.decode_reply(code, data[ACK_SIZE:]), _decoded(code, values))


def _returns_or_raises_cleanly(function, *args):
    try:
        function(*args)
    except (ValueError, RapidError):
        pass  # anything else fails the test


@CODEC
@given(st.binary(max_size=80), st.one_of(st.sampled_from(sorted(COMMANDS)), st.integers(0, 0xFFFF)))
def test_decoders_raise_only_value_or_rapid_errors_on_arbitrary_bytes(data, code):
    _returns_or_raises_cleanly(rp.decode_request, data)
    _returns_or_raises_cleanly(rp.decode_ack, data)
    _returns_or_raises_cleanly(rp.decode_reply, code, data)


@CODEC
@given(replies(FIXED_REPLY_CODES), st.data())
def test_a_truncated_fixed_size_reply_is_a_value_error_naming_the_command(reply, data):
    code, values = reply
    payload = rp.encode_reply(code, *values)[ACK_SIZE:]
    if not payload:
        return  # nothing to truncate
    cut = data.draw(st.integers(0, len(payload) - 1), label="cut")
    with pytest.raises(ValueError, match=COMMANDS[code].name):
        rp.decode_reply(code, payload[:cut])


@CODEC
@given(st.sampled_from([Command.GET_JOINT_ANGLES, Command.GET_POSE]), st.data())
def test_a_non_finite_reply_value_is_a_protocol_error_naming_its_field(code, data):
    spec = COMMANDS[code]
    n = spec.reply_payload_size // 4
    values = data.draw(st.lists(FLOAT32, min_size=n, max_size=n), label="values")
    i = data.draw(st.integers(0, n - 1), label="index")
    values[i] = data.draw(st.sampled_from([float("nan"), float("inf"), float("-inf")]), label="bad")
    with pytest.raises(RapidProtocolError, match=re.escape(f"{spec.name} reply: {spec.reply_fields[i]} is ")):
        rp.decode_reply(code, struct.pack(">" + spec.reply_format, *values))


# ----------------------------------------------------------------------------------------------
# The client over a loopback socket
# ----------------------------------------------------------------------------------------------


@dataclass
class Script:
    """What the peer does on one connection: read the request, send ``chunks`` (pausing ``pause_s``
    between them), then close its side (``close``) or wait for the client to go."""

    request_size: int
    chunks: list[bytes]
    close: bool = True
    pause_s: float = 0.0


class ScriptedPeer:
    """A loopback TCP server playing one Script per accepted connection, in turn."""

    def __init__(self):
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.listener.settimeout(0.2)
        self.address = self.listener.getsockname()
        self.scripts: queue.Queue[Script] = queue.Queue()
        self.errors: list[BaseException] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="scripted-rapid-peer", daemon=True)
        self._thread.start()

    def _serve(self):
        while not self._stop.is_set():
            try:
                conn, _ = self.listener.accept()
            except (socket.timeout, TimeoutError):
                continue
            except OSError:
                return
            try:
                with conn:
                    self._play(conn, self.scripts.get(timeout=5.0))
            except BaseException as e:  # reported by the test
                self.errors.append(e)

    def _play(self, conn, script):
        conn.settimeout(5.0)
        request = b""
        while len(request) < script.request_size:
            chunk = conn.recv(script.request_size - len(request))
            if not chunk:
                return
            request += chunk
        try:
            for k, chunk in enumerate(script.chunks):
                if k and script.pause_s:
                    time.sleep(script.pause_s)
                conn.sendall(chunk)
            if script.close:
                conn.shutdown(socket.SHUT_WR)
            while conn.recv(1024):  # until the client closes (its close request, then EOF)
                pass
        except TimeoutError:
            raise  # the client neither read nor closed: reported by the test
        except OSError:
            pass  # the client closed with bytes of ours unread (a reset)

    def close(self):
        self._stop.set()
        self._thread.join(5.0)
        self.listener.close()


@pytest.fixture(scope="module")
def peer():
    server = ScriptedPeer()
    yield server
    server.close()
    assert not server.errors, server.errors


def _call(peer, code, script, timeout_s=TIMEOUT_S):
    """Runs one command against ``script``: (its result or the RapidError it raised, the seconds it
    took, whether it left the client faulted)."""
    peer.scripts.put(script)
    client = RapidClient(reply_timeout_s=timeout_s, move_timeout_s=timeout_s, info_idle_s=INFO_IDLE_S)
    client.connect(*peer.address, timeout_s=2.0)
    command = getattr(client, COMMANDS[code].name)
    args = {Command.MOVE_JOINTS: ((0.0,) * 6,), Command.MOVE_LINEAR: ((300, 0, 200, 0, 0, 1, 0),),
            Command.MOVE_CIRCULAR: ((300, 0, 200, 0, 0, 1, 0), (310, 10, 200, 0, 0, 1, 0)),
            Command.SET_TCP: ((0, 0, 89.1, 1, 0, 0, 0),), Command.SET_WORK_OBJECT: ((0, 0, 0, 1, 0, 0, 0),),
            Command.SET_SPEED: (100.0, 50.0)}.get(code, ())
    start = time.monotonic()
    try:
        outcome = command(*args)
    except RapidError as e:  # anything else fails the test
        outcome = e
    elapsed = time.monotonic() - start
    faulted = client.faulted
    client.close()
    return outcome, elapsed, faulted


def _codec_outcome(code, data, closed):
    """What the client must make of ``data`` followed by the peer closing (``closed``) or going
    quiet: a value, or the type of the RapidError."""
    spec = COMMANDS[code]
    incomplete = RapidConnectionError if closed else RapidTimeoutError
    if len(data) < ACK_SIZE:
        return incomplete
    ack = rp.decode_ack(data[:ACK_SIZE])
    if ack == rp.ACK_ERROR:
        return RapidCommandError
    if ack != rp.ACK_OK:
        return RapidProtocolError
    if spec.reply_format is None:  # get_info: text ended by a quiet; a close before it is an error
        if len(data) == ACK_SIZE:
            return incomplete
        return RapidConnectionError if closed else rp.decode_reply(code, data[ACK_SIZE:])
    payload = data[ACK_SIZE:ACK_SIZE + spec.reply_payload_size]
    if len(payload) < spec.reply_payload_size:
        return incomplete
    try:
        return rp.decode_reply(code, payload)
    except RapidProtocolError:
        return RapidProtocolError


ACKS = st.sampled_from([b"\x00\x00", b"\x00\x01", b"\x00\x01", b"\x00\x02", b"\xff\xff"])
STREAMS = st.one_of(st.binary(max_size=64), st.tuples(ACKS, st.binary(max_size=40)).map(b"".join))


@SOCKET
@given(st.sampled_from(REPLY_CODES), STREAMS, st.booleans())
def test_client_agrees_with_the_codec_on_arbitrary_bytes(peer, code, data, closed):
    expected = _codec_outcome(code, data, closed)
    timeout_s = TIMEOUT_S if expected is RapidTimeoutError else ANSWER_TIMEOUT_S
    outcome, elapsed, faulted = _call(peer, code, Script(COMMANDS[code].request_size, [data], close=closed),
                                      timeout_s=timeout_s)
    if isinstance(expected, type):
        assert isinstance(outcome, expected), (outcome, expected)
        assert faulted
    else:
        _assert_same(outcome, expected)
        assert not faulted
    if expected is RapidTimeoutError:
        assert elapsed >= TIMEOUT_S - 1e-3  # not before its deadline


@pytest.mark.slow
@SOCKET
@given(replies(), st.data())
def test_a_truncated_reply_on_an_open_connection_times_out_at_the_deadline(peer, reply, data):
    code, values = reply
    full = rp.encode_reply(code, *values)
    cut = data.draw(st.integers(0, len(full) - 1), label="cut")
    shorter_text = COMMANDS[code].reply_format is None and cut > ACK_SIZE
    outcome, elapsed, faulted = _call(peer, code, Script(COMMANDS[code].request_size, [full[:cut]], close=False),
                                      timeout_s=ANSWER_TIMEOUT_S if shorter_text else TIMEOUT_S)
    if shorter_text:
        assert outcome == rp.decode_reply(code, full[ACK_SIZE:cut])  # a shorter text, ended by the quiet
        assert not faulted
    else:
        assert isinstance(outcome, RapidTimeoutError), outcome
        assert outcome.command == COMMANDS[code].name and outcome.timeout_s == TIMEOUT_S and faulted
        assert elapsed >= TIMEOUT_S - 1e-3  # at the deadline, not before


@SOCKET
@given(replies(FIXED_REPLY_CODES), st.data())
def test_a_valid_reply_split_anyhow_decodes_as_if_whole(peer, reply, data):
    code, values = reply
    full = rp.encode_reply(code, *values)
    cuts = sorted(data.draw(st.sets(st.integers(1, len(full) - 1), max_size=4), label="cuts")) if len(full) > 1 else []
    chunks = [full[a:b] for a, b in zip([0, *cuts], [*cuts, len(full)])]
    outcome, elapsed, faulted = _call(peer, code, Script(COMMANDS[code].request_size, chunks, close=False,
                                                         pause_s=0.01), timeout_s=ANSWER_TIMEOUT_S)
    _assert_same(outcome, _decoded(code, values))
    assert not faulted
