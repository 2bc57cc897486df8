"""The wire schema: round trips, and every malformed message rejected with its reason."""

import functools
import math

import jsonschema
import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from platoon.deploy.wire import (
    JSON_SCHEMAS,
    KEY_EXPRESSIONS,
    MAX_PAYLOAD,
    Alarm,
    Estimate,
    Fault,
    Keys,
    LinkGap,
    LinkMessage,
    LogDecoder,
    Measurement,
    NewsItem,
    RoundMessage,
    Stats,
    Stop,
    SwitchReason,
    Topology,
    Truth,
    WireError,
    decode,
    encode,
    json_form,
    message_kind,
    parse_key,
    validate_run_name,
)

KEYS = Keys("test")
XHAT = np.linspace(-3.0, 8.0, 6)


#: One message of every kind, on its key.
EXAMPLES = [
    (KEYS.meas(2), Measurement(3, 0.3, -12.5)),
    (KEYS.truth, Truth(0, 0.0, (1, 2), XHAT)),
    (KEYS.link(2, 1), LinkMessage(4, 2, 1.25, XHAT, (1, 2))),
    (KEYS.est(1), Estimate(4, 1, (1, 2), XHAT)),
    (KEYS.stop, Stop(300)),
    (KEYS.stats("vehicle-1"), Stats("vehicle-1", {"sent": 3, "rejected:stale": 1})),
    (KEYS.fault, Fault("loss", 1, 2, 0.2, 0.3, k=7)),
    (KEYS.link(2, 1), LinkGap(5, 2)),
    (KEYS.alarm(2), Alarm(12, 2, 3, "onset", 3, 5.2, 4.4)),
    (KEYS.fault, Fault("sensor", 3, 3, p=0.05, k=40, kind="spikes", size=5.0, steps=20)),
    (KEYS.link(2, 1), LinkGap(5, 2, round=3)),
    (KEYS.link(2, 1), RoundMessage(5, 2, 2, (NewsItem(2, 5, 1.5, bytes(range(64))), NewsItem(4, 3, -7.0)))),
    (KEYS.topology(2), Topology(9, 2, "node-3", (1, 2, 4), (3,), ((1, 2),), SwitchReason.BOOK)),
    (KEYS.announcement(2), Topology(9, 2, "link-1-2", (1, 2, 4), (), ((1, 2),), SwitchReason.ANNOUNCE)),
]


@pytest.mark.parametrize(("key", "message"), EXAMPLES)
def test_round_trip_is_exact(key, message):
    decoded = decode(KEYS, key, encode(message))
    assert type(decoded) is type(message)
    for name, value in vars(message).items():
        np.testing.assert_array_equal(getattr(decoded, name), value)


def test_floats_travel_as_float64():
    x = np.array([1 / 3, math.pi, 1e-300, -2.5e300, 0.1, 7.0])
    decoded = decode(KEYS, KEYS.est(1), encode(Estimate(1, 1, (1, 2), x)))
    assert decoded.xhat.tobytes() == x.tobytes()


def _link(**fields):
    """A link message's map (format 2: its state a bin), ``fields`` put in."""
    data = {"v": 2, "k": 5, "src": 2, "y": 1.0, "xhat": XHAT.tobytes(), "vehicles": [1, 2]}
    data.update(fields)
    return msgpack.packb(data)


def _link_1(**fields):
    """The same in format 1 (older logs): its state a list of floats."""
    return _link(**{"v": 1, "xhat": XHAT.tolist(), **fields})


INF = float("inf")


