"""The wire messages' fast decoding paths accept what the full validation accepts, and
build the same message; anything else goes through that validation."""

from __future__ import annotations

import dataclasses
import zlib
from unittest import mock

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zformation.control.geometry import Circle, Polygon, Segment
from zformation.net import messages
from zformation.net.messages import (
    CRC_TAIL,
    Command,
    MessageError,
    Sense,
    State,
    Truth,
    encode_states,
    pack,
    unpack,
)

NEAR = [0.0, -1.0, 1, -1, True, None, "x", float("nan"), float("inf"), 1e308, [1.0, 2.0],
        [1.0, 2.0, 3.0, 4.0]]
JUNK = st.one_of(st.sampled_from(NEAR), st.floats(),
                 st.lists(st.one_of(st.sampled_from(NEAR), st.integers(-2, 3), st.floats(-5, 5)),
                          max_size=4))
XY = st.lists(st.floats(-10.0, 10.0), min_size=2, max_size=2)
OBSTACLE = st.one_of(
    st.fixed_dictionaries({"type": st.just("circle"), "center": XY,
                           "radius": st.floats(0.1, 2.0)}),
    st.fixed_dictionaries({"type": st.just("segment"), "start": XY, "end": XY}),
    st.fixed_dictionaries({"type": st.just("polygon"),
                           "vertices": st.lists(XY, min_size=3, max_size=4)}))
FLOAT = st.floats(-10.0, 10.0)
COMMON = {"v": st.just(1), "id": st.integers(0, 5), "tick": st.integers(0, 5), "t": FLOAT}
OBSTACLES = st.lists(OBSTACLE, max_size=3)
SENSE = st.fixed_dictionaries({
    **COMMON, "pose": st.lists(FLOAT, min_size=3, max_size=3), "obstacles": OBSTACLES,
    "clock": st.sampled_from(["lockstep", "realtime"]),
    "members": st.lists(st.integers(0, 5), max_size=4)})
STATE = st.fixed_dictionaries({
    **COMMON, "seq": st.integers(0, 5), "pose": st.lists(FLOAT, min_size=3, max_size=3),
    "obstacles": OBSTACLES, "velocity": XY, "stamp": FLOAT})
COMMAND = st.fixed_dictionaries({**COMMON, "cmd": XY})
TRUTH = st.integers(0, 4).flatmap(lambda n: st.fixed_dictionaries({
    "v": st.just(1), "tick": st.integers(0, 5), "t": FLOAT,
    "ids": st.lists(st.integers(-2, 9), min_size=n, max_size=n),
    "poses": st.lists(st.lists(FLOAT, min_size=3, max_size=3), min_size=n, max_size=n)}))


def with_crc(obj: dict) -> bytes:
    """A state's payload as State.encode ends it: the CRC-32 of what comes before."""
    body = pack({**obj, "crc": b"\0\0\0\0"})[:-len(CRC_TAIL) - 4]
    return body + CRC_TAIL + zlib.crc32(body).to_bytes(4, "big")


@st.composite
def spoiled(draw, message: st.SearchStrategy) -> dict:
    """A well-formed message, or one with a few values (or obstacle values) replaced."""
    obj = draw(message)
    for _ in range(draw(st.integers(0, 3))):
        obstacles = obj["obstacles"] if isinstance(obj.get("obstacles"), list) else []
        dicts = [o for o in obstacles if isinstance(o, dict)]
        target = draw(st.sampled_from(dicts)) if dicts and draw(st.booleans()) else obj
        target[draw(st.sampled_from(sorted(set(target) - {"v"})))] = draw(JUNK)
    return obj


FAST = {Sense: "_plain_sense", State: "_plain_state", Command: "_plain_command",
        Truth: "_plain_truth"}
BASES = [
    Sense(2, 7, 0.35, (1.0, -2.0, 0.5), (Circle((3.8, -1.8), 0.4),
                                        Segment((0.0, 1.0), (2.0, 1.0))), "lockstep", (0, 2, 3)),
    State(2, 7, 0.35, 8, (1.0, -2.0, 0.5), (Segment((0.0, 1.0), (2.0, 1.0)),
                                           Circle((3.8, -1.8), 0.4)), (0.1, 0.2), 9.5),
    Command(2, 7, 0.35, (0.3, -0.1)),
    Truth(7, 0.35, (0, 2, 3), ((1.0, -2.0, 0.5), (0.0, 1.5, -3.1), (2.0, 2.0, 0.0)))]


def wire(kind: type, obj: dict) -> bytes:
    return with_crc(obj) if kind is State else pack(obj)


def outcome(kind: type, payload: bytes):
    try:
        return kind.decode(payload)
    except MessageError as exc:
        return exc.reason


def assert_decoded_as_without_the_fast_path(kind: type, payload: bytes) -> None:
    got = outcome(kind, payload)
    with mock.patch.object(messages, FAST[kind], lambda o: None):
        want = outcome(kind, payload)
    assert got == want and type(got) is type(want), unpack(payload)


@pytest.mark.parametrize(("kind", "strategy"), [(Sense, SENSE), (State, STATE),
                                                (Command, COMMAND), (Truth, TRUTH)],
                         ids=FAST.values())
