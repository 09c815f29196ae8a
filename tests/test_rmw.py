"""zformation.ros2.rmw against strings and bytes that rmw_zenoh's own sources show.

Origins of the golden values:
- DESIGN: ros2/rmw_zenoh docs/design.md @ 2feea92b2e423b74ae2a4c0171c56ac851db45af
  ("Topic and Service name mapping to Zenoh key expressions", "Graph Cache", "Publishers").
- GRAPH_TEST: ros2/rmw_zenoh rmw_zenoh_cpp/test/test_graph_cache.cpp
  @ f1695e687f11ddf6a8c06d149d7c815df9c7d5e4 (2026).
- QOS_TEST: ros2/rmw_zenoh rmw_zenoh_cpp/test/test_liveliness_utils.cpp
  @ 325a227c794de3f1d3838d238f2410d2599ef52d (2026).
- XXH_SANITY: Cyan4973/xxHash cli/xsum_sanity_check.c @ dde858b9a2e1ea650bd7105f368f5a9c1e52a284
  (XSUM_XXH128_testdata, seed 0).
- ROSZ_HASHES: ZettaScaleLabs/ros-z crates/ros-z-codegen/tests/hash_regression.rs
  @ cf6e133aaac3fe27a7d867bf82fdd2193a8412d6 (2026-05-03, hashes of the Jazzy interfaces).
"""

import struct

import pytest
import zenoh.ext
from hypothesis import given
from hypothesis import strategies as st

from zformation.ros2 import rmw
from zformation.ros2.msgs import type_hash
from zformation.ros2.rmw import EntityKind, QoS

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"  # DESIGN
ADD_TWO_INTS_HASH = (  # DESIGN
    "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a")
LISTENER_ZID = "aac3178e146ba6f1fc6e6a4085e77f21"  # DESIGN
# DESIGN, "Graph Cache": the listener's node and subscription, the talker's publisher, the
# add_two_ints server and client (demo_nodes_cpp).
LISTENER_NODE = "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
LISTENER_SUB = (
    "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
    "std_msgs::msg::dds_::String_/" + STRING_HASH + "/::,10:,:,:,,")
TALKER_PUB = (
    "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
    "std_msgs::msg::dds_::String_/" + STRING_HASH + "/::,7:,:,:,,")
ADD_TWO_INTS_SERVER = (
    "@ros2_lv/2/f9980ee0495eaafb3e38f0d19e2eae12/0/10/SS/%/%/add_two_ints_server/"
    "%add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/" + ADD_TWO_INTS_HASH
    + "/::,10:,:,:,,")
ADD_TWO_INTS_CLIENT = (
    "@ros2_lv/2/e1dc8d1b45ae8717fce78689cc655685/0/10/SC/%/%/add_two_ints_client/"
    "%add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/" + ADD_TWO_INTS_HASH
    + "/::,10:,:,:,,")


# --- data keys ---------------------------------------------------------------------------

