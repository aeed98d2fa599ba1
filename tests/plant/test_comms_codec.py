"""Codec, schemas, authentication and configuration of the communication layer (plant/comms.py).

Every rejection reason is provoked by one hand-built datagram and checked by name; valid frames of
every schema round-trip exactly (MsgPack float64 is lossless, so equality is exact).
"""

from __future__ import annotations

import math
import os
import stat
from pathlib import Path

import msgpack
import numpy as np
import pytest

from teleonudge.models.config import ConfigError, ParameterError
from teleonudge.plant import comms
from teleonudge.plant.comms import (
    DeviceState,
    DeviceType,
    Frame,
    KeyFileError,
    Message,
    PeerSpec,
    Reason,
    ReceiverPolicy,
    ReceiverState,
    Rejection,
    SchemaError,
    decode,
    encode,
    parse,
)
from teleonudge.plant.state_machines import Command, LocalState

KEY = bytes(range(32))
HAPTIC = PeerSpec("haptic", DeviceType.haptic, "127.0.0.1", 47102)
CENTRAL = PeerSpec("central", DeviceType.central, "127.0.0.1", 47100)
AVATAR = PeerSpec("avatar", DeviceType.avatar, "127.0.0.1", 47103)
OPERATOR = PeerSpec("operator", DeviceType.operator, "127.0.0.1", 47101)
SRC = {p.name: (p.host, p.port) for p in (HAPTIC, CENTRAL, AVATAR, OPERATOR)}
WALL = 1_800_000_000.0  # a wall-clock time [s since the epoch] used as "now" throughout


def policy(**kw) -> ReceiverPolicy:
    peers = {p.name: p for p in (HAPTIC, CENTRAL, AVATAR, OPERATOR)}
    return ReceiverPolicy(peers=peers, schemas=comms.DEFAULT_SCHEMAS, **kw)


def haptic_message(t: float = 1.0, **over) -> Message:
    payload = dict(
        handle_position=np.array([0.1, -0.2, 0.3]),
        handle_orientation=(1.0, 0.0, 0.0, 0.0),
        handle_twist=[0.0] * 6,
        rendered_wrench=np.zeros(6),
        gripper_command=0.25,
        clutch=False,
    )
    payload.update(over)
    return Message("haptic_state", DeviceType.haptic, DeviceState.engaged, t, payload)


def frame(seq: int = 1, session: int = 7, msg: Message | None = None, sender: str = "haptic") -> Frame:
    return Frame(sender, session, seq, WALL, msg if msg is not None else haptic_message())


def signed(envelope: list, key: bytes | None = KEY) -> bytes:
    return comms.sign_body(msgpack.packb(envelope, use_bin_type=True), key)


def envelope(**over) -> list:
    base = dict(
        msg_type="haptic_state", version=1, sender="haptic", session=7, seq=1, sent_at=WALL,
        device_type="haptic", device_state="engaged", timestamp=1.0,
        payload=dict(comms.validate_message(haptic_message()).payload),
    )
    base.update(over)
    return [base[name] for name, _ in comms.ENVELOPE_FIELDS]


# ------------------------------------------------------------------------------------------
# round trips
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("msg_type", comms.DEFAULT_SCHEMAS.msg_types)
def test_every_schema_round_trips_exactly(msg_type):
    rng = np.random.default_rng(abs(hash(msg_type)) % 2**32)
    pol = policy()
    schema = comms.DEFAULT_SCHEMAS.latest(msg_type)
    for i in range(50):
        for sender_type in sorted(schema.senders, key=lambda d: d.value):
            if sender_type.value not in pol.peers:
                continue  # arm/head are not peers in this policy
            msg = comms.random_message(msg_type, rng, timestamp=float(i), device_type=sender_type)
            f = Frame(sender_type.value, 3, 1 + i, WALL, msg)
            data = encode(f, KEY, max_packet_bytes=1400)
            got = parse(data, KEY, pol, wall=WALL, source=SRC[sender_type.value])
            assert isinstance(got, Frame), got
            assert got == Frame(f.sender, 3, 1 + i, WALL, comms.validate_message(msg))


