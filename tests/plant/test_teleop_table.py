"""The fused loop's argument table (plant/teleop.py ``_pack_fused_args``): it refuses arrays it
would misread, and it is rebuilt whenever TeleopCore rebinds an array it holds."""

from __future__ import annotations

import numpy as np
import pytest

from teleonudge.plant import teleop as T
from teleonudge.plant.runtime import LockstepRuntime, TrialSpec

pytestmark = pytest.mark.skipif(not T.fused_available(), reason="fused loop needs numba and libmujoco")


@pytest.fixture(scope="module")
def core(tmp_path_factory):
    rt = LockstepRuntime(TrialSpec(operator="scripted", duration=0.05, seed=0, out=tmp_path_factory.mktemp("table")))
    rt.run()
    return rt.core


def _args(core):
    rec = core.recorder or core._recorder_or_idle()
    return (*core._args(), *core._rec_args(rec), rec.acc, *core._head_args())


def test_table_rows_are_the_arrays_addresses_and_shapes(core):
    args, tab, site, tool_offset = T._pack_fused_args(_args(core))
    arrays = [a for a in args if isinstance(a, np.ndarray)]
    assert tab.shape == (len(T._TABLE_KINDS), 4) == (len(arrays), 4)
    for row, a in zip(tab, arrays):
        assert row[0] == a.ctypes.data
        assert tuple(row[1:1 + a.ndim]) == a.shape
    assert site == core._views.site and tool_offset == core.head_tool_offset


@pytest.mark.parametrize("k, bad, what", [
    (0, np.zeros((4, 8))[:, ::2], "argument 0 is not a C-contiguous float64 array of rank 1"),  # strided view
    (11, np.zeros(7), "argument 11 is not a C-contiguous int64 array of rank 1"),  # float where int64 is read
    (4, np.zeros(18), "argument 4 is not a C-contiguous float64 array of rank 2"),  # wrong rank
])
def test_arrays_the_kernel_would_misread_are_refused(core, k, bad, what):
    args = list(_args(core))
    pos = k if k < 16 else k + 1  # the scalar `site` sits at 16 in the argument tuple
    args[pos] = bad
    with pytest.raises(RuntimeError, match=what):
        T._pack_fused_args(tuple(args))


def test_scalars_in_the_wrong_place_are_refused(core):
    args = list(_args(core))
    args[16] = np.zeros(1)
    with pytest.raises(RuntimeError, match="site .* are not the int / float scalars expected"):
        T._pack_fused_args(tuple(args))


def test_table_is_rebuilt_after_rebinding(core):
    core.advance(1)
    first = core._fused_args
    assert first is not None
    core.attach_recorder(None)  # the recorder's arrays change: the table must follow
    assert core._fused_args is None
    core.advance(1)
    assert core._fused_args is not first