@pytest.mark.parametrize(
    ("key", "payload", "reason"),
    [
        (KEYS.link(2, 1), b"\xc1\xc1 not msgpack", "not msgpack"),
        (KEYS.link(2, 1), msgpack.packb([1, 2, 3]), "not a msgpack map"),
        (KEYS.link(2, 1), _link(v=3), r"format version 3 is not 2 \(nor 1, of older logs\)"),
        (KEYS.link(2, 1), _link(src=3), "sender 3 does not match the key's 2"),
        (KEYS.link(2, 1), _link(k=-1), "'k' must be an integer >= 1"),
        (KEYS.link(2, 1), _link(k=True), "'k' must be an integer"),
        (KEYS.link(2, 1), _link(y=float("nan")), "'y' must be a finite number"),
        (KEYS.link(2, 1), _link(xhat=np.array([*XHAT[:5], INF]).tobytes()), "6 finite numbers"),
        (KEYS.link(2, 1), _link(xhat=np.array([*XHAT[:5], np.nan]).tobytes()), "6 finite numbers"),
        (KEYS.link(2, 1), _link(xhat=XHAT[:5].tobytes()), "the bytes of 6 float64 numbers"),
        (KEYS.link(2, 1), _link(xhat=XHAT.tobytes() + b"\x00"), "the bytes of 6 float64 numbers"),
        (KEYS.link(2, 1), _link(xhat=XHAT.tolist()), "the bytes of 6 float64 numbers"),
        (KEYS.link(2, 1), _link(xhat="a" * 48), "the bytes of 6 float64 numbers"),
        (KEYS.link(2, 1), _link(v=1), "list of 6 numbers"),
        (KEYS.link(2, 1), _link_1(xhat=[*XHAT.tolist()[:5], INF]), "6 finite numbers"),
        (KEYS.link(2, 1), _link_1(xhat=XHAT.tolist()[:5]), "list of 6 numbers"),
        (KEYS.link(2, 1), _link_1(xhat=["a"] * 6), "numbers only"),
        (KEYS.link(2, 1), _link_1(xhat=["1.5"] * 6), "float64 numbers only"),
        (KEYS.link(2, 1), _link_1(xhat=[1, 2, 3, 4, 5, 6]), "float64 numbers only"),
        (KEYS.link(2, 1), _link_1(xhat=[True] * 6), "float64 numbers only"),
        (KEYS.link(2, 1), _link(vehicles=[1, True]), "distinct ids"),
        (KEYS.link(2, 1), _link(vehicles=[0, 1]), "distinct ids"),
        (KEYS.link(2, 1), _link(vehicles=[1, 1]), "distinct ids"),
        (KEYS.link(2, 3), _link(), "outside the estimate's vehicles"),
        (KEYS.link(2, 1), msgpack.packb({"v": 1, "k": 1}), "'src' must be an integer"),
        ("platoon/test/link/x/1", _link(), "not a vehicle id"),
        ("platoon/other/link/2/1", _link(), "not in run 'test'"),
        ("platoon/test/unknown", msgpack.packb({"v": 1}), "unknown key"),
        (
            KEYS.est(1),
            msgpack.packb({"v": 1, "k": 1, "vehicle": 2, "vehicles": [1, 2], "xhat": XHAT.tolist()}),
            "does not match the key's 1",
        ),
        (
            KEYS.stats("plant"),
            msgpack.packb({"v": 1, "role": "plant", "counts": {"sent": -1}}),
            "integers >= 0",
        ),
        (KEYS.link(2, 1), b"\x00" * (MAX_PAYLOAD + 1), "exceeds"),
    ],
)
@pytest.mark.parametrize("read", [functools.partial(decode, KEYS), LogDecoder(KEYS)], ids=["decode", "log"])
def test_malformed_messages_are_rejected_with_a_reason(key, payload, reason, read):
    with pytest.raises(WireError, match=reason):
        read(key, payload)


@pytest.mark.parametrize(("key", "message"), EXAMPLES)
def test_a_log_decoder_gives_what_decode_gives(key, message):
    decoder, payload = LogDecoder(KEYS), encode(message)
    for _ in range(2):  # parsed, then taken from what it holds
        assert encode(decoder(key, payload)) == encode(decode(KEYS, key, payload))


@pytest.mark.parametrize(
    ("key", "reason"),
    [
        (KEYS.link(2, 3), "outside the estimate's vehicles"),
        (KEYS.link(3, 1), "sender 2 does not match the key's 3"),
        (KEYS.est(2), "'vehicle' must be an integer"),
    ],
)
def test_a_log_decoder_checks_a_payload_on_every_key_it_comes_on(key, reason):
    decoder, payload = LogDecoder(KEYS), _link()  # vehicle 2's message over vehicles 1 and 2
    assert decoder(KEYS.link(2, 1), payload).src == 2
    with pytest.raises(WireError, match=reason):
        decoder(key, payload)


@pytest.mark.parametrize("run", ["", "a/b", "**", "x" * 65, "run name"])
def test_run_names_cannot_break_key_expressions(run):
    with pytest.raises(ValueError, match="run name"):
        validate_run_name(run)


@pytest.mark.parametrize(("key", "message"), EXAMPLES)
def test_every_encoded_message_is_what_its_declared_schema_says(key, message):
    # The schema is the declaration the formats reference and the Foxglove export are made from.
    kind = message_kind(KEYS, key)
    jsonschema.validate(json_form(encode(message)), JSON_SCHEMAS[kind])


@pytest.mark.parametrize(
    ("key", "message"), [example for example in EXAMPLES if not isinstance(example[1], RoundMessage)]
)
def test_a_message_of_format_1_decodes_as_it_did(key, message):
    """Older logs (and older peers) carry states as lists of floats: they read as before."""
    data = {**json_form(encode(message)), "v": 1}
    decoded = decode(KEYS, key, msgpack.packb(data))
    for name, value in vars(message).items():
        np.testing.assert_array_equal(getattr(decoded, name), value)