def test_decoded_vectors_are_tuples_of_float_and_enums_plain():
    data = encode(frame(), KEY)
    got = parse(data, KEY, policy(), wall=WALL)
    assert isinstance(got, Frame)
    p = got.message.payload
    assert p["handle_position"] == (0.1, -0.2, 0.3)
    assert all(type(x) is float for x in p["handle_position"])
    assert got.message.device_state is LocalState.engaged
    assert got.message.device_type is DeviceType.haptic


def test_wire_layout_is_header_body_tag():
    data = encode(frame(), KEY)
    magic, ver, flags, n = comms._HEADER.unpack_from(data)
    assert (magic, ver, flags) == (b"TN", 1, comms.FLAG_MAC)
    assert len(data) == comms.HEADER_SIZE + n + comms.TAG_SIZE
    import hmac

    assert data[-32:] == hmac.digest(KEY, data[:-32], "sha256")
    body = msgpack.unpackb(data[comms.HEADER_SIZE : comms.HEADER_SIZE + n])
    assert [name for name, _ in comms.ENVELOPE_FIELDS] == [
        "msg_type", "version", "sender", "session", "seq", "sent_at", "device_type", "device_state",
        "timestamp", "payload",
    ]
    assert body[0] == "haptic_state" and body[2] == "haptic" and body[4] == 1


def test_largest_default_message_fits_the_default_datagram_limit():
    rng = np.random.default_rng(0)
    for msg_type in comms.DEFAULT_SCHEMAS.msg_types:
        schema = comms.DEFAULT_SCHEMAS.latest(msg_type)
        payload = comms.random_payload(schema, rng)
        for f in schema.fields:  # fill every set to its maximum
            if f.kind is comms.FieldKind.choice_set:
                payload[f.name] = f.choices[: f.length]
        msg = Message(msg_type, sorted(schema.senders, key=lambda d: d.value)[0], "engaged", 1.0, payload)
        data = encode(Frame("x", comms.MAX_COUNTER, comms.MAX_COUNTER, WALL, msg), KEY, max_packet_bytes=1400)
        assert len(data) <= 1400


# ------------------------------------------------------------------------------------------
# outgoing validation
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("handle_position", [0.0, 0.0], "handle_position: expected 3 values"),
        ("handle_position", [0.0, float("nan"), 0.0], r"handle_position\[1\]: must be finite"),
        ("handle_position", [0.0, 0.0, 5.0], r"handle_position\[2\] = 5.0 is outside"),
        ("handle_orientation", (1.0, 1.0, 0.0, 0.0), "handle_orientation: norm"),
        ("gripper_command", 1.5, "gripper_command = 1.5 is outside"),
        ("gripper_command", True, "gripper_command: expected a real number"),
        ("clutch", 1, "clutch: expected bool"),
        ("handle_twist", "fast", "handle_twist: expected a list"),
        ("handle_twist", np.zeros((2, 3)), r"handle_twist: expected shape \(6,\)"),
    ],
)
def test_publishing_an_invalid_message_names_the_field(field, value, match):
    with pytest.raises(SchemaError, match=match):
        comms.validate_message(haptic_message(**{field: value}))
    with pytest.raises(SchemaError, match=match):
        encode(frame(msg=haptic_message(**{field: value})), KEY)


