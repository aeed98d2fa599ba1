"""The teleoperation model's fingerprint, kept on the frozen record once computed
(models/params.py) and memoised by value in studies/cache.py.

The reference is the fingerprint's definition: SHA-256 of the canonical JSON of
``dataclasses.asdict`` (recomputed here independently of the cache).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import pickle

from teleonudge.models.params import ContactPlane, EnvironmentParams, TeleopParams
from teleonudge.studies import cache


def _reference(params: TeleopParams) -> str:
    def default(obj):
        if isinstance(obj, float) and not math.isfinite(obj):
            return repr(obj)
        raise TypeError(type(obj))

    text = json.dumps(dataclasses.asdict(params), sort_keys=True, default=default)
    return hashlib.sha256(text.encode()).hexdigest()


def test_cached_fingerprint_is_the_definition_and_follows_every_new_value():
    a = TeleopParams()
    assert a.fingerprint() == _reference(a) and a.fingerprint() is a.fingerprint()  # computed once
    b = dataclasses.replace(a, robot=dataclasses.replace(a.robot, stiffness=900.0))  # a new record: no stale cache
    assert b.fingerprint() == _reference(b) != a.fingerprint()
    c = dataclasses.replace(a, environment=EnvironmentParams(planes=(ContactPlane(offset=0.1),)),
                            discretization="rk4")
    assert c.fingerprint() == _reference(c)
    g = dataclasses.replace(a, guidance=dataclasses.replace(a.guidance, saturation_distance=math.inf))
    assert g.fingerprint() == _reference(g)  # a non-finite parameter is written as its repr


def test_cache_leaves_equality_hashing_copies_and_pickles_alone():
    a, fresh = TeleopParams(), TeleopParams()
    h = hash(a)
    a.fingerprint()
    assert "_fingerprint" in a.__dict__ and "_fingerprint" not in fresh.__dict__
    assert a == fresh and hash(a) == h == hash(fresh)  # the cache is not a field
    assert "_fingerprint" not in dataclasses.asdict(a) and "_fingerprint" not in repr(a)
    for twin in (pickle.loads(pickle.dumps(a)), copy.copy(a), copy.deepcopy(a)):
        assert twin == a and twin.fingerprint() == _reference(a)


def test_studies_cache_memoises_by_value_and_by_instance():
    a = TeleopParams(dt=0.005, delay=0.02)
    assert cache.fingerprint(a) == _reference(a)
    b = TeleopParams(dt=0.005, delay=0.02)  # equal, built anew: found by value, not recomputed
    assert cache.fingerprint(b) == _reference(a) and "_fingerprint" not in b.__dict__
    assert cache.fingerprint(a) is a.fingerprint()  # then by the instance's own
