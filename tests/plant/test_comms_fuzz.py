"""Fuzzing the receiver core (plant/comms.py: decode) with hostile datagrams.

A receiver that allow-lists all four endpoints first accepts a stream of valid frames; then it
gets N hostile datagrams from :func:`teleonudge.plant.comms.hostile_packets` (bit flips,
truncation, oversize, garbage, unsigned / wrong-key, replays, old sessions, late frames,
re-signed schema violations and type swaps, unknown / spoofed senders, skewed clocks). Pass:
no exception, nothing accepted, the latest accepted messages untouched, and each datagram
rejected for (one of) the reason(s) its construction implies — every reason counted.
N = 10 000 in the default suite, 100 000 behind ``slow``. Hypothesis adds unstructured input:
arbitrary bytes, arbitrary signed bodies, arbitrary signed MsgPack objects, and arbitrary field
values in otherwise valid frames (anything accepted must satisfy the schema, checked
independently with numpy).
"""

from __future__ import annotations

import collections
import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from teleonudge.plant import comms
from teleonudge.plant.comms import DeviceType, Frame, PeerSpec, Reason, ReceiverPolicy, ReceiverState, Received, Rejection, decode

KEY = bytes(range(100, 132))
WALL = 1_800_000_000.0
PEERS = {
    "central": PeerSpec("central", DeviceType.central, "127.0.0.1", 47100),
    "operator": PeerSpec("operator", DeviceType.operator, "127.0.0.1", 47101),
    "haptic": PeerSpec("haptic", DeviceType.haptic, "127.0.0.1", 47102),
    "avatar": PeerSpec("avatar", DeviceType.avatar, "127.0.0.1", 47103),
}
TYPES = {
    "central": ("central_state", "assist_params", "cues"),
    "operator": ("operator_command", "operator_input", "device_status"),
    "haptic": ("haptic_state", "device_status"),
    "avatar": ("avatar_state", "device_status"),
}


def make_policy() -> ReceiverPolicy:
    return ReceiverPolicy(peers=PEERS, schemas=comms.DEFAULT_SCHEMAS)


def primed(seed: int, per_sender: int = 40):
    """A receiver that has accepted ``per_sender`` frames of every type from every peer, with
    even sequence numbers only (so unseen in-window numbers exist for the late family)."""
    rng = np.random.default_rng(seed)
    pol = make_policy()
    state = ReceiverState(pol)
    accepted = []
    for name, types in TYPES.items():
        session = 1_000 + int(rng.integers(1_000_000))
        for k in range(per_sender):
            msg = comms.random_message(types[k % len(types)], rng, timestamp=float(k), device_type=PEERS[name].device_type)
            f = Frame(name, session, 2 * (k + 1), WALL - 0.5 + k * 1e-3, msg)
            data = comms.encode(f, KEY)
            got = decode(data, KEY, state, now=0.0, wall=WALL, source=pol.address_of(name))
            assert isinstance(got, Received), got
            accepted.append((f, data))
    return pol, state, accepted


def run_fuzz(n: int, seed: int):
    pol, state, accepted = primed(seed)
    latest_before = {(p, t): state.latest(p, t) for p, ts in TYPES.items() for t in ts}
    accepted_before = state.accepted
    counts_before = dict(state.rejections)
    rng = np.random.default_rng(seed + 1)
    by_reason: collections.Counter[str] = collections.Counter()
    by_family: collections.Counter[str] = collections.Counter()
    wrong = []
    for i, hp in enumerate(comms.hostile_packets(accepted, KEY, pol, rng, n, wall=WALL)):
        got = decode(hp.data, KEY, state, now=1.0 + i * 1e-6, wall=WALL, source=hp.source)
        if not isinstance(got, Rejection):
            wrong.append((hp.family, "ACCEPTED", got))
            continue
        by_reason[got.reason.value] += 1
        by_family[hp.family] += 1
        if got.reason not in hp.expected:
            wrong.append((hp.family, got.reason.value, sorted(r.value for r in hp.expected), got.detail))
    assert wrong[:5] == []
    assert state.accepted == accepted_before  # zero accepted
    assert {(p, t): state.latest(p, t) for p, ts in TYPES.items() for t in ts} == latest_before
    counted = {r.value: state.rejections[r] - counts_before[r] for r in Reason}
    assert counted == {r.value: by_reason.get(r.value, 0) for r in Reason}
    assert sum(counted.values()) == n
    return counted, by_family


def test_fuzz_10k_hostile_packets_zero_accepted_each_counted(capsys):
    counted, families = run_fuzz(10_000, seed=1)
    # every rejection reason is exercised
    assert all(c > 0 for c in counted.values()), counted
    assert len(families) == 18
    with capsys.disabled():
        print("\nfuzz 10k by reason:", dict(sorted(counted.items())))


@pytest.mark.slow
def test_fuzz_100k_hostile_packets_zero_accepted_each_counted(capsys):
    counted, families = run_fuzz(100_000, seed=2)
    assert all(c > 0 for c in counted.values()), counted
    with capsys.disabled():
        print("\nfuzz 100k by reason:", dict(sorted(counted.items())))
        print("fuzz 100k by family:", dict(sorted(families.items())))