def test_outgoing_structure_errors():
    good = dict(haptic_message().payload)
    with pytest.raises(SchemaError, match=r"missing \['clutch'\]"):
        comms.validate_message(Message("haptic_state", "haptic", "engaged", 1.0, {k: v for k, v in good.items() if k != "clutch"}))
    with pytest.raises(SchemaError, match="unexpected"):
        comms.validate_message(Message("haptic_state", "haptic", "engaged", 1.0, {**good, "turbo": 1.0}))
    with pytest.raises(SchemaError, match="no schema for msg_type 'teleport'"):
        comms.validate_message(Message("teleport", "haptic", "engaged", 1.0, good))
    with pytest.raises(SchemaError, match="version 2"):
        comms.validate_message(Message("haptic_state", "haptic", "engaged", 1.0, good, version=2))
    with pytest.raises(SchemaError, match="device type 'avatar' may not send it"):
        comms.validate_message(Message("haptic_state", "avatar", "engaged", 1.0, good))
    with pytest.raises(ParameterError, match="device_state"):
        Message("haptic_state", "haptic", "dancing", 1.0, good)
    with pytest.raises(ParameterError, match="timestamp"):
        Message("haptic_state", "haptic", "engaged", float("inf"), good)
    with pytest.raises(ParameterError, match="frame.seq"):
        encode(frame(seq=0), KEY)
    with pytest.raises(ParameterError, match="frame.sender"):
        encode(Frame("Bad Name", 1, 1, WALL, haptic_message()), KEY)
    with pytest.raises(SchemaError, match="max_packet_bytes"):
        encode(frame(), KEY, max_packet_bytes=100)


def test_operator_commands_are_the_supervisor_commands_plus_console_actions():
    spec = comms.DEFAULT_SCHEMAS.latest("operator_command").field("command")
    assert set(spec.choices) == {"none", "clutch", "nudge"} | {c.value for c in Command}
    assert set(comms.DEFAULT_SCHEMAS.latest("device_status").field("connected").choices) == {d.value for d in DeviceType}


def test_assist_schema_uses_the_safe_ranges():
    from teleonudge.models.vocabulary import ASSIST_FIELDS, AssistRanges

    schema = comms.DEFAULT_SCHEMAS.latest("assist_params")
    ranges = AssistRanges.default()
    for name in ASSIST_FIELDS:
        assert (schema.field(name).lo, schema.field(name).hi) == getattr(ranges, name)


def test_schema_definitions_are_validated():
    with pytest.raises(ParameterError, match="finite bounds"):
        comms.FieldSpec("x", comms.FieldKind.real)
    with pytest.raises(ParameterError, match="needs length"):
        comms.FieldSpec("v", comms.FieldKind.vector, lo=-1, hi=1)
    with pytest.raises(ParameterError, match="duplicate field"):
        comms.Schema("dup", 1, frozenset({DeviceType.haptic}), (comms._bool("a"), comms._bool("a")))
    reg = comms.DEFAULT_SCHEMAS
    with pytest.raises(ParameterError, match="registered twice"):
        reg.with_schema(reg.latest("cues"))
    v2 = comms.Schema("cues", 2, frozenset({DeviceType.central}), (comms._bool("flag"),))
    reg2 = reg.with_schema(v2)
    assert reg2.latest("cues").version == 2 and reg2.get("cues", 1) is not None


# ------------------------------------------------------------------------------------------
# every rejection reason, provoked on purpose
# ------------------------------------------------------------------------------------------


def reason_of(data: bytes, pol: ReceiverPolicy | None = None, source=SRC["haptic"], key=KEY, wall=WALL) -> Reason:
    got = parse(data, key, pol or policy(), wall=wall, source=source)
    assert isinstance(got, Rejection), got
    return got.reason