def test_a_state_travels_as_its_bytes_and_is_not_to_be_written():
    """Format 2: the float64s' bytes, little-endian, 8 a number (a list took 9); the decoded
    array reads them in place, so a receiver cannot write into what a log decoder shares."""
    payload = encode(Estimate(4, 1, (1, 2), XHAT))
    assert msgpack.unpackb(payload)["xhat"] == XHAT.astype("<f8").tobytes()
    as_list = msgpack.packb({**json_form(payload), "v": 1})
    assert len(as_list) - len(payload) == len(XHAT) - 1  # a byte a number, but a bin's longer head
    with pytest.raises(ValueError, match="read-only"):
        decode(KEYS, KEYS.est(1), payload).xhat[0] = 1.0


def test_every_kind_has_a_key_expression_and_a_schema():
    assert set(KEY_EXPRESSIONS) == set(JSON_SCHEMAS) == {message_kind(KEYS, key) for key, _ in EXAMPLES}
    for kind, expression in KEY_EXPRESSIONS.items():
        concrete = expression.replace("<i>", "2").replace("<src>", "1").replace("<dst>", "2")
        assert message_kind(KEYS, f"{KEYS.root}/{concrete.replace('<role>', 'plant')}") == kind


def test_a_vehicles_keys_are_its_own():
    """A vehicle's grant and its publishers read ``links_from`` and ``reports``."""
    assert [parse_key(KEYS, key) for key in KEYS.reports(3)] == [
        ("est", {"i": "3"}),
        ("topology", {"i": "3"}),
        ("announce", {"i": "3"}),
        ("alarm", {"i": "3"}),
    ]
    links = zenoh.KeyExpr(KEYS.links_from(3))
    assert links.intersects(KEYS.link(3, 12)) and not links.intersects(KEYS.link(13, 3))


def test_a_topology_with_an_unknown_reason_is_refused():
    data = msgpack.unpackb(encode(EXAMPLES[-1][1]))
    with pytest.raises(WireError, match="'reason' must be one of"):
        decode(KEYS, KEYS.topology(2), msgpack.packb({**data, "reason": "because I say so"}))


def test_an_announcement_is_one_and_a_switch_is_none():
    """Every vehicle follows the announcements (and no other vehicle's switches): a switch on an
    announcement's key would take links down. Logs of before the announcements had keys of their
    own hold them on ``topology/<i>``, which still reads them."""
    switch, announcement = EXAMPLES[-2][1], EXAMPLES[-1][1]
    with pytest.raises(WireError, match="an announcement's reason is 'gain book', not 'announce'"):
        decode(KEYS, KEYS.announcement(2), encode(switch))
    assert decode(KEYS, KEYS.topology(2), encode(announcement)) == announcement


#: Anything msgpack can carry: what a hostile sender may put in a message, nested.
_MSGPACK_INT = st.integers(min_value=-(2**63), max_value=2**64 - 1)
_ANY_VALUE = st.recursive(
    st.none() | st.booleans() | _MSGPACK_INT | st.floats() | st.text(max_size=8) | st.binary(max_size=64),
    lambda inner: (
        st.lists(inner, max_size=8) | st.dictionaries(st.text(max_size=8) | _MSGPACK_INT, inner, max_size=8)
    ),
    max_leaves=24,
)
_FUZZ = settings(max_examples=300, deadline=None, derandomize=True)


#: Shared by the fuzzed examples, so that some come to it parsed already.
_LOG_DECODER = LogDecoder(KEYS, size=16)


def _decoded_or_refused(key: str, payload: bytes) -> None:
    """``decode`` returns a message or raises WireError, and nothing else, whatever it is given;
    a log's decoder gives the same message, or refuses it for the same reason."""
    outcomes = []
    for read in (functools.partial(decode, KEYS), _LOG_DECODER):
        try:
            outcomes.append(encode(read(key, payload)))
        except WireError as error:
            outcomes.append(str(error))
    assert outcomes[0] == outcomes[1]


@_FUZZ
@given(st.sampled_from(EXAMPLES), st.data())
def test_a_real_message_with_any_one_field_forged_is_decoded_or_refused(example, data):
    key, message = example
    fields = msgpack.unpackb(encode(message))
    fields[data.draw(st.sampled_from([*sorted(fields), "unasked"]))] = data.draw(_ANY_VALUE)
    _decoded_or_refused(key, msgpack.packb(fields))


@_FUZZ
@given(
    st.sampled_from([key for key, _ in EXAMPLES]) | st.text(max_size=24).map(f"{KEYS.root}/".__add__),
    st.binary(max_size=256) | _ANY_VALUE.map(msgpack.packb),
)
def test_any_payload_on_any_key_of_the_run_is_decoded_or_refused(key, payload):
    _decoded_or_refused(key, payload)
