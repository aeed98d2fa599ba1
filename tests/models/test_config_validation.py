"""Bad input gets a specific error naming the field and what is allowed."""

from __future__ import annotations

import dataclasses
import math
import textwrap

import pytest

from teleonudge.models.config import ConfigError, ParameterError, load_toml
from teleonudge.models.params import ContactHole, ContactPlane, EnvironmentParams, HandleParams, TeleopParams
from teleonudge.models.vocabulary import AssistParams, AssistRanges, CueCatalogue, Nudge, TaskSnapshot


def write(tmp_path, text: str):
    path = tmp_path / "cfg.toml"
    path.write_text(textwrap.dedent(text))
    return path


def test_negative_mass_names_the_field_and_range():
    with pytest.raises(ParameterError, match=r"handle\.mass = -0\.5 is outside its allowed range \(0, inf\]"):
        HandleParams(mass=-0.5)


def test_delay_must_be_whole_steps():
    with pytest.raises(ParameterError, match=r"delay = 0\.015 s is not a whole number of steps of dt = 0\.01 s"):
        TeleopParams(delay=0.015, dt=0.01)
    assert TeleopParams(delay=0.03, dt=0.01).delay_steps == 3  # 0.03/0.01 = 2.9999999999999996


def test_workspace_scale_outside_safe_range():
    hi = AssistRanges.default().workspace_scale[1]
    with pytest.raises(ParameterError, match=rf"workspace_scale = 9\.0 is outside its allowed range \[0\.5, {hi:g}\]"):
        AssistParams(workspace_scale=9.0)


@pytest.mark.parametrize("field", ["guidance_scale", "workspace_scale", "haptic_resistance_scale", "insertion_helper_gain"])
def test_nan_assist_parameter(field):
    with pytest.raises(ParameterError, match=f"{field} must be finite"):
        AssistParams(**{field: math.nan})


def test_nan_model_parameter():
    with pytest.raises(ParameterError, match=r"robot\.stiffness must be finite"):
        TeleopParams.from_dict({"robot": {"stiffness": math.nan}})


def test_unknown_config_key_lists_allowed_keys(tmp_path):
    path = write(tmp_path, """
        [teleop]
        dof = 3
        [teleop.handle]
        mas = 0.5
    """)
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['mas'\] for HandleParams; allowed keys: \[.*'mass'"):
        TeleopParams.from_config(path)


def test_unknown_top_level_table(tmp_path):
    path = write(tmp_path, """
        [teleop]
        dof = 3
        [telop]
        dof = 1
    """)
    with pytest.raises(ConfigError, match=r"unknown top-level table\(s\) \['telop'\]"):
        TeleopParams.from_config(path)


def test_wrong_type_and_dof_choice(tmp_path):
    with pytest.raises(ConfigError, match=r"teleop\]\.dt: expected a number, got 'fast'"):
        TeleopParams.from_config(write(tmp_path, '[teleop]\ndt = "fast"\n'))
    with pytest.raises(ParameterError, match=r"dof = 2 is not one of the allowed values \(1, 3, 6\)"):
        TeleopParams(dof=2)


def test_config_value_error_carries_file_and_section(tmp_path):
    path = write(tmp_path, "[teleop.robot]\nstiffness = -5.0\n")
    with pytest.raises(ParameterError, match=r"cfg\.toml \[teleop\]\.robot: robot\.stiffness = -5\.0"):
        TeleopParams.from_config(path)


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="config file not found: '/nonexistent/x.toml'"):
        load_toml("/nonexistent/x.toml")
    with pytest.raises(ConfigError, match="no packaged config named 'nonexistent'"):
        load_toml("nonexistent")
    with pytest.raises(ConfigError, match="is not valid TOML"):
        load_toml(write(tmp_path, "[teleop\n"))


def test_environment_validation():
    with pytest.raises(ParameterError, match=r"hole\.clearance = 0\.0 is outside its allowed range \(0, inf\]"):
        ContactHole(clearance=0.0)
    with pytest.raises(ParameterError, match="environment.holes needs dof = 3 or 6"):
        TeleopParams(dof=1, environment=EnvironmentParams(holes=(ContactHole(),)))
    with pytest.raises(ParameterError, match=r"planes\[0\]\.normal .* must be \+-x for dof = 1"):
        TeleopParams(dof=1, environment=EnvironmentParams(planes=(ContactPlane(normal=(0, 0, 1)),)))
    with pytest.raises(ParameterError, match="discretization = 'zoh' needs a linear model"):
        TeleopParams(discretization="zoh")


def test_dof1_mapping_must_keep_the_axis():
    with pytest.raises(ParameterError, match=r"onto \+-x of the robot for dof = 1 \(R\[0,0\] = 6.1.*e-17, allowed: \+-1\)"):
        TeleopParams(dof=1, handle_to_robot_rpy_deg=(0.0, 0.0, 90.0))


def test_safe_ranges_validation(tmp_path):
    with pytest.raises(ParameterError, match=r"safe_ranges\.guidance_scale = \(2\.0, 1\.0\) must have lo <= hi"):
        AssistRanges(guidance_scale=(2.0, 1.0))
    path = write(tmp_path, "[safe_ranges]\nworkspace_scale = [0.0, 2.0]\n")
    with pytest.raises(ParameterError, match="workspace_scale lower bound 0.0 must be > 0"):
        AssistRanges.from_config(path)


def test_clamping_is_explicit_and_reported():
    params, changed = AssistParams.clamped({"guidance_scale": math.nan, "workspace_scale": 99.0, "haptic_resistance_scale": 0.5})
    r = AssistRanges.default()
    assert params.guidance_scale == r.guidance_scale[0]
    assert params.workspace_scale == r.workspace_scale[1]
    assert params.haptic_resistance_scale == 0.5
    assert changed == ("guidance_scale", "workspace_scale")
    with pytest.raises(ParameterError, match=r"unknown assist parameter\(s\) \['gain'\]"):
        AssistParams.clamped({"gain": 1.0})


def test_cue_catalogue_and_vocabulary_validation(tmp_path):
    cat = CueCatalogue.default()
    assert cat["admissible_warning"].total_cost == pytest.approx(0.9)
    with pytest.raises(ConfigError, match=r"unknown cue 'blink'"):
        CueCatalogue.from_config(write(tmp_path, "[blink]\ncost = { visual = 0.1 }\n"))
    with pytest.raises(ParameterError, match="nudge.duration = -1.0"):
        Nudge(duration=-1.0)
    with pytest.raises(ParameterError, match=r"TaskSnapshot\.intent must sum to 1"):
        TaskSnapshot(t=0.0, task="insertion", phase="approach", ee_position=[0, 0, 0], intent={"a": 0.3, "b": 0.3})
    with pytest.raises(ParameterError, match=r"TaskSnapshot\.ee_position must have shape \(3,\)"):
        TaskSnapshot(t=0.0, task="insertion", phase="approach", ee_position=[0, 0])
    snap = TaskSnapshot(t=0.0, task="insertion", phase="approach", ee_position=[0, math.nan, 0])
    assert snap.has_nonfinite()


def test_fingerprint_and_differences():
    a = TeleopParams()
    b = dataclasses.replace(a, robot=dataclasses.replace(a.robot, stiffness=900.0))
    assert a.fingerprint() == TeleopParams().fingerprint()
    assert a.fingerprint() != b.fingerprint()
    assert a.differences(b) == ["robot.stiffness: 1000.0 != 900.0"]