def test_each_reason_on_a_hand_built_datagram():
    good = encode(frame(), KEY)
    assert isinstance(parse(good, KEY, policy(), wall=WALL, source=SRC["haptic"]), Frame)
    assert reason_of(good + b"\x00" * 1400) is Reason.oversized
    assert reason_of(good[:5]) is Reason.truncated
    assert reason_of(good[:-1]) is Reason.truncated
    assert reason_of(b"XX" + good[2:]) is Reason.malformed
    assert reason_of(good[:2] + b"\x02" + good[3:]) is Reason.malformed  # wire version
    assert reason_of(good[:3] + b"\x03" + good[4:]) is Reason.malformed  # unknown flag bit
    assert reason_of(good + b"\x00") is Reason.malformed  # trailing bytes
    assert reason_of(encode(frame(), None)) is Reason.unauthenticated
    assert reason_of(encode(frame(), bytes(32))) is Reason.bad_mac
    flipped = bytearray(good)
    flipped[20] ^= 0x10
    assert reason_of(bytes(flipped)) is Reason.bad_mac
    assert reason_of(comms.sign_body(b"\xc1", KEY)) is Reason.malformed  # reserved MsgPack byte
    assert reason_of(comms.sign_body(b"\x93\x01", KEY)) is Reason.malformed  # incomplete MsgPack
    assert reason_of(comms.sign_body(b"\xa2\xff\xfe", KEY)) is Reason.malformed  # invalid UTF-8
    assert reason_of(comms.sign_body(b"\x91" * 3000, KEY), policy(max_packet_bytes=65507)) is Reason.malformed  # too deep
    assert reason_of(signed({"a": 1})) is Reason.wrong_type
    assert reason_of(signed(envelope()[:9])) is Reason.schema_violation
    assert reason_of(signed(envelope(seq="1"))) is Reason.wrong_type
    assert reason_of(signed(envelope(seq=True))) is Reason.wrong_type
    assert reason_of(signed(envelope(sent_at=1)))  is Reason.wrong_type  # int is not float
    assert reason_of(signed(envelope(payload=[1]))) is Reason.wrong_type
    assert reason_of(signed(envelope(msg_type="teleport"))) is Reason.schema_violation
    assert reason_of(signed(envelope(version=2))) is Reason.schema_violation
    assert reason_of(signed(envelope(seq=0))) is Reason.schema_violation
    assert reason_of(signed(envelope(session=-5))) is Reason.schema_violation
    assert reason_of(signed(envelope(timestamp=math.nan))) is Reason.schema_violation
    assert reason_of(signed(envelope(device_state="dancing"))) is Reason.schema_violation
    assert reason_of(signed(envelope(sender="mallory"))) is Reason.unknown_peer
    assert reason_of(signed(envelope(device_type="avatar"))) is Reason.unknown_peer
    assert reason_of(good, source=("127.0.0.1", 47103)) is Reason.unknown_peer
    assert reason_of(good, source=("127.0.0.2", 47102)) is Reason.unknown_peer
    assert reason_of(good, wall=WALL + 2.5) is Reason.clock_skew
    assert reason_of(good, wall=WALL - 2.5) is Reason.clock_skew
    # a central-only message type from the haptic device
    cues = dict(active=["distance"], nudge_id=1)
    assert reason_of(signed(envelope(msg_type="cues", payload=cues))) is Reason.schema_violation
    p = dict(envelope()[9])
    for field, bad, reason in [
        ("gripper_command", 1, Reason.wrong_type),
        ("gripper_command", math.inf, Reason.schema_violation),
        ("gripper_command", -0.1, Reason.schema_violation),
        ("clutch", 0, Reason.wrong_type),
        ("handle_position", [0.0, 0.0], Reason.schema_violation),
        ("handle_position", [0.0, 0.0, 0], Reason.wrong_type),
        ("handle_position", (0.0, 0.0, "x"), Reason.wrong_type),
        ("handle_orientation", [0.9, 0.0, 0.0, 0.0], Reason.schema_violation),
        ("handle_twist", {"v": 1.0}, Reason.wrong_type),
    ]:
        assert reason_of(signed(envelope(payload={**p, field: bad}))) is reason, field
    assert reason_of(signed(envelope(payload={**p, b"clutch": False}))) is Reason.schema_violation


