"""CC-VAE / VAE: shapes, learning, exact resume, bad input, the encoder API, the report, the CLI."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch
from conftest import collect_small
from safetensors.torch import load_file

from ccrig_data.errors import CcrigError
from ccrig_data.frames import EpisodeOrder, load_frames
from ccrig_train import vae_train
from ccrig_train.checkpoint import latest_step
from ccrig_train.configs import VAETrainConfig
from ccrig_train.encoder import load_encoder
from ccrig_train.models import build_model
from ccrig_train.vae_report import temporal_coherence, vae_report
from ccrig_train.vae_train import beta_at, lr_at, train_vae
from cli.options import load_saved


@pytest.fixture(scope="module")
def pusher(tmp_path_factory):
    return collect_small(tmp_path_factory.mktemp("data") / "pusher", "pusher", 8, 10)


@pytest.fixture(autouse=True)
def frame_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("CCRIG_CACHE", str(tmp_path_factory.getbasetemp() / "frames"))


def tiny(pusher, out, **kw) -> VAETrainConfig:
    """Narrow networks and small batches: the real code path at test speed."""
    base = dict(
        dataset=str(pusher),
        out=str(out),
        steps=20,
        batch_size=8,
        device="cpu",
        channels=[8, 8, 16],
        hidden=[32, 32, 16],
        val_fraction=0.25,
        eval_every=1000,
        save_every=10,
        log_every=5,
        threads=1,
    )
    return VAETrainConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def ccvae_run(pusher, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "ccvae"
    return train_vae(tiny(pusher, out, steps=10, eval_every=10))


@pytest.fixture(scope="module")
def vae_run(pusher, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "vae"
    return train_vae(tiny(pusher, out, model="vae", steps=10, eval_every=10))


@pytest.mark.parametrize("kind", ["ccvae", "vae"])
@pytest.mark.parametrize("size", [48, 64, 84])
def test_shapes(kind, size):
    model = build_model(kind, size, z_dim=6, context_dim=4)
    x = torch.rand(2, 3, size, size)
    out = model(x, x)
    assert out["recon"].shape == x.shape and out["mu"].shape == (2, 6)
    assert ((out["recon"] >= 0) & (out["recon"] <= 1)).all()
    if kind == "ccvae":
        assert out["recon_context"].shape == x.shape and out["z_c"].shape == (2, 4)
    paired = model(x, x, others=torch.cat([x.flip(0), x]))  # encoded, not decoded
    assert paired["mu_others"].shape == (4, 6) and paired["recon"].shape == x.shape
    assert paired["logvar"].shape == (2, 6)


def test_original_network_at_48():
    model = build_model("ccvae", 48, z_dim=6, context_dim=4)
    assert model.encoder.fc[0].in_features == 576  # 3x3x64, as in the authors' code
    assert model.decoder.deconv[-2].kernel_size == (6, 6)


def test_beta_schedule_ramps_over_the_run():
    config = VAETrainConfig(steps=100, beta_start=1.0, beta_end=50.0, beta_steps=100)
    assert (
        beta_at(config, 0) == 1.0 and beta_at(config, 50) == 25.5 and beta_at(config, 200) == 50.0
    )


def test_cosine_lr_falls_from_lr_to_zero_over_the_run():
    config = VAETrainConfig(steps=100, lr=1e-3, lr_schedule="cosine")
    assert lr_at(config, 0) == 1e-3 and lr_at(config, 50) == pytest.approx(5e-4)
    assert lr_at(config, 100) == pytest.approx(0.0) and lr_at(config, 200) == pytest.approx(0.0)
    assert lr_at(dataclasses.replace(config, lr_schedule="constant"), 99) == 1e-3


def test_loss_falls(pusher, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = train_vae(
        tiny(
            pusher,
            tmp_path / "run",
            steps=80,
            batch_size=16,
            lr=3e-3,
            beta_start=1e-3,
            beta_end=1e-3,
            log_every=1,
            save_every=80,
        )
    )
    events = EventAccumulator(str(run / "tb")).Reload()
    recon = [e.value for e in events.Scalars("train/recon")]
    context = [e.value for e in events.Scalars("train/recon_context")]
    assert np.mean(recon[-5:]) < 0.5 * np.mean(recon[:3])
    assert np.mean(context[-5:]) < 0.5 * np.mean(context[:3])
    assert (run / "figures" / "samples.png").is_file()
    assert (run / "figures" / "reconstructions.png").is_file()


def assert_resuming_equals_the_run(config: VAETrainConfig, run, at: int) -> dict:
    """A copy of the finished `run` cut back to its step-`at` checkpoint and resumed to the end
    must write the same final weights; returns them."""
    end = f"{config.steps:08d}"
    interrupted = run.parent / f"{run.name}-resumed"
    shutil.copytree(run, interrupted)
    shutil.rmtree(interrupted / "checkpoints" / end)
    (interrupted / "checkpoints" / "last").write_text(f"{at}\n")
    train_vae(dataclasses.replace(config, out=str(interrupted)), resume=True)
    a = load_file(str(run / "checkpoints" / end / "model.safetensors"))
    b = load_file(str(interrupted / "checkpoints" / end / "model.safetensors"))
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    return a


def test_resume_equals_uninterrupted_run(pusher, tmp_path):
    """With the cosine schedule: each step's rate must come back with the resumed run."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    config = tiny(pusher, tmp_path / "a", color_jitter=[0.2, 0.2, 0.2, 0.05], lr_schedule="cosine")
    train_vae(config)
    rates = [
        e.value for e in EventAccumulator(str(tmp_path / "a" / "tb")).Reload().Scalars("train/lr")
    ]
    assert rates[0] > rates[-1] > 0 and rates == sorted(rates, reverse=True)  # the optimizer's
    a = assert_resuming_equals_the_run(config, tmp_path / "a", at=10)
    fresh = tmp_path / "c"
    train_vae(dataclasses.replace(config, out=str(fresh), seed=1, steps=2, save_every=2))
    c = load_file(str(fresh / "checkpoints" / "00000002" / "model.safetensors"))
    assert not torch.equal(a["model.fc_mu.weight"], c["model.fc_mu.weight"])


