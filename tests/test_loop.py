"""The run skeleton shared by train-vae, offline-rl and finetune: cadence, order, interrupts, resume."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from ccrig_data.errors import CcrigError
from ccrig_train.loop import Cadence, TrainingLoop


@dataclasses.dataclass
class Cfg:
    lr: float = 0.1


def make(tmp_path, total, start=0, **cadence):
    c = Cadence(**{"log_every": 2, "save_every": 4, **cadence})
    return TrainingLoop(tmp_path, Cfg(), total, start, c, "update", "test", progress=False)


def scalars(tmp_path, tag):
    events = EventAccumulator(str(tmp_path / "tb")).Reload()
    return [(e.step, e.value) for e in events.Scalars(tag)]


def test_cadence_order_and_means(tmp_path):
    calls = []
    loop = make(tmp_path, 6, eval_every=3, eval_at_start=True, eval_at_end=True)
    loop.fit(
        step=lambda i: calls.append(("step", i)) or {"loss": torch.tensor(float(i))},
        save=lambda i: calls.append(("save", i)),
        evaluate=lambda i: calls.append(("eval", i)) or {"score": float(i)},
    )
    assert [c for c in calls if c[0] != "step"] == [
        ("eval", 0),
        ("eval", 3),
        ("save", 4),
        ("eval", 6),  # evaluation comes before the save of the same step
        ("save", 6),
    ]
    assert scalars(tmp_path, "train/loss") == [(2, 1.5), (4, 3.5), (6, 5.5)]  # window means
    assert [s for s, _ in scalars(tmp_path, "eval/score")] == [0, 3, 6]
    assert [s for s, _ in scalars(tmp_path, "train/updates_per_s")] == [2, 4, 6]


def test_ctrl_c_saves_finished_work_and_resume_keeps_its_scalars(tmp_path):
    saved = []

    def step(i):
        if i == 3:
            raise KeyboardInterrupt
        return {"loss": 1.0}

    with pytest.raises(KeyboardInterrupt):
        make(tmp_path, 10, save_every=100, eval_every=2).fit(
            step, saved.append, lambda i: {"score": float(i)}
        )
    assert saved == [2]  # step 3 never finished: the checkpoint is step 2's

    loop = make(tmp_path, 4, start=2, save_every=100, eval_every=2)
    loop.fit(lambda i: {"loss": 2.0}, saved.append, lambda i: {"score": float(i)})
    assert saved == [2, 4]
    # step 2's scalars (written before its checkpoint) survive the resume's purge
    # (sorted: two event files made in the same second can read back in either order)
    assert sorted(s for s, _ in scalars(tmp_path, "eval/score")) == [2, 4]
    assert sorted(scalars(tmp_path, "train/loss")) == [(2, 1.0), (4, 2.0)]


def test_non_finite_metric_stops_before_the_save(tmp_path):
    saved = []
    values = {1: 1.0, 2: 1.0, 3: 1.0, 4: 1.0, 5: float("nan")}
    loop = make(tmp_path, 8, log_every=3, save_every=4)
    with pytest.raises(CcrigError, match=r"critic_loss became nan by update 6; checkpoint 4 kept"):
        loop.fit(lambda i: {"critic_loss": torch.tensor(values.get(i, 1.0))}, saved.append)
    assert saved == [4]


def test_eval_log_keeps_rows_up_to_the_checkpoint_and_none_for_a_fresh_start(tmp_path):
    from ccrig_train.eval_log import EvalLog

    result = {who: {"d": {"mean": 1.0}} for who in ("policy", "random", "still")}
    log = EvalLog(tmp_path / "curve.csv", 0)
    for step in (0, 100, 200):
        log.write(step, result)
    EvalLog(tmp_path / "curve.csv", 100)  # resumed from the checkpoint at 100
    lines = (tmp_path / "curve.csv").read_text().splitlines()
    assert [line.split(",")[0] for line in lines] == ["step", "0", "100"]
    EvalLog(tmp_path / "curve.csv", 0)  # killed before any checkpoint: step 0 is evaluated again
    assert not (tmp_path / "curve.csv").exists()


def test_eval_log_rows_follow_the_files_header_whatever_their_key_order(tmp_path):
    """A resumed run reads its baselines from the cache (keys sorted) while the CSV's header was
    written from freshly computed ones: every row lands under its own columns."""
    import csv

    from ccrig_train.eval_log import EvalLog

    fresh = {"distance": {"mean": 1.0}, "success": {"mean": 0.0}, "latent_distance": {"mean": 2.0}}
    cached = dict(sorted(fresh.items()))
    log = EvalLog(tmp_path / "curve.csv", 0)
    log.write(0, {"policy": fresh, "random": fresh, "still": fresh})
    EvalLog(tmp_path / "curve.csv", 0 + 1).write(
        1, {"policy": fresh, "random": cached, "still": cached}
    )
    with open(tmp_path / "curve.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows[1]["random/success"] == "0.0" and rows[1]["still/latent_distance"] == "2.0"
