"""`ccrig reproduce`: every method and seed in parallel processes, tables, curves; a rerun resumes."""

from __future__ import annotations

import json

import pytest

from ccrig_train.reproduce import ReproduceConfig, reproduce

TINY = {
    "episodes": 16,
    "horizon": 8,
    "vae_steps": 6,
    "rl_steps": 20,
    "eval_episodes": 4,
    "seeds": (0, 1),
    "curve_points": 2,
    "finetune_episodes": 2,
    "finetune_evals": 1,
    "hidden": (16, 16),
    "vae_batch": 8,
}


@pytest.mark.slow
def test_parallel_reproduction_writes_every_result_and_a_rerun_skips_all(tmp_path, capfd):
    config = ReproduceConfig(
        out=str(tmp_path / "results"),
        envs=("nav2d",),
        scale="cpu",
        device="cpu",
        threads=1,
        jobs=2,
        overrides=TINY,
    )
    reproduce(config)
    first = capfd.readouterr().out
    out = tmp_path / "results" / "nav2d"
    results = json.loads((out / "results.json").read_text())["results"]
    for method in ("ccrig", "rig", "oracle"):
        for stage in ("offline", "finetuned"):
            assert len(results[method][stage]) == 2  # one metrics dict per seed
            assert all("mean" in r["distance"] for r in results[method][stage])
    assert set(results) == {"random", "still", "ccrig", "rig", "oracle"}
    for name in ("table.md", "curves.png", "finetune_curves.png", "samples.png"):
        assert (out / name).is_file(), name
    assert "| still | - |" in (out / "table.md").read_text()
    assert "offline-rl oracle seed 1" in first and " s\n" in first  # stages print wall times

    reproduce(config)  # everything is complete: no stage runs again
    second = capfd.readouterr().out
    assert "..." not in second
    assert json.loads((out / "results.json").read_text())["results"] == results