@pytest.mark.parametrize(("domain", "topic", "type_name", "hash_", "key"), [
    # DESIGN: `chatter`, `chatter` under /robot1, `add_two_ints` with ROS_DOMAIN_ID=2
    (0, "/chatter", "std_msgs/msg/String", STRING_HASH,
     "0/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH),
    (0, "/robot1/chatter", "std_msgs/msg/String", STRING_HASH,
     "0/robot1/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH),
    (2, "/add_two_ints", "example_interfaces/srv/AddTwoInts", ADD_TWO_INTS_HASH,
     "2/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/" + ADD_TWO_INTS_HASH),
])
def test_data_key_golden(domain, topic, type_name, hash_, key):
    assert rmw.topic_key(domain, topic, type_name, hash_) == key
    assert rmw.parse_topic_key(key) == rmw.TopicKey(domain, topic, type_name, hash_)


def test_data_key_keeps_inner_slashes_and_resolves_relative_names():
    # The data key is not mangled (liveliness_utils.cpp TopicInfo: strip_slashes only).
    assert rmw.resolve("/robot1", "odom") == "/robot1/odom"
    assert rmw.resolve("/", "odom") == "/odom"
    assert rmw.resolve("/robot1", "/tf") == "/tf"
    key = rmw.topic_key(0, rmw.resolve("/robot1", "odom"), "nav_msgs/msg/Odometry", "RIHS01_x")
    assert key == "0/robot1/odom/nav_msgs::msg::dds_::Odometry_/RIHS01_x"


@pytest.mark.parametrize("key", [
    LISTENER_SUB, "chatter", "0/chatter/std_msgs::msg::dds_::String_",
    "x/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH,
    "²/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH,  # a digit, not a decimal
    "0/chatter/std_msgs/msg/String/" + STRING_HASH, "0/chatter/std_msgs::msg::dds_::_/RIHS01_",
])
def test_parse_topic_key_refuses_other_keys(key):
    assert rmw.parse_topic_key(key) is None


@pytest.mark.parametrize(("type_name", "golden"), [
    ("std_msgs/msg/String", STRING_HASH),  # DESIGN
    ("geometry_msgs/msg/TwistStamped",  # ROSZ_HASHES
     "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"),
    ("nav_msgs/msg/Odometry",  # ROSZ_HASHES
     "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"),
])
def test_type_hashes_of_rosbags_are_rmw_zenohs(type_name, golden):
    assert type_hash(type_name) == golden


# --- the attachment ----------------------------------------------------------------------

GID = bytes(range(16))
# DESIGN, "Publishers": 8 bytes sequence number, 8 bytes timestamp (int64, little-endian),
# 1 byte for the GID's length (16), the 16 bytes of the GID.
ATTACHMENT = bytes.fromhex(
    "0100000000000000" "15cd5b0700000000" "10" "000102030405060708090a0b0c0d0e0f")


def test_attachment_golden():
    assert rmw.encode_attachment(1, 123456789, GID) == ATTACHMENT
    assert rmw.decode_attachment(ATTACHMENT) == rmw.Attachment(1, 123456789, GID)


def test_attachment_is_zenoh_exts_serialization():
    # rmw_zenoh's AttachmentData serializes int64, int64, std::array<uint8_t, 16> with
    # zenoh-ext's Serializer (attachment_helpers.cpp); zenoh-python's z_serialize of a tuple
    # (Int64, Int64, bytes) is the same format.
    seq, stamp = 42, 1_752_000_000_123_456_789
    ours = rmw.encode_attachment(seq, stamp, GID)
    zenohs = zenoh.ext.z_serialize((zenoh.ext.Int64(seq), zenoh.ext.Int64(stamp), GID))
    assert ours == zenohs.to_bytes()
    assert zenoh.ext.z_deserialize(tuple[zenoh.ext.Int64, zenoh.ext.Int64, bytes],
                                   zenoh.ZBytes(ours)) == (seq, stamp, GID)


INT64 = st.integers(-(1 << 63), (1 << 63) - 1)


@given(INT64, INT64, st.binary(min_size=16, max_size=16))
def test_attachment_round_trip(seq, stamp, gid):
    data = rmw.encode_attachment(seq, stamp, gid)
    assert len(data) == rmw.ATTACHMENT_SIZE == 33
    assert rmw.decode_attachment(data) == rmw.Attachment(seq, stamp, gid)


@given(st.binary().filter(lambda b: len(b) != 33 or b[16] != 0x10))
def test_malformed_attachment_raises(data):
    with pytest.raises(ValueError):
        rmw.decode_attachment(data)


@pytest.mark.parametrize("data", [
    b"", ATTACHMENT[:-1], ATTACHMENT + b"\x00",
    ATTACHMENT[:16] + b"\x11" + ATTACHMENT[17:],  # another GID length
    ATTACHMENT[:16] + b"\x90\x00" + ATTACHMENT[17:],  # 16 as a two-byte varint
    # the labelled map of Jazzy 0.2.3 and older starts with the string "sequence_number"
    bytes([15]) + b"sequence_number" + struct.pack("<q", 1),
])
def test_attachment_of_other_forms_raises(data):
    with pytest.raises(ValueError):
        rmw.decode_attachment(data)


@pytest.mark.parametrize(("seq", "stamp", "gid"), [
    (1 << 63, 0, GID), (0, -(1 << 63) - 1, GID), (1, 0, GID[:15]), (1, 0, GID + b"\x00"),
])
def test_unencodable_attachment_raises(seq, stamp, gid):
    with pytest.raises(ValueError):
        rmw.encode_attachment(seq, stamp, gid)


# --- QoS ---------------------------------------------------------------------------------

@pytest.mark.parametrize(("qos", "keyexpr"), [
    (rmw.QOS_DEFAULT, "::,10:,:,:,,"),  # DESIGN: the listener's subscription
    (QoS(depth=7), "::,7:,:,:,,"),  # DESIGN: the talker's publisher (depth 7)
    # rmw_zenoh's own defaults (qos.cpp: reliable, volatile, keep last 42, infinite
    # durations, automatic liveliness) are all empty fields
    (QoS(depth=42), "::,:,:,:,,"),
    (rmw.QOS_SENSOR_DATA, "2::,5:,:,:,,"),
    # QOS_TEST KeyexprToQosRoundTrip: default with best effort, transient local, depth 42
    (QoS(reliability=rmw.Reliability.BEST_EFFORT, durability=rmw.Durability.TRANSIENT_LOCAL,
         depth=42), "2:1:,:,:,:,,"),
    (QoS(history=rmw.History.KEEP_ALL, deadline=rmw.Duration(1, 500),
         lifespan=rmw.Duration(9223372036, 0), liveliness=rmw.Liveliness.MANUAL_BY_TOPIC,
         liveliness_lease=rmw.Duration(2, 854775807)),
     "::2,10:1,500:,0:3,2,"),
])
def test_qos_keyexpr_golden(qos, keyexpr):
    assert rmw.qos_to_keyexpr(qos) == keyexpr
    assert rmw.keyexpr_to_qos(keyexpr) == qos


def test_keyexpr_to_qos_ignores_further_fields_as_rmw_zenoh():
    assert rmw.keyexpr_to_qos("::,10,9:,,9:,:,,,9:extra") == rmw.QOS_DEFAULT


@pytest.mark.parametrize("keyexpr", [
    "", "::,10:,:,", "::10:,:,:,,", "::,10:,:,:,", "9::,10:,:,:,,", ":7:,10:,:,:,,",
    "::7,10:,:,:,,", "::,-1:,:,:,,", "::,+1:,:,:,,", "::,ten:,:,:,,", "::, 1:,:,:,,",
    "::,18446744073709551616:,:,:,,", "::,10:,:,:6,,", "1:2:1,10",  # the 2024 format
])
def test_keyexpr_to_qos_refuses(keyexpr):
    with pytest.raises(ValueError):
        rmw.keyexpr_to_qos(keyexpr)


U64 = st.integers(0, (1 << 64) - 1)
DURATIONS = st.builds(rmw.Duration, U64, U64)
QOSES = st.builds(QoS, st.sampled_from(rmw.Reliability), st.sampled_from(rmw.Durability),
                  st.sampled_from(rmw.History), U64, DURATIONS, DURATIONS,
                  st.sampled_from(rmw.Liveliness), DURATIONS)


@given(QOSES)
def test_qos_round_trip(qos):
    assert rmw.keyexpr_to_qos(rmw.qos_to_keyexpr(qos)) == qos


# --- liveliness tokens -------------------------------------------------------------------

NAME = st.from_regex(r"[a-z][a-z0-9_]{0,11}", fullmatch=True)
FQ_NAME = st.lists(NAME, min_size=1, max_size=3).map(lambda parts: "/" + "/".join(parts))
NAMESPACE = st.one_of(st.just("/"), FQ_NAME)
ZID = st.from_regex(r"[0-9a-f]{1,32}", fullmatch=True)
TYPE = st.tuples(NAME, st.sampled_from(["msg", "srv"]), NAME).map("/".join)
ENDPOINT_KINDS = st.sampled_from([k for k in EntityKind if k is not EntityKind.NODE])


def test_graph_keyexpr():
    # liveliness_utils.cpp subscription_token
    assert rmw.graph_keyexpr(0) == "@ros2_lv/0/**"


@given(ENDPOINT_KINDS, ZID, NAMESPACE, NAME, FQ_NAME, TYPE, QOSES)
def test_keys_are_zenoh_key_expressions(kind, zid, namespace, node, topic, type_name, qos):
    graph = zenoh.KeyExpr(rmw.graph_keyexpr(7))
    for token in (rmw.node_token(7, zid, 0, namespace, node),
                  rmw.entity_token(kind, 7, zid, 0, 1, namespace, node, topic, type_name,
                                   STRING_HASH, qos)):
        assert graph.intersects(zenoh.KeyExpr(token))
    zenoh.KeyExpr(rmw.topic_key(7, topic, type_name, STRING_HASH))


def test_node_token_golden():
    assert rmw.node_token(2, LISTENER_ZID, 0, "/", "listener") == LISTENER_NODE
    assert rmw.node_token(2, LISTENER_ZID, 0, "", "listener", enclave="") == LISTENER_NODE
    # GRAPH_TEST, NodeRemovalTriggersPublisherRemovalCallback
    assert (rmw.node_token(0, "session99", 0, "/", "cascade_node")
            == "@ros2_lv/0/session99/0/0/NN/%/%/cascade_node")


def test_names_are_mangled_in_tokens():
    assert rmw.mangle("/robot1/odom") == "%robot1%odom"
    assert rmw.demangle("%robot1%odom") == "/robot1/odom"
    token = rmw.entity_token(EntityKind.PUBLISHER, 0, LISTENER_ZID, 3, 4, "/robot1", "body",
                             "/robot1/odom", "nav_msgs/msg/Odometry", type_hash(
                                 "nav_msgs/msg/Odometry"), rmw.QOS_DEFAULT, enclave="/fleet")
    assert token.split("/")[5:11] == ["MP", "%fleet", "%robot1", "body", "%robot1%odom",
                                      "nav_msgs::msg::dds_::Odometry_"]


@pytest.mark.parametrize(("token", "kind", "zid", "node", "topic", "type_name", "hash_",
                          "depth"), [
    (LISTENER_SUB, EntityKind.SUBSCRIPTION, LISTENER_ZID, "listener", "/chatter",
     "std_msgs/msg/String", STRING_HASH, 10),
    (TALKER_PUB, EntityKind.PUBLISHER, "8b20917502ee955ac4476e0266340d5c", "talker",
     "/chatter", "std_msgs/msg/String", STRING_HASH, 7),
    (ADD_TWO_INTS_SERVER, EntityKind.SERVICE, "f9980ee0495eaafb3e38f0d19e2eae12",
     "add_two_ints_server", "/add_two_ints", "example_interfaces/srv/AddTwoInts",
     ADD_TWO_INTS_HASH, 10),
    (ADD_TWO_INTS_CLIENT, EntityKind.CLIENT, "e1dc8d1b45ae8717fce78689cc655685",
     "add_two_ints_client", "/add_two_ints", "example_interfaces/srv/AddTwoInts",
     ADD_TWO_INTS_HASH, 10),
])
def test_entity_tokens_golden(token, kind, zid, node, topic, type_name, hash_, depth):
    assert rmw.entity_token(kind, 2, zid, 0, 10, "/", node, topic, type_name, hash_,
                            QoS(depth=depth)) == token
    assert rmw.parse_token(token) == rmw.Token(kind, 2, zid, "0", "10", "/", "/", node,
                                               topic, type_name, hash_, QoS(depth=depth))


def test_parse_node_token_golden():
    assert rmw.parse_token(LISTENER_NODE) == rmw.Token(EntityKind.NODE, 2, LISTENER_ZID, "0",
                                                       "0", "/", "/", "listener")


def test_parse_token_ignores_a_backends_chunk():
    # Rolling's buffer-aware endpoints append "/backends:<name>:<metadata>;…" (rmw_zenoh PR
    # 930; GRAPH_TEST's tokens end "/backends:cpu:").
    assert rmw.parse_token(LISTENER_SUB + "/backends:cpu:") == rmw.parse_token(LISTENER_SUB)


@pytest.mark.parametrize("key", [
    LISTENER_NODE.replace("@ros2_lv", "@ros2"),  # another admin space
    LISTENER_NODE.replace("/NN/", "/XX/"),  # an unknown kind
    LISTENER_NODE.replace("/2/", "/two/", 1),
    LISTENER_NODE.replace("/2/", "/²/", 1),
    LISTENER_NODE.rsplit("/", 1)[0],  # no node name
    LISTENER_NODE.replace("/0/0/", "/0//"),  # an empty chunk
    LISTENER_SUB.rsplit("/", 1)[0],  # no QoS
    LISTENER_SUB.replace("::,10:,:,:,,", "::,10:,:,:,"),  # a QoS rmw_zenoh cannot read
    "0/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH,  # a data key
])
def test_parse_token_refuses(key):
    assert rmw.parse_token(key) is None


@pytest.mark.parametrize("call", [
    lambda: rmw.entity_token(EntityKind.NODE, 0, "z", 0, 0, "/", "n", "/t",
                             "std_msgs/msg/String", STRING_HASH, rmw.QOS_DEFAULT),
    lambda: rmw.entity_token(EntityKind.PUBLISHER, 0, "z", 0, 1, "/", "n", "t",
                             "std_msgs/msg/String", STRING_HASH, rmw.QOS_DEFAULT),
    lambda: rmw.node_token(0, "z", 0, "robot1", "n"),
    lambda: rmw.node_token(0, "z", 0, "/", "n", enclave="fleet"),
    lambda: rmw.node_token(0, "a/b", 0, "/", "n"),
    lambda: rmw.node_token(0, "", 0, "/", "n"),
    lambda: rmw.node_token(0, "z", 0, "/", ""),
    lambda: rmw.node_token(0, "z", 0, "/", "a/b"),
])
def test_tokens_refuse_what_rmw_zenoh_could_not_parse(call):
    with pytest.raises(ValueError):
        call()


@given(st.integers(0, 232), ZID, st.integers(0, 1 << 32), NAMESPACE, NAME, NAMESPACE)
def test_node_token_round_trip(domain, zid, node_id, namespace, name, enclave):
    token = rmw.parse_token(rmw.node_token(domain, zid, node_id, namespace, name, enclave))
    assert token == rmw.Token(EntityKind.NODE, domain, zid, str(node_id), str(node_id),
                              enclave, namespace, name)


@given(ENDPOINT_KINDS, st.integers(0, 232), ZID, st.integers(0, 99), st.integers(0, 99),
       NAMESPACE, NAME, FQ_NAME, TYPE, QOSES)
def test_entity_token_round_trip(kind, domain, zid, node_id, entity_id, namespace, node,
                                 topic, type_name, qos):
    hash_ = type_hash("std_msgs/msg/String")
    key = rmw.entity_token(kind, domain, zid, node_id, entity_id, namespace, node, topic,
                           type_name, hash_, qos)
    assert rmw.parse_token(key) == rmw.Token(kind, domain, zid, str(node_id), str(entity_id),
                                             "/", namespace, node, topic, type_name, hash_,
                                             qos)


# --- GIDs --------------------------------------------------------------------------------

def _sanity_buffer(length: int) -> bytes:
    """XXH_SANITY's XSUM_fillTestBuffer."""
    out, generator = bytearray(), 2654435761
    for _ in range(length):
        out.append(generator >> 56)
        generator = (generator * 11400714785074694797) % (1 << 64)
    return bytes(out)


@pytest.mark.parametrize(("length", "low", "high"), [  # XXH_SANITY, seed 0
    (0, 0x6001C324468D497F, 0x99AA06D3014798D8),
    (1, 0xC44BDFF4074EECDB, 0xA6CD5E9392000F6A),
    (6, 0x3E7039BDDA43CFC6, 0x082AFE0B8162D12A),
    (12, 0x061A192713F69AD9, 0x6E3EFD8FC7802B18),
    (24, 0x1E7044D28B1B901D, 0x0CE966E4678D3761),
    (48, 0xF942219AED80F67B, 0xA002AC4E5478227E),
    (81, 0x5E8BAFB9F95FB803, 0x4952F58181AB0042),
    (222, 0xF1AEBD597CEC6B3A, 0x337E09641B948717),
    (403, 0xCDEB804D65C6DEA4, 0x1B6DE21E332DD73D),
    (512, 0x617E49599013CB6B, 0x18D2D110DCC9BCA1),
    (2048, 0xDD59E2C3A5F038E0, 0xF736557FD47073A5),
    (2240, 0x6E73A90539CF2948, 0xCCB134FBFA7CE49D),
    (2367, 0xCB37AEB9E5D361ED, 0xE89C0F6FF369B427),
])
def test_xxh3_128_golden(length, low, high):
    assert rmw._xxh3_128(_sanity_buffer(length)) == (low, high)


def test_gid_is_the_tokens_xxh3_128_low_half_first():
    # Values computed with python-xxhash 4.1.0 (xxHash 0.8.4), xxh3_128_intdigest(token)
    # .to_bytes(16, "little"): rmw_zenoh copies low64 then high64 (liveliness_utils.cpp).
    assert rmw.make_gid(LISTENER_SUB).hex() == "76148a538308fe55a6c5375462ca1de6"
    assert rmw.make_gid(LISTENER_NODE).hex() == "49877999dacb858702d11ac823785912"
    low, high = rmw._xxh3_128(LISTENER_SUB.encode())
    assert rmw.make_gid(LISTENER_SUB) == struct.pack("<QQ", low, high)


@given(st.lists(st.text(min_size=1, max_size=300), min_size=2, max_size=2, unique=True))
def test_gids_are_16_bytes_stable_and_distinct(tokens):
    first, second = (rmw.make_gid(t) for t in tokens)
    assert len(first) == rmw.GID_SIZE and first == rmw.make_gid(tokens[0])
    assert first != second