@settings(max_examples=500, deadline=None)
@given(data=st.data())
def test_the_fast_path_decodes_as_the_full_validation(kind, strategy, data):
    assert_decoded_as_without_the_fast_path(kind, wire(kind, data.draw(spoiled(strategy))))


def one_value_off(obj: dict):
    """`obj` with one value, or one element of a list, or one obstacle's value, replaced by
    each of NEAR: every near miss of a well-formed message."""
    for key, value in obj.items():
        places = [(obj, key)]
        if isinstance(value, list):
            places += [(value, k) for k in range(len(value))]
            for item in value:
                if isinstance(item, dict):
                    places += [(item, k) for k in item]
                    places += [(item[k], m) for k in item if isinstance(item[k], list)
                               for m in range(len(item[k]))]
        for where, k in places:
            for junk in NEAR:
                was = where[k]
                where[k] = junk
                yield obj
                where[k] = was


@pytest.mark.parametrize("message", BASES, ids=FAST.values())
def test_near_misses_decode_as_the_full_validation(message):
    tried = 0
    for obj in one_value_off(unpack(message.encode())):
        assert_decoded_as_without_the_fast_path(type(message), wire(type(message), obj))
        tried += 1
    assert tried >= 6 * len(NEAR)


@pytest.mark.parametrize("message", BASES, ids=FAST.values())
def test_what_the_senders_write_takes_the_fast_path(message):
    assert getattr(messages, FAST[type(message)])(unpack(message.encode())) == message


@given(st.lists(st.tuples(st.integers(0, 70000),
                          st.lists(st.floats(allow_nan=False, width=64), min_size=5,
                                   max_size=5)), min_size=1, max_size=6),
       st.integers(0, 1 << 20), st.floats(0.0, 1e6), st.booleans())
def test_states_from_arrays_are_each_states_bytes(robots, tick, t, sees):
    """encode_states, the batch run's states of a tick from arrays, writes every State's
    own encoding, byte for byte (ids of every msgpack width, any floats, obstacles)."""
    ids = [rid for rid, _ in robots]
    values = np.array([v for _, v in robots], dtype=float)
    seen = (Circle((1.0, 2.0), 0.5), Segment((0.0, 0.0), (1.0, -1.0)))
    obstacles = [seen if sees and k % 2 else () for k in range(len(ids))]
    got = encode_states(ids, tick, t, tick + 1, values[:, :3], obstacles, values[:, 3:], t)
    assert got == [State(rid, tick, t, tick + 1, tuple(v[:3]), obs, tuple(v[3:]), t).encode()
                   for rid, v, obs in zip(ids, values.tolist(), obstacles, strict=True)]


# -- a message taken as it was made (the batch's bus): plain only if its bytes decode to it
ODD = st.one_of(st.sampled_from(NEAR), st.builds(np.float64, FLOAT), st.integers(-2, 3))


def field(good: st.SearchStrategy) -> st.SearchStrategy:
    return st.one_of(good, good, good, ODD)


def vector(n: int) -> st.SearchStrategy:
    return field(st.tuples(*[field(FLOAT)] * n) | st.lists(FLOAT, min_size=n, max_size=n))


OBSTACLE_MADE = st.one_of(
    st.builds(Circle, vector(2), field(st.floats(0.1, 2.0))),
    st.builds(Segment, vector(2), vector(2)),
    st.builds(Polygon, field(st.lists(vector(2), min_size=2, max_size=4).map(tuple))))
OBSTACLES_MADE = field(st.lists(OBSTACLE_MADE, max_size=3).map(tuple))
NATURAL = field(st.integers(0, 5))
MADE = {
    Sense: st.builds(Sense, NATURAL, NATURAL, field(FLOAT), vector(3), OBSTACLES_MADE,
                     field(st.sampled_from(["lockstep", "realtime"])),
                     field(st.lists(NATURAL, max_size=3).map(tuple))),
    State: st.builds(State, NATURAL, NATURAL, field(FLOAT), NATURAL, vector(3), OBSTACLES_MADE,
                     vector(2), field(FLOAT)),
    Command: st.builds(Command, NATURAL, NATURAL, field(FLOAT), vector(2)),
    Truth: st.builds(Truth, NATURAL, field(FLOAT), field(st.lists(NATURAL, max_size=3).map(tuple)),
                     field(st.lists(vector(3), max_size=3).map(tuple)))}


@pytest.mark.parametrize("kind", list(MADE), ids=[k.__name__ for k in MADE])
@settings(max_examples=400, deadline=None)
@given(data=st.data())
def test_a_plain_message_is_what_its_bytes_decode_to(kind, data):
    """Every field of the type decoding gives (repr tells 1 from 1.0, a list from a tuple,
    numpy's float from Python's): what lets the bus hand a core the message itself."""
    message = data.draw(MADE[kind])
    if message.plain():
        assert repr(kind.decode(message.encode())) == repr(message)


@pytest.mark.parametrize("message", BASES, ids=FAST.values())
def test_what_the_senders_write_is_plain(message):
    polygon = Polygon(((0.0, 0.0), (1.0, 0.0), (0.0, 1.0)))
    assert message.plain()
    if hasattr(message, "obstacles"):
        with_polygon = dataclasses.replace(message, obstacles=(*message.obstacles, polygon))
        assert with_polygon.plain() and type(message).decode(with_polygon.encode()) == with_polygon
    assert not dataclasses.replace(message, t=float("nan")).plain()
