"""Compiled helpers of the lockstep runtime's Python tasks (:mod:`teleonudge.plant.runtime`).

Kept apart from runtime.py on purpose: every source file that defines kernels keys the on-disk
cache of all kernels (:func:`teleonudge.models.jit.keyed_on_sources`), and runtime.py changes
often. The arithmetic here is the runtime's Python arithmetic, operation for operation (no
fused multiply-adds, no reassociation: numba compiles without fast-math), so the results are
bit for bit the same (tests/plant/test_lockstep_runtime.py compares them).
"""

from __future__ import annotations

import numpy as np

from ._jit import njit
from .device import D_P, D_V

__all__ = ["N_OBSERVATION", "observation_vectors"]

#: length of :func:`observation_vectors`' result
N_OBSERVATION = 21


@njit
def observation_vectors(handle, mapping, fb_delayed, site_xpos, site_xmat, tool_offset):  # pragma: no cover - compiled
    """A new (21,) array of the operator observation's vectors: handle position [m], velocity
    [m/s], mapping origin [m] (3 each, device frame, from the device state ``handle`` and the
    mapping ``mapping[0:3]``), the seen tool point (3, {W}: the delayed TCP ``fb_delayed[0:7]``
    (position, quaternion w, x, y, z) plus ``tool_offset`` [m] along its z axis), the true tool
    point (3, {W}: the TCP site ``site_xpos`` / ``site_xmat`` (9,) likewise) and the delayed
    contact wrench ``fb_delayed[7:13]`` (6, N and N m)."""
    out = np.empty(N_OBSERVATION)
    for i in range(3):
        out[i] = handle[D_P + i]
        out[3 + i] = handle[D_V + i]
        out[6 + i] = mapping[i]
    w, x, y, z = fb_delayed[3], fb_delayed[4], fb_delayed[5], fb_delayed[6]
    o = tool_offset  # third column of R(q): (2(xz + wy), 2(yz - wx), 1 - 2(x^2 + y^2))
    out[9] = fb_delayed[0] + o * 2.0 * (x * z + w * y)
    out[10] = fb_delayed[1] + o * 2.0 * (y * z - w * x)
    out[11] = fb_delayed[2] + o * (1.0 - 2.0 * (x * x + y * y))
    out[12] = site_xpos[0] + o * site_xmat[2]
    out[13] = site_xpos[1] + o * site_xmat[5]
    out[14] = site_xpos[2] + o * site_xmat[8]
    for i in range(6):
        out[15 + i] = fb_delayed[7 + i]
    return out
