"""The main job, `teleonudge study --quick` (the README's first command): it finishes, writes its
report with the effect sizes and intervals, and its figures are non-trivial PNGs. (Its wall
time is measured in the report of the studies room, not asserted here: no timing assertions.)"""

from __future__ import annotations

import json
import os
import subprocess

import pytest


@pytest.mark.slow
def test_quick_study_writes_report_and_figures(tmp_path, teleonudge_cmd):
    out = tmp_path / "quick"
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    proc = subprocess.run([*teleonudge_cmd, "study", "--quick", "--out", str(out), "--no-progress"], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = (out / "analysis" / "report.md").read_text()
    assert "## Gearbox" in report and "## Insertion" in report and "95% CI" in report
    assert "Recommenders compared" in report and "Where nudging did not help" in report
    assert "model workload proxy (model quantity, not NASA-TLX)" in report
    study = json.loads((out / "study.json").read_text())
    assert set(study["config"]["arms"]) == {"bandit", "stackelberg_discrete"}
    results = list((out / "results").rglob("*.json"))
    assert len(results) == 87  # 3 participants x (training + 6 gearbox + 12 insertion), recommender modes per arm
    modes = {json.loads(p.read_text())["mode"] for p in results}
    assert modes == {"manual", "base", "enhanced_base", "pure_info", "pure_dynamics", "full"}
    assert (out / "plant" / "analysis" / "report.md").is_file()  # the plant-level sample
    import matplotlib.image as mpimg

    pngs = sorted((out / "analysis" / "figures").glob("*.png"))
    assert len(pngs) >= 20
    for p in pngs:
        img = mpimg.imread(p)
        assert img.shape[0] > 100 and float(img[..., :3].std()) > 0.02, p.name
        assert p.with_suffix(".pdf").is_file()