def test_policy_knobs_turn_their_checks_off():
    good = encode(frame(), KEY)
    assert isinstance(parse(good, KEY, policy(check_source_address=False), wall=WALL, source=("10.0.0.9", 1)), Frame)
    assert isinstance(parse(good, KEY, policy(max_clock_skew_s=0.0), wall=WALL + 1e6), Frame)
    unauth = encode(frame(), None)
    assert isinstance(parse(unauth, None, policy(auth_required=False), wall=WALL), Frame)
    # with auth off, a tag is tolerated (and not checked)
    assert isinstance(parse(good, None, policy(auth_required=False), wall=WALL), Frame)


def test_authentication_is_on_by_default():
    assert ReceiverPolicy(peers={}, schemas=comms.DEFAULT_SCHEMAS).auth_required is True
    assert comms.AuthSettings().enabled is True
    assert comms.EndpointConfig("x", "haptic", ()).policy().auth_required is True
    assert comms.load_endpoint_config("avatar").auth.enabled is True


def test_decode_counts_each_outcome_once():
    st = ReceiverState(policy())
    good = encode(frame(seq=1), KEY)
    assert isinstance(decode(good, KEY, st, 0.0, wall=WALL, source=SRC["haptic"]), comms.Received)
    decode(good, KEY, st, 0.001, wall=WALL, source=SRC["haptic"])
    decode(b"", KEY, st, 0.002, wall=WALL)
    decode(encode(frame(seq=2), None), KEY, st, 0.003, wall=WALL)
    c = st.counters()
    assert c["accepted"] == 1 and c["replay"] == 1 and c["truncated"] == 1 and c["unauthenticated"] == 1
    assert c["rejected"] == 3


# ------------------------------------------------------------------------------------------
# key files and configuration
# ------------------------------------------------------------------------------------------


def test_key_file_lifecycle(tmp_path: Path):
    path = comms.write_key_file(tmp_path / "sub" / "comms.key")
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    key = comms.load_key(path)
    assert len(key) == 32
    with pytest.raises(KeyFileError, match="exists"):
        comms.write_key_file(path)
    comms.write_key_file(path, 64, overwrite=True)
    assert len(comms.load_key(path)) == 64


def test_key_file_refusals(tmp_path: Path):
    with pytest.raises(KeyFileError, match="does not exist.*keygen.*auth.enabled = false"):
        comms.load_key(tmp_path / "missing.key")
    p = comms.write_key_file(tmp_path / "k")
    os.chmod(p, 0o644)
    with pytest.raises(KeyFileError, match="mode 0644.*chmod 600"):
        comms.load_key(p)
    os.chmod(p, 0o640)
    with pytest.raises(KeyFileError, match="chmod 600"):
        comms.load_key(p)
    short = tmp_path / "short"
    short.write_text("00" * 16)
    os.chmod(short, 0o600)
    with pytest.raises(KeyFileError, match="16-byte key; at least 32"):
        comms.load_key(short)
    bad = tmp_path / "bad"
    bad.write_text("zz" * 32)
    os.chmod(bad, 0o600)
    with pytest.raises(KeyFileError, match="hex"):
        comms.load_key(bad)
    with pytest.raises(KeyFileError, match="not a regular file"):
        comms.load_key(tmp_path)


def test_endpoint_refuses_to_start_without_a_usable_key(tmp_path: Path):
    cfg = comms.EndpointConfig(
        "haptic", "haptic", (CENTRAL,), auth=comms.AuthSettings(key_file=str(tmp_path / "none.key"))
    )
    with pytest.raises(KeyFileError, match="does not exist"):
        comms.Endpoint(cfg, start=False)
    with pytest.raises(KeyFileError, match="at least 32 bytes"):
        comms.Endpoint(cfg, key=b"short", start=False)


