"""The package's on-disk kernel cache follows edits of *called* kernels in other files.

numba stamps a cached kernel with its own source file only; a kernel that calls (or inlines) a
kernel of another file would keep running the old callee after that file is edited.
``models.jit.keyed_on_sources`` extends the stamp with a digest of every kernel source of the
directory. Checked end to end: two processes, an edit of the callee's file in between.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from teleonudge.models import jit as _jit

pytestmark = pytest.mark.skipif(not _jit.COMPILED, reason="numba not available: nothing is cached")

CALLER = textwrap.dedent(
    """
    import os, sys
    from teleonudge.models.jit import keyed_on_sources
    import numba
    from callee import gain

    @numba.njit(cache=True)
    def scaled(x):
        return gain(x)

    if os.environ.get("KEYED") == "1":
        keyed_on_sources(scaled, (os.path.dirname(os.path.abspath(__file__)),))
    print(scaled(1.0), len(scaled.stats.cache_hits))
    """
)
CALLEE = "import numba\n\n@numba.njit(cache=True)\ndef gain(x):\n    return {factor} * x\n"


def _run(tmp: Path, keyed: bool) -> tuple[float, int]:
    env = {**os.environ, "KEYED": "1" if keyed else "0", "NUMBA_CACHE_DIR": str(tmp / "cache")}
    out = subprocess.run([sys.executable, str(tmp / "caller.py")], env=env, cwd=tmp, capture_output=True, text=True, check=True)
    value, hits = out.stdout.split()
    return float(value), int(hits)


@pytest.mark.parametrize("keyed", [False, True], ids=["numba-stamp", "keyed-on-sources"])
def test_edit_of_a_called_kernel_recompiles_the_caller(tmp_path: Path, keyed: bool) -> None:
    (tmp_path / "caller.py").write_text(CALLER)
    (tmp_path / "callee.py").write_text(CALLEE.format(factor=2.0))
    assert _run(tmp_path, keyed) == (2.0, 0)  # compiled, stored
    assert _run(tmp_path, keyed) == (2.0, 1)  # loaded from the cache
    (tmp_path / "callee.py").write_text(CALLEE.format(factor=3.0))
    value, hits = _run(tmp_path, keyed)
    if keyed:
        assert (value, hits) == (3.0, 0)  # stale entry refused, recompiled with the new callee
    else:
        # numba's own stamp (the caller's file) missed the edit: the documented hazard this
        # module guards against; if a numba version fixes it, this case says so
        assert (value, hits) == (2.0, 1)


def test_digest_covers_kernel_sources_only(tmp_path: Path) -> None:
    (tmp_path / "a.py").write_text("from numba import njit\n")
    (tmp_path / "notes.py").write_text("x = 1\n")
    d0 = _jit.kernel_sources_digest((str(tmp_path),))
    _jit.kernel_sources_digest.cache_clear()
    (tmp_path / "notes.py").write_text("x = 2\n")
    assert _jit.kernel_sources_digest((str(tmp_path),)) == d0
    _jit.kernel_sources_digest.cache_clear()
    (tmp_path / "a.py").write_text("from numba import njit  # edited\n")
    assert _jit.kernel_sources_digest((str(tmp_path),)) != d0
    _jit.kernel_sources_digest.cache_clear()


def test_default_digest_covers_every_room_and_pairwise_sum_is_numpys() -> None:
    """The default key spans the rooms whose kernels call each other's (plant -> models, ...);
    pairwise_sum equals numpy's add.reduce bit for bit (the sums kernels must repeat)."""
    import numpy as np

    dirs = _jit.room_directories()
    assert {os.path.basename(d) for d in dirs} >= {"models", "follower", "leader", "bandit", "plant"}
    rng = np.random.default_rng(3)
    for n in (0, 1, 7, 8, 9, 15, 16, 63, 127, 128):
        a = rng.normal(size=n) * 10.0 ** rng.integers(-8, 8, size=n)
        assert 0.0 + _jit.pairwise_sum(a, 0, n) == np.add.reduce(a)
    assert np.isnan(_jit.pairwise_sum(np.ones(200), 0, 200))  # numpy recurses there: refused
