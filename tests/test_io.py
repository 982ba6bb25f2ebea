"""The one run-directory function (`io.prepare_run_dir`) and the run kind in config.json: what
a run dir is, and what --resume / --overwrite may do with it, old run dirs included."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from ccrig_data.errors import CcrigError
from ccrig_data.io import load_config, output_kind, prepare_run_dir, replace_output, save_config
from ccrig_train.configs import FinetuneConfig, OfflineRLConfig, VAETrainConfig


def _finetune_config(out: Path, **kw) -> FinetuneConfig:
    return FinetuneConfig(run="rl", dataset="data", env="nav2d", out=str(out), **kw)


def _resolve(config: FinetuneConfig) -> FinetuneConfig:
    """A stage's default filler, as finetune.resolve_defaults: a None epsilon is the env's."""
    return dataclasses.replace(config, epsilon=0.2 if config.epsilon is None else config.epsilon)


def _old_style(directory: Path, config) -> Path:
    """config.json as ccrig wrote it before runs named their kind: the bare fields, nulls kept."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "config.json").write_text(json.dumps(dataclasses.asdict(config)))
    return directory


def test_a_run_config_names_its_kind_and_output_kind_reads_it(tmp_path):
    for config, kind in (
        (VAETrainConfig(dataset="d", out="o"), "vae-run"),
        (OfflineRLConfig(dataset="d", out="o"), "rl-run"),
        (_finetune_config(tmp_path), "finetune-run"),
    ):
        run = tmp_path / kind
        save_config(config, run)
        saved = json.loads((run / "config.json").read_text())
        assert saved["kind"] == kind and output_kind(run) == kind
        assert load_config(type(config), run / "config.json") == config  # the kind is no field
    only_kind = tmp_path / "only-kind"  # read from the field, not told from the other keys
    only_kind.mkdir()
    (only_kind / "config.json").write_text(json.dumps({"kind": "finetune-run"}))
    assert output_kind(only_kind) == "finetune-run"


def test_output_kind_of_a_run_saved_before_the_kind_field_falls_back_to_its_keys(tmp_path):
    """Run dirs written before config.json named the kind (users have them) are still told
    apart by their keys, so --overwrite and --resume treat them as before."""
    vae = _old_style(tmp_path / "vae", VAETrainConfig(dataset="d", out="o", z_dim=6))
    rl = _old_style(tmp_path / "rl", OfflineRLConfig(dataset="d", out="o"))
    ft = _old_style(tmp_path / "ft", _finetune_config(tmp_path / "ft"))
    assert [output_kind(p) for p in (vae, rl, ft)] == ["vae-run", "rl-run", "finetune-run"]
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "config.json").write_text(json.dumps({"steps": 3}))
    assert output_kind(tmp_path / "other") is None and output_kind(tmp_path / "none") is None
    with pytest.raises(CcrigError, match="it is a vae-run, and this command writes a rl-run"):
        replace_output(vae, "rl-run")
    replace_output(rl, "rl-run")  # the same kind: replaced
    assert not rl.exists()
    config = _finetune_config(ft)
    assert prepare_run_dir(ft, config, resume=True, overwrite=False) == ft  # resumes as before


def test_resume_takes_a_saved_null_for_the_default_it_stood_for(tmp_path):
    """A run saved with `"epsilon": null` (before configs showed resolved values) resumes with
    the command that started it, whose epsilon is now resolved; another value is refused."""
    run = _old_style(tmp_path / "ft", _finetune_config(tmp_path / "ft"))
    assert json.loads((run / "config.json").read_text())["epsilon"] is None
    resolved = _resolve(_finetune_config(run))
    assert prepare_run_dir(run, resolved, True, False, resolve=_resolve) == run
    with pytest.raises(CcrigError, match=r"different settings \(epsilon\)"):
        prepare_run_dir(run, resolved, True, False)  # without the stage's filler: null != 0.2
    with pytest.raises(CcrigError, match=r"different settings \(epsilon\)"):
        prepare_run_dir(run, _finetune_config(run, epsilon=0.3), True, False, resolve=_resolve)
    resumable = frozenset({"episodes"})  # and the resumable ones may differ, as before
    longer = dataclasses.replace(resolved, episodes=500)
    assert prepare_run_dir(run, longer, True, False, resumable, resolve=_resolve) == run


def test_the_run_dir_rules_of_every_stage(tmp_path):
    """Nothing is deleted unless asked, --resume needs a run of the same kind, and train-vae's
    `keep_saved` rules: its run goes on with the saved settings, an empty dir starts afresh."""
    rl = OfflineRLConfig(dataset="d", out=str(tmp_path / "rl"))
    out = prepare_run_dir(rl.out, rl, resume=False, overwrite=False)
    assert out.is_dir()
    save_config(rl, out)
    with pytest.raises(CcrigError, match="exists and is not empty; pass --resume or --overwrite"):
        prepare_run_dir(rl.out, rl, resume=False, overwrite=False)
    with pytest.raises(CcrigError, match=r"different settings \(seed\)"):
        prepare_run_dir(rl.out, dataclasses.replace(rl, seed=1), resume=True, overwrite=False)
    with pytest.raises(CcrigError, match="nothing to resume"):
        prepare_run_dir(tmp_path / "absent", rl, resume=True, overwrite=False)
    vae = VAETrainConfig(dataset="d", out=str(out))
    with pytest.raises(CcrigError, match=f"cannot --resume {out}: it is a rl-run"):
        prepare_run_dir(out, vae, resume=True, overwrite=False, keep_saved=True)
    with pytest.raises(CcrigError, match="refusing to --overwrite"):
        prepare_run_dir(out, vae, resume=False, overwrite=True)
    assert (out / "config.json").is_file()  # refused: nothing deleted

    fresh = tmp_path / "vae"
    assert prepare_run_dir(fresh, vae, resume=True, overwrite=False, keep_saved=True).is_dir()
    save_config(dataclasses.replace(vae, z_dim=6, out=str(fresh)), fresh)
    other = dataclasses.replace(vae, seed=5, out=str(fresh))  # ignored: the saved run goes on
    assert prepare_run_dir(fresh, other, True, False, keep_saved=True) == fresh
    (tmp_path / "stray").mkdir()
    (tmp_path / "stray" / "notes.txt").write_text("mine")
    with pytest.raises(CcrigError, match="has no config.json; it is not a vae-run to --resume"):
        prepare_run_dir(tmp_path / "stray", vae, True, False, keep_saved=True)
    assert prepare_run_dir(fresh, vae, False, True, inputs=(tmp_path / "d",)) == fresh
    assert list(fresh.iterdir()) == []  # --overwrite of a vae run by a vae run: replaced