def test_packaged_topology_loads_and_is_symmetric():
    f = comms.load_comms_file()
    assert set(f.endpoints) == {"central", "operator", "haptic", "avatar"}
    for name, e in f.endpoints.items():
        assert e.host == "127.0.0.1"  # loopback by default
        for p in e.peers:
            assert name in f.endpoints[p].peers
    hap = comms.load_endpoint_config("haptic")
    assert {p.name for p in hap.peers} == {"central", "avatar"}
    assert hap.link.send_rate_hz == 800.0
    assert comms.load_endpoint_config("central").link.send_rate_hz == 100.0
    with pytest.raises(ConfigError, match="no endpoint named 'toaster'"):
        comms.load_endpoint_config("toaster")


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "comms.toml"
    p.write_text(text)
    return p


def test_topology_errors_name_the_problem(tmp_path: Path):
    two = """
[endpoints.a]
device_type = "haptic"
port = 47000
peers = ["b"]
[endpoints.b]
device_type = "avatar"
port = {port_b}
peers = [{peers_b}]
"""
    with pytest.raises(ConfigError, match="does not list 'a'"):
        comms.load_comms_file(_write(tmp_path, two.format(port_b=47001, peers_b="")))
    with pytest.raises(ConfigError, match="both use 127.0.0.1:47000"):
        comms.load_comms_file(_write(tmp_path, two.format(port_b=47000, peers_b='"a"')))
    with pytest.raises(ParameterError, match="port = 80"):
        comms.load_comms_file(_write(tmp_path, two.format(port_b=80, peers_b='"a"')))
    with pytest.raises(ConfigError, match="unknown key"):
        comms.load_comms_file(_write(tmp_path, two.format(port_b=47001, peers_b='"a"') + "colour = 1\n"))
    with pytest.raises(ParameterError, match="send_rate_hz"):
        comms.load_comms_file(_write(tmp_path, "[link]\nsend_rate_hz = 5000.0\n" + two.format(port_b=47001, peers_b='"a"')))
    with pytest.raises(ConfigError, match="device_type"):
        comms.load_comms_file(_write(tmp_path, two.format(port_b=47001, peers_b='"a"').replace('"avatar"', '"toaster"')))
    ok = comms.load_comms_file(_write(tmp_path, two.format(port_b=47001, peers_b='"a"')))
    assert ok.auth.enabled is True and ok.link.watchdog_s == 0.1


def test_fault_config_validation():
    with pytest.raises(ParameterError, match="faults.loss"):
        comms.FaultConfig(loss=1.0)
    with pytest.raises(ParameterError, match="faults.jitter_s"):
        comms.FaultConfig(jitter_s=-1.0)
    with pytest.raises(ParameterError, match="Generator"):
        comms.FaultInjector(comms.FaultConfig(), rng=np.random.RandomState(0))  # type: ignore[arg-type]


def test_command_line_keygen_and_schemas(tmp_path: Path, capsys):
    path = tmp_path / "k.key"
    assert comms._main(["keygen", str(path)]) == 0
    assert len(comms.load_key(path)) == 32
    with pytest.raises(KeyFileError, match="exists"):
        comms._main(["keygen", str(path)])
    assert comms._main(["keygen", str(path), "--bytes", "48", "--force"]) == 0
    assert len(comms.load_key(path)) == 48
    assert comms._main(["schemas"]) == 0
    out = capsys.readouterr().out
    for msg_type in comms.DEFAULT_SCHEMAS.msg_types:
        assert f"{msg_type} v1" in out


def test_endpoint_config_errors_name_the_field():
    with pytest.raises(ParameterError, match="device_type 'toaster'"):
        comms.EndpointConfig("x", "toaster", ())
    with pytest.raises(ParameterError, match="must be distinct and exclude itself"):
        comms.EndpointConfig("haptic", "haptic", (HAPTIC,))
    with pytest.raises(ParameterError, match="port"):
        comms.PeerSpec("a", "haptic", "127.0.0.1", 0)
    with pytest.raises(ConfigError, match="does not resolve"):
        comms.ReceiverPolicy(peers={"a": comms.PeerSpec("a", "haptic", "no.such.host.invalid", 5000)}, schemas=comms.DEFAULT_SCHEMAS)
