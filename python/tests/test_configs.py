"""docs/python.md's two ported configs, run as they are shown: Diffusion Policy's low-dim
transformer loop (here, in .venv) and LeRobot's own Diffusion Policy training example with the real
`lerobot` 0.6.1 (in .cache/venv-lerobot, which scripts/setup.sh --dev makes, importing this checkout's
package). Each changes at most 10 lines of its original, marked `# ptpdata`."""

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
EXAMPLES = REPO / "python" / "examples"
LEROBOT_PY = REPO / ".cache" / "venv-lerobot" / "bin" / "python"


def run(python, script, *args):
    env = dict(os.environ, PYTHONPATH=str(REPO / "python"))
    p = subprocess.run([str(python), str(EXAMPLES / script), *map(str, args)], capture_output=True,
                       text=True, env=env, timeout=900)
    assert p.returncode == 0, p.stderr[-4000:]
    return ast.literal_eval(p.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("script", ["dp_lowdim.py", "lerobot_diffusion.py"])
def test_each_port_changes_at_most_ten_lines(script):
    changed = [line for line in (EXAMPLES / script).read_text().splitlines() if line.rstrip().endswith("# ptpdata")]
    assert 0 < len(changed) <= 10, changed
    doc = (REPO / "docs" / "python.md").read_text()
    for line in changed:  # the doc's diff shows each changed line as it is in the script
        assert "+" + line.rstrip() in doc, line


def test_diffusion_policys_lowdim_loop_trains_on_windows(store_path):
    r = run(sys.executable, "dp_lowdim.py", store_path, "--steps", "30", "--obs", "obs.object", "obs.robot0_eef_pos")
    assert r["steps"] == 30 and r["obs_dim"] == 13 and r["obs_shape"][1:] == [2, 13]
    assert r["last_loss"] < r["first_loss"], r
    assert "obs" in r["keys"] and "states" not in r["keys"]


def test_lerobots_diffusion_policy_trains_on_windows(store_path):
    assert LEROBOT_PY.exists(), "scripts/setup.sh --dev makes .cache/venv-lerobot (the real lerobot)"
    r = run(LEROBOT_PY, "lerobot_diffusion.py", store_path, "obs.agentview_image", "--steps", "3", "--crop", "28", "28")
    assert r["steps"] == 3 and r["image_shape"] == [8, 2, 3, 32, 32]
    assert all(k in r["keys"] for k in ("observation.state", "observation.image", "action", "action_is_pad"))
    assert r["first_loss"] == r["first_loss"] and r["last_loss"] < 10  # finite, trained