def test_hostile_packets_refuses_an_unauthenticated_policy():
    pol = ReceiverPolicy(peers=PEERS, schemas=comms.DEFAULT_SCHEMAS, auth_required=False)
    _, _, accepted = primed(0, per_sender=2)
    with pytest.raises(comms.ParameterError, match="requires authentication"):
        next(comms.hostile_packets(accepted, KEY, pol, np.random.default_rng(0), 1, wall=WALL))


# ------------------------------------------------------------------------------------------
# hypothesis: unstructured input
# ------------------------------------------------------------------------------------------

SETTINGS = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])

msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20)
    | st.binary(max_size=20),
    lambda children: st.lists(children, max_size=12) | st.dictionaries(st.text(max_size=12), children, max_size=8),
    max_leaves=16,
)
# generating recursive objects dominates the run time; fewer examples for those tests
RECURSIVE_SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def receiver():
    pol, state, _ = primed(7, per_sender=4)
    return pol, state


def _never_accepted(data: bytes, pol, state, source=("127.0.0.1", 47102)) -> Rejection:
    before = state.accepted
    got = decode(data, KEY, state, now=2.0, wall=WALL, source=source)
    assert isinstance(got, Rejection)
    assert state.accepted == before
    return got


@SETTINGS
@given(data=st.binary(max_size=1500))
def test_arbitrary_bytes_are_rejected(receiver, data):
    _never_accepted(data, *receiver)


@SETTINGS
@given(prefix=st.sampled_from([b"", b"TN", b"TN\x01", b"TN\x01\x01", b"TN\x01\x00"]), data=st.binary(max_size=1400))
def test_arbitrary_bytes_behind_a_plausible_header_are_rejected(receiver, prefix, data):
    r = _never_accepted(prefix + data, *receiver)
    assert r.reason in {Reason.malformed, Reason.truncated, Reason.oversized, Reason.unauthenticated, Reason.bad_mac}


@SETTINGS
@given(body=st.binary(max_size=1300))
def test_arbitrary_signed_bodies_are_rejected(receiver, body):
    r = _never_accepted(comms.sign_body(body, KEY), *receiver)
    assert r.reason in {Reason.malformed, Reason.wrong_type, Reason.schema_violation}


@RECURSIVE_SETTINGS
@given(obj=msgpack_values)
def test_arbitrary_signed_msgpack_objects_are_rejected(receiver, obj):
    body = msgpack.packb(obj, use_bin_type=True)
    if len(body) > 1300:
        return
    r = _never_accepted(comms.sign_body(body, KEY), *receiver)
    assert r.reason in {Reason.wrong_type, Reason.schema_violation}


HAPTIC_FIELDS = [f.name for f in comms.DEFAULT_SCHEMAS.latest("haptic_state").fields]


def _independently_valid_haptic(payload) -> bool:
    """The haptic_state v1 schema written out again with numpy, for the accepted case."""
    def vec(name, n, bound, unit=False):
        v = payload[name]
        if type(v) is not tuple or len(v) != n or not all(type(x) is float for x in v):
            return False
        a = np.array(v)
        ok = bool(np.all(np.isfinite(a)) and np.all(np.abs(a) <= bound))
        return ok and (not unit or abs(np.linalg.norm(a) - 1.0) <= 1e-6)

    g = payload["gripper_command"]
    return (
        set(payload) == set(HAPTIC_FIELDS)
        and vec("handle_position", 3, 2.0)
        and vec("handle_orientation", 4, 1.0, unit=True)
        and vec("handle_twist", 6, 20.0)
        and vec("rendered_wrench", 6, 200.0)
        and type(g) is float and math.isfinite(g) and 0.0 <= g <= 1.0
        and type(payload["clutch"]) is bool
    )


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(
    field=st.sampled_from(HAPTIC_FIELDS),
    value=msgpack_values | st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=0, max_size=8),
    seq_offset=st.integers(min_value=1, max_value=10_000),
)
def test_arbitrary_field_values_accepted_only_if_valid(receiver, field, value, seq_offset):
    pol, state = receiver
    rng = np.random.default_rng(seq_offset)
    msg = comms.validate_message(comms.random_message("haptic_state", rng, timestamp=1.0, device_type=DeviceType.haptic))
    current = state.peer_status("haptic", 2.0)
    payload = dict(msg.payload)
    payload[field] = value
    env = [
        "haptic_state", 1, "haptic", current.session, current.highest_seq + seq_offset, WALL,
        "haptic", "engaged", 1.0, payload,
    ]
    body = msgpack.packb(env, use_bin_type=True)
    got = decode(comms.sign_body(body, KEY), KEY, state, now=2.0, wall=WALL, source=pol.address_of("haptic"))
    if isinstance(got, Received):
        assert _independently_valid_haptic(got.payload)
    else:
        assert got.reason in {Reason.wrong_type, Reason.schema_violation}
        # and the reference agrees it was invalid (values equal to a valid one are the exception:
        # a list that happens to be a valid vector is accepted above, never rejected here)
        wire = msgpack.unpackb(body)[9]
        as_tuples = {k: tuple(v) if type(v) is list else v for k, v in wire.items()}
        assert not _independently_valid_haptic(as_tuples)
