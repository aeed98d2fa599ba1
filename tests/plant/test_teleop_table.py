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
    (0, np.zeros(16)[::2], r"argument 0 \(qpos\) must be a C-contiguous float64 array of rank 1, got a strided"),
    (11, np.zeros(7), r"argument 11 \(qadr\) must be a C-contiguous int64 array of rank 1, got a C-contiguous float64"),
    (4, np.zeros(18), r"argument 4 \(site_xpos\) must be a C-contiguous float64 array of rank 2, got .* rank 1"),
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


def test_table_rows_are_the_recording_loops_array_arguments():
    """Against the kernel it feeds: _teleop_run_rec's parameters after (step1, step2, mp, dp, n)
    are the table's 61 arrays plus the scalars site and tool_offset at the positions
    _pack_fused_args takes them from (16 and 59)."""
    import inspect

    params = list(inspect.signature(T._teleop_run_rec.py_func).parameters)[5:]
    assert params.index("site") == 16 and params.index("tool_offset") == 59
    arrays = [p for p in params if p not in ("site", "tool_offset")]
    assert len(arrays) == len(T._TABLE)
    # where the table's name is the loop's own parameter name, the two agree position by position
    same = [(a, n) for a, n in zip(arrays, T._TABLE_NAMES) if "." not in n and not n.startswith("_") and not n.startswith("head_")]
    assert all(a == n for a, n in same), [(a, n) for a, n in same if a != n]


def test_table_is_rebuilt_after_rebinding(core):
    core.advance(1)
    first = core._fused_args
    assert first is not None
    core.attach_recorder(None)  # the recorder's arrays change: the table must follow
    assert core._fused_args is None
    core.advance(1)
    assert core._fused_args is not first
    # any covered attribute bound anew (not only through attach_*): the loop must read the new array
    old_op = core.op
    core.op = np.zeros(6)
    assert core._fused_args is None
    core.advance(1)
    assert core._fused_args[1][T._TABLE_NAMES.index("op"), 0] == core.op.ctypes.data != old_op.ctypes.data
    core.head_out = core.head_out.copy()  # a head array (attach_head binds these)
    assert core._fused_args is None
    core.advance(1)
    assert core._fused_args[1][T._TABLE_NAMES.index("head_out"), 0] == core.head_out.ctypes.data


def test_kernel_reads_each_row_as_the_kind_the_table_checks():
    """The table kernel's accessors (_f1/_f2/_f3/_i1(tab, k)) are written by hand: row k must be
    read with the dtype and rank _TABLE_KINDS[k] checks, each row once, in order — a mismatch
    would read the wrong memory."""
    import inspect
    import re

    src = inspect.getsource(T._teleop_run_table.py_func)
    reads = [(int(k), kind) for kind, k in re.findall(r"_(f1|f2|f3|i1)\(tab, (\d+)\)", src)]
    assert [k for k, _ in reads] == list(range(len(T._TABLE_KINDS)))
    assert [kind for _, kind in reads] == list(T._TABLE_KINDS)