def test_the_slowness_term_is_scale_free_and_off_by_default():
    mu = torch.randn(64, 2)
    out = {"recon": torch.zeros(64, 3), "mu": mu, "logvar": torch.zeros(64, 2)}
    x = torch.zeros(64, 3)
    plain = vae_train.vae_loss(out, x, x, beta=1.0, context_weight=1.0)
    assert "temporal" not in plain
    far = torch.randn(64, 2)  # other frames of the episode: as far as the spread
    near = {**out, "mu_others": torch.cat([mu + 0.1 * torch.randn(64, 2), far])}
    terms = vae_train.vae_loss(near, x, x, beta=1.0, context_weight=1.0, temporal_weight=2.0)
    scaled = {**out, "mu": 5 * mu, "mu_others": 5 * near["mu_others"]}
    big = vae_train.vae_loss(scaled, x, x, beta=0.0, context_weight=1.0, temporal_weight=2.0)
    assert big["temporal"] == pytest.approx(terms["temporal"].item(), rel=1e-5)
    assert terms["loss"] == pytest.approx((plain["loss"] + 2 * terms["temporal"]).item())
    jumpy = {**out, "mu_others": torch.cat([torch.randn(64, 2), far])}  # steps as wide
    assert vae_train.vae_loss(jumpy, x, x, 1.0, 1.0, 1.0)["temporal"] > 10 * terms["temporal"]
    with pytest.raises(CcrigError, match="--temporal-weight"):
        VAETrainConfig(temporal_weight=-1.0, z_dim=6, context_dim=4).validate()


