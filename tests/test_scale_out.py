"""README's scale-out recipes, run as README gives them: `scripts/ray_collect.py` on a local Ray
runtime, and `scripts/slurm_collect.sh` as the tasks of a SLURM array followed by README's merge
job. Each shards one collection and merges it into exactly what one machine collects."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_merge import frames

ROOT = Path(__file__).parents[1]
SCRIPTS = ROOT / "scripts"
COLLECT = ["--env", "pusher", "--episodes", "5", "--horizon", "5", "--seed", "0"]


def run(args: list, timeout: float = 300, **env: str) -> subprocess.CompletedProcess:
    """`args` with `ccrig` on PATH, as after `source .venv/bin/activate`."""
    path = os.pathsep.join([str(Path(sys.executable).parent), os.environ["PATH"]])
    env = {**os.environ, "PATH": path, **env}
    return subprocess.run(
        [str(a) for a in args], capture_output=True, text=True, timeout=timeout, env=env
    )


@pytest.fixture(scope="module")
def whole(tmp_path_factory) -> Path:
    """The collection one machine writes with one writer."""
    out = tmp_path_factory.mktemp("one-machine") / "pusher"
    done = run(["ccrig", "collect", *COLLECT, "--workers", "1", "--out", out, "--quiet"])
    assert done.returncode == 0, done.stderr
    return out


def assert_same_collection(merged: Path, whole: Path) -> None:
    want, got = frames(whole), frames(merged)
    assert len(np.unique(got["episode_index"])) == 5
    for key in want:  # every episode's states, actions, context and images, pixel for pixel
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    config = json.loads((merged / "meta/ccrig_collect.json").read_text())
    expected = json.loads((whole / "meta/ccrig_collect.json").read_text())
    assert {**config, "out": None} == {**expected, "out": None} and config["shard"] is None


@pytest.mark.slow
def test_the_ray_recipe_shards_then_merges_into_one_machines_collection(whole, tmp_path):
    out = tmp_path / "data" / "pusher"
    done = run([sys.executable, SCRIPTS / "ray_collect.py", out, "--shards", "2",
                "--cpus-per-shard", "1", "--num-cpus", "2", "--", *COLLECT], timeout=480)  # fmt: skip
    assert done.returncode == 0, done.stderr[-4000:]
    assert sorted(p.name for p in (tmp_path / "data/pusher.shards").iterdir()) == ["0", "1"]
    assert_same_collection(out, whole)


def test_the_slurm_script_parses():
    done = subprocess.run(["bash", "-n", SCRIPTS / "slurm_collect.sh"], capture_output=True)
    assert done.returncode == 0, done.stderr


@pytest.mark.slow
def test_the_slurm_recipe_as_array_tasks_then_readmes_merge_job(whole, tmp_path):
    """The array's tasks run the script one after another here, with the variables SLURM sets
    (`--array=0-1 --cpus-per-task=1`): shards of 2 and 3 episodes; then the merge job runs README's `--wrap` command."""
    out = tmp_path / "data" / "pusher"
    for i in range(2):
        done = run(["bash", SCRIPTS / "slurm_collect.sh", out, *COLLECT],
                   SLURM_ARRAY_TASK_ID=str(i), SLURM_ARRAY_TASK_COUNT="2",
                   SLURM_CPUS_PER_TASK="1")  # fmt: skip
        assert done.returncode == 0, done.stderr
    readme = (ROOT / "README.md").read_text()
    assert "sbatch --parsable --array=0-15 --cpus-per-task=4 scripts/slurm_collect.sh" in readme
    merge_job = re.search(r"--wrap '(ccrig merge data/pusher [^']*)'", readme).group(1)
    done = run(["sh", "-c", merge_job.replace("data/pusher", str(out))])  # sbatch --wrap: sh
    assert done.returncode == 0, done.stderr
    assert_same_collection(out, whole)
