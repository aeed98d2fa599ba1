"""The recommender log's fast JSON path and the sensor writers' per-schema caches (plant/logs.py).

The reference for the fast path is the located walk ``_located`` (the conversion as it was
before the fast path, which still produces the error messages) followed by ``json.dumps``
with the log's arguments: the fast conversion must return equal values and the reused
encoder the same text, for every kind of value the log accepts (non-finite floats, numpy
scalars and arrays, enums, sets, tuples, mappings, dataclasses, ``as_dict`` objects, non-str
keys) — and refuse what it refused with the same message.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import json
import math
import pickle
import types

import numpy as np
import pytest

from teleonudge.models.vocabulary import AssistParams, Cue, Nudge
from teleonudge.plant import logs as L
from teleonudge.plant.logs import ARM_SCHEMA, HAPTIC_SCHEMA, HEAD_SCHEMA, SCHEMAS, LogConfig, LogError, SensorSchema


def _reference_text(record):
    return json.dumps(L._located(record, "record"), sort_keys=True, separators=(",", ":"), allow_nan=False,
                      ensure_ascii=True)


class _Level(enum.IntEnum):
    LOW = 1
    HIGH = 2


class _Colour(enum.Enum):
    RED = "red"
    POINT = (1.5, float("nan"))


@dataclasses.dataclass(frozen=True)
class _Shown:
    a: float
    hidden: tuple = dataclasses.field(default=(1, 2), repr=False)
    b: object = None


class _WithAsDict:
    def as_dict(self):
        return {"x": np.float32(0.25), "y": (1, math.inf)}


@dataclasses.dataclass
class _DataclassWithAsDict:
    z: int = 3

    def as_dict(self):
        return {"from": "as_dict"}


_Pair = collections.namedtuple("_Pair", "left right")


class _FloatSub(float):
    pass


def _values():
    rng = np.random.default_rng(3)
    return [
        0.1, -0.0, 1e300, 5e-324, math.nan, math.inf, -math.inf, 0, -7, 2**70, True, False, None, "", "ascii",
        "é ünïcode \u2603 \"quoted\" \\ \n\t", [], (), {}, [1.0, math.nan, "s", None, [math.inf, (2, 3)]],
        (0.5, -math.inf), {"k": {"deep": [{"deeper": math.nan}]}}, {1: "int key", 2.5: "float key", True: "bool key",
                                                                     None: "none key", Cue.distance: "enum key"},
        types.MappingProxyType({"p": 1.0, "q": math.nan}), collections.OrderedDict(b=2, a=1),
        np.float64(0.3), np.float64(math.nan), np.float32(0.1), np.int64(-3), np.uint8(200), np.bool_(True),
        np.bool_(False), _FloatSub(2.5), _FloatSub(math.inf), np.array([]), np.array([0.1, math.nan, -math.inf]),
        rng.normal(size=100), np.where(rng.random(100) < 0.1, math.nan, rng.normal(size=100)),
        rng.normal(size=(3, 4)), np.array([[math.nan, 1.0], [2.0, math.inf]]), np.arange(5), np.array([True, False]),
        np.array(["a", "b"]), np.array([1.5, "x", None], dtype=object), rng.normal(size=3).astype(np.float32),
        Cue.distance, _Level.HIGH, _Colour.RED, _Colour.POINT, {Cue.distance, Cue.clutch}, frozenset({3, 1, 2}),
        frozenset(), {"b", "a", "c"}, _Pair(1.0, math.nan), [_Pair("l", "r")], AssistParams.base(),
        _Shown(1.0), _Shown(math.nan, b=[_Shown(2.0)]), _WithAsDict(), _DataclassWithAsDict(),
        Nudge(assist=AssistParams.base(), cues=frozenset({Cue.distance}), diagnostics={"why": [0.5, math.nan]}),
    ]


@pytest.mark.parametrize("value", _values(), ids=lambda v: type(v).__name__)
def test_fast_conversion_and_encoder_match_the_reference(value):
    record = {"field": value, "other": [value, {"nested": value}]}
    assert L._plain(record) == L._located(record, "record")  # NaN-free: non-finite floats are None
    assert L._encode(L.to_jsonable(record)) == _reference_text(record)
    # twice: the second pass of a dataclass type takes the per-type field cache
    assert L._encode(L.to_jsonable(record)) == _reference_text(record)


def test_a_whole_record_is_the_reference_text(tmp_path):
    path = tmp_path / "r.jsonl"
    w = L.RecommenderLogWriter(path)
    fields = {"human_force": [-15.216643768828321, -14.406916574511337, -3.3969722202909045], "max_force": 15.0,
              "belief_std": 0.000613176853907426, "phase": "approach", "part": None, "noticed": ["distance"],
              "perceived_assist": [0.0, 1.25, math.nan, np.float64(0.5)]}
    w.operator_input(0.25, **fields)
    w.cues(0.5, [Cue.clutch, Cue.distance], noticed=[])
    w.decision(0.75, Nudge(assist=AssistParams.base(), cues=frozenset({Cue.distance})), reward=np.float32(0.5))
    w.note(1, "task_event", event="grasp", part="shaft_large")  # an int time is written as the float 1.0
    w.close()
    expected = [
        {**fields, "kind": "operator_input", "t": 0.25},
        {"cues": frozenset({Cue.clutch, Cue.distance}), "noticed": [], "kind": "cue", "t": 0.5},
        {"nudge": Nudge(assist=AssistParams.base(), cues=frozenset({Cue.distance})), "reward": np.float32(0.5),
         "kind": "decision", "t": 0.75},
        {"text": "task_event", "event": "grasp", "part": "shaft_large", "kind": "note", "t": 1.0},
    ]
    assert path.read_text() == "".join(_reference_text(r) + "\n" for r in expected)


class _Opaque:
    pass


@pytest.mark.parametrize("record, where", [
    ({"a": _Opaque()}, "record.a"),
    ({"a": {"b": [1.0, {"c": _Opaque()}]}}, "record.a.b.c"),  # exact lists do not add an index
    ({"a": _Pair(1.0, _Opaque())}, r"record.a\[1\]"),  # a tuple subclass does
    ({"a": np.array([_Opaque()], dtype=object)}, "array"),
    ({"a": _Shown(1.0, b=_Opaque())}, "record.a.b"),
    ({"a": {1, 2, object()}}, "record.a"),
])
def test_refusals_name_where_as_before(record, where):
    with pytest.raises(LogError, match=f"^{where}: cannot write a "):
        L.to_jsonable(record, "record")


def test_record_refusals(tmp_path):
    w = L.RecommenderLogWriter(tmp_path / "r.jsonl")
    with pytest.raises(LogError, match=r"field name\(s\) \['kind'\] are reserved"):
        w.record("note", 0.0, kind="x")
    with pytest.raises(LogError, match="kind 'nope' is not one of"):
        w.record("nope", 0.0)
    with pytest.raises(LogError, match="must be finite, got nan"):
        w.note(math.nan, "x")
    with pytest.raises(LogError, match="must be a real number"):
        w.note("soon", "x")
    with pytest.raises(LogError, match="decision.nudge: cannot write a _Opaque"):
        w.decision(0.0, _Opaque())
    w.note(np.float64(0.5), "numpy time")
    with pytest.raises(LogError, match="earlier than the previous row"):
        w.note(0.25, "x")
    w.close()
    assert [r["t"] for r in L.read_recommender_log(tmp_path / "r.jsonl")] == [0.5]


# --- the sensor writers' per-schema caches ------------------------------------------------------------------


def _fresh_layout(schema: SensorSchema, digits: int):
    """What the writer built at every creation before the cache (the reference)."""
    columns = tuple(c for g in schema.groups for c in g.columns)
    ints = {c for g in schema.groups if g.integer for c in g.columns}
    fmt = ";".join(["%r", *("%d" if c in ints else f"%.{digits}g" for c in columns)]) + "\n"
    return ";".join(("t", *columns)) + "\n", columns, [i for i, c in enumerate(columns) if c in ints], fmt


@pytest.mark.parametrize("digits", [6, 12, 17])
def test_writer_layout_is_the_fresh_one_and_shared(tmp_path, digits):
    config = LogConfig(float_digits=digits)
    for schema in SCHEMAS.values():
        header, columns, int_idx, fmt = _fresh_layout(schema, digits)
        a = L.SensorLogWriter(tmp_path / f"{schema.device}{digits}a.csv", schema, config)
        b = L.SensorLogWriter(tmp_path / f"{schema.device}{digits}b.csv", schema, config)
        assert a._columns == columns and a._int_idx == int_idx and a._format == fmt
        assert a._int_idx_arr.tolist() == int_idx and a._is_int.tolist() == [i in int_idx for i in range(len(columns))]
        assert a._format is b._format and a._int_idx_arr is b._int_idx_arr  # built once
        a.close()
        b.close()
        assert (tmp_path / f"{schema.device}{digits}a.csv").read_text() == header


def test_cached_schema_properties_leave_equality_hash_and_pickling_alone(tmp_path):
    twin = SensorSchema(HEAD_SCHEMA.device, HEAD_SCHEMA.groups)
    before = hash(twin)
    assert twin.integer_columns == {"global_state", "local_state", "reference_held"}
    twin._writer_layout(12)
    assert twin == HEAD_SCHEMA and hash(twin) == before and twin != ARM_SCHEMA
    back = pickle.loads(pickle.dumps(twin))
    assert back == twin and back.columns == twin.columns and back.width == HEAD_SCHEMA.width
    with pytest.raises(dataclasses.FrozenInstanceError):
        twin.device = "other"
    assert HAPTIC_SCHEMA.columns is HAPTIC_SCHEMA.columns  # computed once


def test_default_config_is_read_once(tmp_path, monkeypatch):
    assert L._default_config() == LogConfig.from_config()
    calls = []
    monkeypatch.setattr(LogConfig, "from_config", classmethod(lambda cls, source=None: calls.append(source)))
    logs = L.TrialLogs(tmp_path / "trial")
    logs.close()
    assert calls == [] and logs.config is L._default_config() and logs.arm.config is logs.config
