"""One dataset handle per command: each command opens its dataset once and passes the handle down.

A spy wraps the real `Dataset.open` (it records the calls and changes nothing): a call with a path
or a repo id is a real open, a call with a handle returns that handle. A second spy wraps the
file checks every open runs (`schema._check_counts`), so that a stage that checked the dataset
again without `Dataset.open` (as the appender did in finetune) is counted too.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from unittest.mock import patch

import pytest
from conftest import ccrig_cli

from ccrig_data import schema
from ccrig_data.appender import DatasetAppender
from ccrig_data.dataset import Dataset

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@contextmanager
def opens() -> Iterator[dict[str, Counter]]:
    """While the block runs, count per dataset (its real path) the real `Dataset.open` calls
    ("opened") and the checks of its files ("checked")."""
    counts: dict[str, Counter] = {"opened": Counter(), "checked": Counter()}
    with (
        patch.object(Dataset, "open", wraps=Dataset.open) as opened,
        patch.object(schema, "_check_counts", wraps=schema._check_counts) as checked,
    ):
        yield counts
    for call in opened.call_args_list:
        if not isinstance(call.args[0], Dataset):  # a handle given back is no open
            counts["opened"][str(Path(call.args[0]).resolve())] += 1
    for call in checked.call_args_list:
        counts["checked"][str(Path(call.args[0]).resolve())] += 1


def run(*args: str) -> dict[str, Counter]:
    """`ccrig ARGS` in this process; what it opened and checked."""
    with opens() as counts:
        result = ccrig_cli(*args)
    assert result.returncode == 0, result.stderr
    return counts


def once(data: Path) -> dict[str, Counter]:
    """One real open of `data`, one check of its files, and nothing else."""
    one = Counter({str(data.resolve()): 1})
    return {"opened": one, "checked": one}


def test_each_command_opens_its_dataset_once(nav2d_dataset, tmp_path, monkeypatch):
    """info, train-vae, vae-report, offline-rl, eval --dataset and finetune each open their
    dataset exactly once (and check its files once); merge opens each input once and, for its
    summary, the merged dataset. finetune appends through the handle it opened (under the
    dataset's writer lock, `Dataset.open_locked`) and reads nothing of the dataset after
    appending, so it needs no fresh view either."""
    monkeypatch.setenv("CCRIG_CACHE", str(tmp_path / "cache"))  # finetune's frames and latents
    data = nav2d_dataset
    cache = str(tmp_path / "cache")
    quiet = ("--device", "cpu", "--quiet")
    assert run("info", str(data)) == once(data)

    vae = tmp_path / "vae"
    assert run(
        "train-vae", "--dataset", str(data), "--out", str(vae), "--steps", "4", "--batch-size", "8",
        "--eval-every", "4", "--save-every", "4", "--log-every", "4", "--cache-dir", cache, *quiet,
    ) == once(data)  # fmt: skip
    assert run("vae-report", str(vae), "--dataset", str(data), "--device", "cpu") == once(data)

    rl = tmp_path / "rl"
    assert run(
        "offline-rl", "--dataset", str(data), "--out", str(rl), "--method", "ccrig",
        "--vae", str(vae), "--steps", "4", "--hidden", "16,16", "--save-every", "4",
        "--cache-dir", cache, *quiet,
    ) == once(data)  # fmt: skip
    assert run("eval", str(rl), "--dataset", str(data), "--device", "cpu") == once(data)

    grown = tmp_path / "grown"
    shutil.copytree(data, grown)  # finetune appends to its dataset
    assert run(
        "finetune", str(rl), "--dataset", str(grown), "--env", "nav2d", "--out",
        str(tmp_path / "ft"), "--episodes", "2", "--eval-every", "0", "--eval-episodes", "1",
        "--save-every", "2", *quiet,
    ) == once(grown)  # fmt: skip
    assert Dataset.open(grown).info["total_episodes"] == 24 + 2

    merged = tmp_path / "merged"
    counts = run("merge", str(merged), str(data), str(grown))
    assert counts["opened"] == counts["checked"]
    assert counts["opened"] == Counter(str(p.resolve()) for p in (data, grown, merged))


def test_an_appender_appends_through_a_handle_only_under_its_lock(nav2d_dataset):
    """A handle opened without the writer lock may be stale once the appender takes the lock
    (another writer may have committed, or crashed mid-commit, meanwhile): refused."""
    with pytest.raises(ValueError, match="open_locked"):
        DatasetAppender(Dataset.open(nav2d_dataset))
    with Dataset.open_locked(nav2d_dataset) as ds:
        assert ds.locked
    assert not ds.locked


def test_reading_stages_import_no_lerobot_and_a_repo_id_resolves_in_its_cache(
    nav2d_dataset, tmp_path
):
    """Reading needs pyarrow alone: lerobot's `lerobot.datasets` pulls in torchvision and torch's
    compiler, ~2 s of every `info`, `train-vae`, `offline-rl` and `eval`. A repo id is looked up
    in lerobot's cache, imported then."""
    cache = tmp_path / "lerobot-home"
    shutil.copytree(nav2d_dataset, cache / "someone" / "nav2d")
    code = (
        "import sys\n"
        "import ccrig_data.info, ccrig_train.offline, ccrig_train.evaluate, ccrig_train.vae_train\n"
        "from ccrig_data.frames import load_frames\n"
        "heavy = [m for m in ('lerobot.datasets', 'torchvision', 'torch._dynamo') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
        "from ccrig_data.dataset import Dataset\n"
        "print(Dataset.open('someone/nav2d').root)\n"
    )  # fmt: skip
    env = os.environ | {"HF_LEROBOT_HOME": str(cache)}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == str(cache / "someone" / "nav2d")
