"""The CLI is generated from the configs: every option has help, choices are enforced, commands
come in pipeline order, and a saved config.json reruns its stage exactly."""

from __future__ import annotations

import json

import pytest
import torch
import typer
from safetensors.torch import load_file
from typer.testing import CliRunner

import cli.main  # noqa: F401  (registers every command)
from cli.app import PIPELINE, app


def test_every_option_of_every_command_has_help():
    group = typer.main.get_command(app)
    ctx = typer.Context(group)
    assert group.list_commands(ctx) == list(PIPELINE)
    for name in PIPELINE:
        command = group.get_command(ctx, name)
        for param in command.params:
            if param.param_type_name == "option":
                assert param.help, f"ccrig {name} {param.opts[0]} has no help"


def test_choices_and_unknown_options_are_one_line(tmp_path):
    runner = CliRunner()
    for args, needle in (
        (["train-vae", "--model", "gan"], "'gan' is not one of 'ccvae', 'vae'"),
        (["offline-rl", "--device", "tpu"], "'tpu' is not one of 'auto', 'cpu', 'cuda'"),
        (["collect", "--colour", "red"], "No such option: --colour"),
    ):
        result = runner.invoke(app, args)
        assert result.exit_code == 2
        assert result.stderr.startswith("error: ") and needle in result.stderr
        assert len(result.stderr.strip().splitlines()) == 1


def test_a_saved_config_reruns_the_stage_exactly(nav2d_dataset, tmp_path):
    runner = CliRunner()
    first = tmp_path / "first"
    args = ["offline-rl", "--dataset", str(nav2d_dataset), "--method", "oracle", "--steps", "6",
            "--hidden", "32,32", "--relabel-prior", "0.3", "--relabel-future", "0.5",
            "--save-every", "3", "--seed", "4", "--device", "cpu", "--quiet"]  # fmt: skip
    assert runner.invoke(app, [*args, "--out", str(first)]).exit_code == 0
    saved = json.loads((first / "config.json").read_text())
    assert saved["td3"]["hidden"] == [32, 32] and saved["relabel"]["future"] == 0.5

    again = tmp_path / "again"
    result = runner.invoke(
        app, ["offline-rl", "--config", str(first / "config.json"), "--out", str(again), "--quiet"]
    )
    assert result.exit_code == 0, result.output
    rerun = json.loads((again / "config.json").read_text())
    assert {**rerun, "out": saved["out"]} == saved  # only the flag given on the line differs
    a = load_file(str(first / "checkpoints" / "00000006" / "model.safetensors"))
    b = load_file(str(again / "checkpoints" / "00000006" / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("bad", ["{not json", "[1, 2]"])
def test_a_broken_config_file_is_one_line(tmp_path, bad):
    path = tmp_path / "config.json"
    path.write_text(bad)
    result = CliRunner().invoke(app, ["offline-rl", "--config", str(path)])
    assert result.exit_code == 2 and result.stderr.startswith("error: ")
    assert str(path) in result.stderr


def test_a_config_of_another_stage_is_refused_naming_its_kind(tmp_path):
    """A config.json names its run's kind (io.save_config); `--config` of another stage's run is
    one line naming both, before any work."""
    from ccrig_data.io import save_config
    from ccrig_train.configs import VAETrainConfig

    save_config(VAETrainConfig(dataset="d", out=str(tmp_path / "vae")), tmp_path / "vae")
    path = tmp_path / "vae" / "config.json"
    out = tmp_path / "rl"
    result = CliRunner().invoke(app, ["offline-rl", "--config", str(path), "--out", str(out)])
    assert result.exit_code == 2 and result.stderr.startswith("error: ")
    assert f"--config {path} is the config of a vae-run, not of a rl-run" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and not out.exists()
