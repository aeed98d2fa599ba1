"""The command line works from outside the repository (installed entry point)."""

from __future__ import annotations

import json
import subprocess

import pytest


@pytest.fixture
def run(teleonudge_cmd):
    def _run(args, cwd):
        return subprocess.run([*teleonudge_cmd, *args], cwd=cwd, capture_output=True, text=True, timeout=300)

    return _run


def test_help_lists_subcommands(tmp_path, run):
    out = run(["--help"], tmp_path)
    assert out.returncode == 0, out.stderr
    assert "version" in out.stdout and "model" in out.stdout


def test_version(tmp_path, run):
    out = run(["version"], tmp_path)
    assert out.returncode == 0 and out.stdout.startswith("teleonudge ")


def test_model_describe_json(tmp_path, run):
    out = run(["model", "describe", "--json", "--max-delay-steps", "6"], tmp_path)
    assert out.returncode == 0, out.stderr
    facts = json.loads(out.stdout)
    assert facts["state_size"] == 24 and facts["delay_steps"] == 2
    assert facts["stable_at_configured_delay"] is True
    assert len(facts["eigenvalues"]) == 24
    assert facts["spectral_radius"] == pytest.approx(max(abs(complex(*e)) for e in facts["eigenvalues"]))


def test_bad_config_is_a_clear_error(tmp_path, run):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[teleop]\ndelay = 0.015\n")
    out = run(["model", "describe", "--config", str(cfg)], tmp_path)
    assert out.returncode == 2
    assert "not a whole number of steps" in out.stderr
