"""The command line works from outside the repository (installed entry point)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest


def run(args, cwd):
    exe = shutil.which("teleonudge")
    cmd = [exe, *args] if exe else [sys.executable, "-m", "teleonudge.studies.cli", *args]
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=300)


def test_help_lists_subcommands(tmp_path):
    out = run(["--help"], tmp_path)
    assert out.returncode == 0, out.stderr
    assert "version" in out.stdout and "model" in out.stdout


def test_version(tmp_path):
    out = run(["version"], tmp_path)
    assert out.returncode == 0 and out.stdout.startswith("teleonudge ")


def test_model_describe_json(tmp_path):
    out = run(["model", "describe", "--json", "--max-delay-steps", "6"], tmp_path)
    assert out.returncode == 0, out.stderr
    facts = json.loads(out.stdout)
    assert facts["state_size"] == 24 and facts["delay_steps"] == 2
    assert facts["stable_at_configured_delay"] is True
    assert len(facts["eigenvalues"]) == 24
    assert facts["spectral_radius"] == pytest.approx(max(abs(complex(*e)) for e in facts["eigenvalues"]))


def test_bad_config_is_a_clear_error(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[teleop]\ndelay = 0.015\n")
    out = run(["model", "describe", "--config", str(cfg)], tmp_path)
    assert out.returncode == 2
    assert "not a whole number of steps" in out.stderr