def test_a_run_with_the_slowness_term_learns_slow_latents_and_resumes_exactly(pusher, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    config = tiny(
        pusher,
        tmp_path / "a",
        temporal_weight=5.0,
        batch_size=32,
        steps=40,
        save_every=20,
        log_every=1,
        lr=3e-3,
        color_jitter=[0.2, 0.2, 0.2, 0.05],
    )
    without = dataclasses.replace(config, out=str(tmp_path / "c"), temporal_weight=0.0)

    def slowness(run) -> float:  # consecutive frames' step over the spread, of the frozen z_t
        frames = load_frames(pusher)
        encoder = load_encoder(run, device="cpu")
        z = encoder.encode(frames.images, frames.images[frames.first_frame])[:, : encoder.z_dim]
        episodes, rows = EpisodeOrder.of(frames), np.arange(len(z))
        step = (z - z[episodes.neighbour(rows)]).pow(2).sum(1).mean()
        other = episodes.same_episode(rows, np.random.default_rng(0))
        return float(step / (z - z[other]).pow(2).sum(1).mean())

    assert slowness(train_vae(config)) < 0.85 * slowness(train_vae(without))  # 0.57 vs 0.76
    events = EventAccumulator(str(tmp_path / "a" / "tb")).Reload()
    assert {"train/temporal", "eval/temporal"} <= set(events.Tags()["scalars"])
    assert (
        "train/temporal"
        not in EventAccumulator(str(tmp_path / "c" / "tb")).Reload().Tags()["scalars"]
    )
    assert_resuming_equals_the_run(config, tmp_path / "a", at=20)


def test_a_run_saved_before_the_lr_schedule_resumes_at_its_constant_rate(pusher, tmp_path):
    config = tiny(pusher, tmp_path / "a", lr_schedule="constant")
    train_vae(config)
    old = tmp_path / "old"  # the same run stopped at step 10 by a ccrig without --lr-schedule
    shutil.copytree(tmp_path / "a", old)
    shutil.rmtree(old / "checkpoints" / "00000020")
    (old / "checkpoints" / "last").write_text("10\n")
    saved = json.loads((old / "config.json").read_text())
    del saved["lr_schedule"]
    (old / "config.json").write_text(json.dumps(saved))
    train_vae(dataclasses.replace(config, out=str(old), lr_schedule="cosine"), resume=True)
    a = load_file(str(tmp_path / "a" / "checkpoints" / "00000020" / "model.safetensors"))
    b = load_file(str(old / "checkpoints" / "00000020" / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    # and `ccrig train-vae --config` of that run reruns it at the constant rate too
    (old / "config.json").write_text(json.dumps(saved))
    assert load_saved(VAETrainConfig, old / "config.json")[("lr_schedule",)] == "constant"


def test_refuses_existing_run_dir(pusher, ccvae_run):
    with pytest.raises(CcrigError, match="--resume.*--overwrite"):
        train_vae(tiny(pusher, ccvae_run))


def test_nan_loss_stops_and_keeps_last_checkpoint(pusher, tmp_path, monkeypatch):
    real = vae_train.vae_loss
    calls = {"n": 0}

    def poisoned(*args, **kwargs):
        terms = real(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] > 13:
            terms["loss"] = terms["loss"] * float("nan")
        return terms

    monkeypatch.setattr(vae_train, "vae_loss", poisoned)
    with pytest.raises(CcrigError, match="loss became nan at step 13; checkpoint 10 kept"):
        train_vae(tiny(pusher, tmp_path / "run"))
    assert latest_step(tmp_path / "run") == 10


def test_missing_image_key_and_short_episodes(pusher, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    with pytest.raises(CcrigError, match="candidates: observation.image"):
        train_vae(tiny(pusher, tmp_path / "run", image_key="cam"))
    root = tmp_path / "singles"
    features = {"cam": {"dtype": "image", "shape": (48, 48, 3), "names": ["h", "w", "c"]}}
    ds = LeRobotDataset.create("local/singles", 10, features, root=root, use_videos=False)
    for _ in range(3):
        ds.add_frame({"cam": np.zeros((48, 48, 3), np.uint8), "task": "x"})
        ds.save_episode()
    ds.finalize()
    with (
        pytest.warns(UserWarning, match="fewer than 2"),
        pytest.raises(CcrigError, match="2 or more"),
    ):
        train_vae(tiny(root, tmp_path / "run2"))


def test_encoder_shapes_and_determinism(pusher, ccvae_run, vae_run):
    from ccrig_data.frames import load_frames

    f = load_frames(pusher)
    images, contexts = f.images[:20], f.images[f.first_frame[:20]]
    enc = load_encoder(ccvae_run, device="cpu")
    assert (enc.kind, enc.z_dim, enc.context_dim, enc.latent_dim) == ("ccvae", 6, 4, 10)
    zbar = enc.encode(images, contexts)
    assert zbar.shape == (20, 10) and zbar.dtype == torch.float32
    assert torch.equal(zbar, enc.encode(images, contexts))
    torch.testing.assert_close(enc.encode(images[3], contexts[3])[0], zbar[3])  # N=1 at eval
    big = np.stack([np.kron(im, np.ones((2, 2, 1), np.uint8)) for im in images[:2]])  # 96 px
    assert enc.encode(big, contexts[:2]).shape == (2, 10)
    assert enc.decode(zbar).shape == (20, 48, 48, 3)
    with pytest.raises(CcrigError, match="context_images"):
        enc.encode(images)
    vae = load_encoder(vae_run, device="cpu")
    assert (vae.kind, vae.latent_dim) == ("vae", 4)
    assert vae.encode(images).shape == (20, 4)
    assert vae.fingerprint != enc.fingerprint


def test_report_on_pusher(pusher, ccvae_run, vae_run):
    report = vae_report(ccvae_run, pusher, device="cpu")
    saved = json.loads((ccvae_run / "report.json").read_text())
    assert saved["probes"].keys() == {"context.color", "observation.state"}
    assert saved["probes"]["context.color"].keys() == {"z_t", "z_c", "zbar"}
    assert report["reconstruction"]["mse"] > 0 and "colour_error" in report["colour_fidelity"]
    probes = saved["state_probes"]
    assert list(probes["z_t"]) == ["hand_x", "hand_y", "puck_x", "puck_y"]
    mean = np.nanmean(list(probes["zbar"].values()))
    assert mean == pytest.approx(saved["probes"]["observation.state"]["zbar"])
    assert saved["temporal_coherence"].keys() == {"z_t"}
    assert -1 <= saved["temporal_coherence"]["z_t"] <= 1
    vae = vae_report(vae_run, pusher, device="cpu")
    assert vae["probes"]["observation.state"].keys() == {"z"} and vae["state_probes"].keys() == {
        "z"
    }
    assert vae["temporal_coherence"].keys() == {"z"}


def test_temporal_coherence_ranks_a_latent_that_follows_time_above_one_that_folds_it():
    t = np.tile(np.arange(20), 3)
    episodes = np.repeat(np.arange(3), 20)
    order = np.random.default_rng(0).permutation(60)  # frames of a dataset need not be in order
    line = np.stack([t, np.zeros(60)], 1).astype(float)
    assert temporal_coherence(line[order], episodes[order], t[order]) == pytest.approx(1.0)
    folded = np.stack([np.abs(t - 10), np.zeros(60)], 1).astype(float)  # 0 and 20 meet again
    noise = np.random.default_rng(1).normal(size=(60, 2))
    assert temporal_coherence(folded, episodes, t) < 0.5
    assert abs(temporal_coherence(noise, episodes, t)) < 0.2
    still = np.zeros((60, 2))
    assert np.isnan(temporal_coherence(still, episodes, t))  # no episode moves: no measure


def test_cli_train_and_report(pusher, tmp_path):
    from typer.testing import CliRunner

    import cli.main  # noqa: F401  (registers the commands)
    from cli.app import app

    runner = CliRunner()
    out = tmp_path / "run"
    args = [
        "train-vae",
        "--dataset",
        str(pusher),
        "--out",
        str(out),
        "--steps",
        "2",
        "--batch-size",
        "4",
        "--device",
        "cpu",
        "--threads",
        "1",
        "--quiet",
    ]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert json.loads((out / "config.json").read_text())["z_dim"] == 6  # pusher default
    result = runner.invoke(app, args)
    assert result.exit_code == 2 and "--overwrite" in result.output
    result = runner.invoke(
        app, ["vae-report", str(out), "--dataset", str(pusher), "--device", "cpu"]
    )
    assert result.exit_code == 0 and "linear probe" in result.output, result.output


def test_ctrl_c_before_the_first_checkpoint_keeps_the_progress(pusher, tmp_path, monkeypatch):
    real = vae_train.vae_loss
    calls = {"n": 0}

    def interrupted(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(vae_train, "vae_loss", interrupted)
    config = tiny(pusher, tmp_path / "run")
    with pytest.raises(KeyboardInterrupt):
        train_vae(config)
    assert latest_step(tmp_path / "run") == 3  # save_every is 10: saved on the interrupt
    monkeypatch.setattr(vae_train, "vae_loss", real)
    train_vae(config, resume=True)
    assert latest_step(tmp_path / "run") == 20


@pytest.mark.slow
def test_two_processes_train_one_run_with_ddp(pusher, tmp_path):
    """`torchrun --nproc-per-node 2 -m cli.main train-vae ...` (gloo on CPU, through
    Accelerate): the run trains and resumes, its checkpoint loads, and only rank 0 writes."""
    import os
    import subprocess
    import sys

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "ddp"

    def launch(steps: int, *extra: str) -> None:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2",
               "--master-port", "29517", "-m", "cli.main", "train-vae", "--dataset", str(pusher),
               "--out", str(out), "--steps", str(steps), "--batch-size", "32", "--device", "cpu",
               "--log-every", "10", "--save-every", "40", "--eval-every", "40", "--quiet",
               "--cache-dir", str(tmp_path / "cache"), *extra]  # fmt: skip
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
        assert done.returncode == 0, done.stderr[-3000:]

    launch(80)
    events = sorted((out / "tb").glob("events.*"))
    assert len(events) == 1  # rank 1 wrote no TensorBoard file of its own
    acc = EventAccumulator(str(events[0]))
    acc.Reload()
    loss = [e.value for e in acc.Scalars("train/loss")]
    assert len(loss) == 8 and loss[-1] < 0.8 * loss[0]
    assert latest_step(out) == 80
    launch(120, "--resume")
    assert latest_step(out) == 120
    encoder = load_encoder(out, device="cpu")
    images = np.zeros((2, 48, 48, 3), np.uint8)
    assert encoder.encode(images, images).shape == (2, encoder.latent_dim)
