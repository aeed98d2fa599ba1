"""Shared test configuration.

``--slow-sample N`` keeps N of the collected ``slow`` tests, chosen by a seed that changes each
day (override with ``TELEONUDGE_SLOW_SEED``), so CI runs a rotating sample of the long cases while
a full ``pytest -m slow`` runs them all.
"""

from __future__ import annotations

import ctypes.util
import datetime
import os
import random
import sys
from pathlib import Path

import pytest

# Offscreen rendering for the camera/video tests: pick a headless GL backend that exists before
# mujoco is first imported (MUJOCO_GL is read at import); an explicit setting wins.
if "MUJOCO_GL" not in os.environ:
    for backend, lib in (("egl", "EGL"), ("osmesa", "OSMesa")):
        if ctypes.util.find_library(lib):
            os.environ["MUJOCO_GL"] = backend
            break


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--slow-sample",
        type=int,
        default=None,
        help="run only this many of the selected slow tests (deterministic daily sample)",
    )


def _slow_seed() -> int:
    env = os.environ.get("TELEONUDGE_SLOW_SEED")
    if env is not None:
        return int(env)
    return datetime.date.today().toordinal()


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    n = config.getoption("--slow-sample")
    if n is None:
        return
    slow = [it for it in items if it.get_closest_marker("slow") is not None]
    if len(slow) <= n:
        return
    rng = random.Random(_slow_seed())
    keep = set(id(it) for it in rng.sample(slow, n))
    deselected = [it for it in slow if id(it) not in keep]
    config.hook.pytest_deselected(items=deselected)
    items[:] = [it for it in items if it.get_closest_marker("slow") is None or id(it) in keep]


def pytest_report_header(config: pytest.Config) -> str | None:
    if config.getoption("--slow-sample") is not None:
        return f"slow sample: {config.getoption('--slow-sample')} tests, seed {_slow_seed()}"
    return None


@pytest.fixture(scope="session")
def teleonudge_cmd() -> list[str]:
    """The installed ``teleonudge`` console script of this interpreter's environment (or the
    module entry point if the script is missing)."""
    script = Path(sys.executable).with_name("teleonudge")
    return [str(script)] if script.exists() else [sys.executable, "-m", "teleonudge.studies.cli"]


@pytest.fixture(scope="session")
def compiled_follower_world():
    """The follower's insertion model set with its compiled EKF functions, for the tests that
    hold the compiled follower to the numpy one: ``(params, phases, gains, model, obs,
    functions)``; skipped where numba or a C compiler is unavailable."""
    from teleonudge.follower.ekf import CompiledModelFunctions
    from teleonudge.follower.lqg import TaskPhases, derive_gains
    from teleonudge.models.observation import ObservationModel
    from teleonudge.models.params import TeleopParams
    from teleonudge.models.teleop import TeleopModel

    params = TeleopParams.from_config()
    phases = TaskPhases.from_config("insertion")
    gains = derive_gains(params, phases)
    model = TeleopModel(params)
    obs = ObservationModel(model)
    functions = CompiledModelFunctions.create(model, obs)
    if functions is None:
        pytest.skip("numba or a C compiler is unavailable: no compiled path to compare")
    return params, phases, gains, model, obs, functions


def _follower_pair_step(plain, fast, world, truth, obs, theta, phi, target, k):
    """One step of a compiled-vs-reference follower comparison on a ModelWorld: the ground-truth
    phase and its goal, theta with that goal (a new array), the world's observation, and both
    followers' act — the compiled one given the noise variance on odd steps (both entry points).
    Returns ``(theta, phase, goal, u_ref, u_fast)``."""
    phase = truth.update(world.robot_position, target, world.t)
    goal = truth.target_for(phase, target)
    theta = theta.copy()
    theta[4:] = goal
    world.set_theta(theta)
    y = world.observe()
    r = obs.noise_var(fast.belief.mean, theta, phi) if k % 2 else None
    u_ref = plain.act(y, theta, phi, phase, goal)
    u_fast = fast.act(y, theta, phi, phase, goal, noise_var=r)
    return theta, phase, goal, u_ref, u_fast


@pytest.fixture(scope="session")
def follower_pair_step():
    """:func:`_follower_pair_step`, shared by the follower's and the studies' compiled-step tests."""
    return _follower_pair_step
