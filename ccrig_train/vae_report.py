"""`ccrig vae-report`: does the CC-VAE factor the context out? Linear probes and sample colours.

- Linear probes: ridge regression (lambda 1e-3 on standardised latents) fitted on 70% of the
  episodes, R^2 on the other 30% (averaged over target dims that vary). Targets: every
  `context.*` column (a small-integer column such as nav2d's wall id is one-hot encoded) and
  `observation.state` (true positions). Sources: z_t (= mu), z_c and zbar for a CC-VAE, the
  latent z for a VAE. The paper's claim: z_t carries positions but little colour; z_c carries
  colour. `state_probes` gives the state R^2 per dimension (pusher: hand vs puck position).
- Sample colour fidelity: for held-out contexts s0, decode 8 samples z_t ~ N(0, I) with z_c(s0)
  (VAE: prior samples). Object pixels are the chromatic ones, saturation max(RGB) - min(RGB) >
  0.2: the table, hand, walls and backgrounds of our envs are grey, black or white, the object
  is coloured. The error is the RGB distance (0..1 scale) between the mean object colour of a
  sample and of s0; `chance` is the same distance between two different episodes' s0.
- Reconstruction MSE (per pixel) of held-out frames, which is all that datasets without
  descriptors get.
- Temporal coherence, label-free (a real robot's data has no true positions): per held-out
  episode, the rank correlation between two frames' distance in time and their latents'
  (z_t; a VAE's z), averaged over episodes. A latent that folds the moving object's position
  puts frames far apart in time close together. Of nine nav2d CC-VAEs the highest value was
  the best policy's, but the rest it ranked only loosely (docs/reproduction.md, 9b): a
  diagnostic for data without positions, not a rule that picks the best seed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ccrig_data.dataset import Dataset
from ccrig_data.frames import load_frames, split_episodes
from ccrig_data.io import write_json
from ccrig_data.schema import CONTEXT_PREFIX, STATE_KEY
from ccrig_train.encoder import load_encoder
from ccrig_train.models import CCVAE

SATURATION = 0.2
MIN_OBJECT_PIXELS = 4
CHUNK = 4096


def ridge_r2_per_dim(
    x_train: np.ndarray,
    y_train: np.ndarray,
    x_test: np.ndarray,
    y_test: np.ndarray,
    lam: float = 1e-3,
) -> np.ndarray:
    """Held-out R^2 of a ridge probe for each target dim (NaN where the test set does not vary)."""
    mean, std = x_train.mean(0), x_train.std(0) + 1e-8
    a = np.c_[(x_train - mean) / std, np.ones(len(x_train))]
    b = np.c_[(x_test - mean) / std, np.ones(len(x_test))]
    w = np.linalg.solve(a.T @ a + lam * len(a) * np.eye(a.shape[1]), a.T @ y_train)
    ss_res = ((y_test - b @ w) ** 2).sum(0)
    ss_tot = ((y_test - y_test.mean(0)) ** 2).sum(0)
    varies = ss_tot > 1e-12
    return np.where(varies, 1 - ss_res / np.where(varies, ss_tot, 1.0), np.nan)


def ridge_r2(
    x_train: np.ndarray,
    y_train: np.ndarray,
    x_test: np.ndarray,
    y_test: np.ndarray,
    lam: float = 1e-3,
) -> float:
    """`ridge_r2_per_dim` averaged over the target dims that vary in the test set."""
    r2 = ridge_r2_per_dim(x_train, y_train, x_test, y_test, lam=lam)
    return float(np.nanmean(r2)) if np.isfinite(r2).any() else float("nan")


def _average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 0..n-1, ties sharing their mean rank (many frame pairs share a time gap)."""
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    ends = np.cumsum(counts)
    return ((ends - counts + ends - 1) / 2.0)[inverse]


def temporal_coherence(
    latents: np.ndarray, episode_index: np.ndarray, frame_index: np.ndarray
) -> float:
    """Mean over episodes of Spearman's rho between two frames' time gap and their latents'
    distance, over all frame pairs of the episode; episodes whose latent never moves count not."""
    rhos = []
    for episode in np.unique(episode_index):
        mine = episode_index == episode
        z, t = latents[mine], frame_index[mine]
        i, j = np.triu_indices(len(z), 1)
        distance = np.linalg.norm(z[i] - z[j], axis=1)
        if len(distance) < 2 or np.ptp(distance) == 0:
            continue
        gap = _average_ranks(np.abs(t[j] - t[i]))
        rhos.append(np.corrcoef(gap, _average_ranks(distance))[0, 1])
    return float(np.mean(rhos)) if rhos else float("nan")


def _targets(ds: Dataset) -> dict[str, np.ndarray]:
    names = [k for k in ds.features if k.startswith(CONTEXT_PREFIX)]
    names += [STATE_KEY] if STATE_KEY in ds.features else []
    if not names:
        return {}
    out = {}
    for name, values in ds.columns(names).items():
        values = values.astype(np.float64).reshape(len(values), -1)
        ids = np.unique(values)
        if values.shape[1] == 1 and len(ids) <= 32 and np.allclose(ids, ids.round()):
            values = (values == ids[None, :]).astype(np.float64)  # categorical: one-hot
        out[name] = values
    return out


def _object_colours(images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean colour of each image's chromatic pixels, and whether it has enough of them."""
    x = images.astype(np.float64) / 255
    mask = (x.max(-1) - x.min(-1)) > SATURATION
    count = mask.sum((1, 2))
    colour = (x * mask[..., None]).sum((1, 2)) / np.maximum(count, 1)[:, None]
    return colour, count >= MIN_OBJECT_PIXELS


def _colour_fidelity(encoder, frames, episodes: np.ndarray, seed: int) -> dict[str, float]:
    contexts = np.unique(frames.first_frame[np.isin(frames.episode_index, episodes)])[:32]
    c0, ok0 = _object_colours(frames.images[contexts])
    contexts, c0 = contexts[ok0], c0[ok0]
    if len(contexts) < 2:
        return {}
    n = 8
    gen = torch.Generator(encoder.device).manual_seed(seed)
    z_t = torch.randn(len(contexts) * n, encoder.z_dim, device=encoder.device, generator=gen)
    if encoder.kind == "ccvae":
        z_c = encoder.encode(frames.images[contexts], frames.images[contexts])[:, encoder.z_dim :]
        z_t = torch.cat([z_t, z_c.repeat_interleave(n, dim=0)], dim=1)
    colours, ok = _object_colours(encoder.decode(z_t))
    target = np.repeat(c0, n, axis=0)
    err = np.linalg.norm(colours - target, axis=1)
    chance = np.linalg.norm(c0 - np.roll(c0, 1, axis=0), axis=1)
    return {
        "colour_error": float(err[ok].mean()) if ok.any() else float("nan"),
        "chance_colour_error": float(chance.mean()),
        "object_visible": float(ok.mean()),
        "contexts": int(len(contexts)),
        "samples_per_context": n,
    }


def vae_report(
    run_dir: str | Path, dataset: str | Path, device: str = "auto", seed: int = 0
) -> dict:
    """Compute the report, write RUN_DIR/report.json and return it."""
    run_dir = Path(run_dir)
    encoder = load_encoder(run_dir, device)
    ds = Dataset.open(dataset)
    frames = load_frames(ds, encoder.config.image_key, encoder.image_size)
    parts, mse, mse0 = [], [], []
    for i in range(0, len(frames), CHUNK):
        s_t = frames.images[i : i + CHUNK]
        s0 = frames.images[frames.first_frame[i : i + CHUNK]]
        zbar = encoder.encode(s_t, s0)
        parts.append(zbar.cpu().numpy().astype(np.float64))
        recon = encoder.decode(zbar).astype(np.float64)
        mse.append((((recon - s_t) / 255) ** 2).mean((1, 2, 3)))
        if isinstance(encoder.model, CCVAE):
            with torch.no_grad():
                recon0 = encoder.model.context_decoder(zbar[:, encoder.z_dim :]).permute(0, 2, 3, 1)
            mse0.append(((recon0.cpu().numpy() - s0 / 255.0) ** 2).mean((1, 2, 3)))
    latents = np.concatenate(parts)
    train_eps, test_eps = split_episodes(frames.episode_index, 0.3, seed)
    train, test = np.isin(frames.episode_index, train_eps), np.isin(frames.episode_index, test_eps)
    report: dict = {
        "run": str(run_dir),
        "dataset": str(ds),
        "kind": encoder.kind,
        "frames": len(frames),
        "probe_episodes": {"train": int(len(train_eps)), "test": int(len(test_eps))},
        "reconstruction": {"mse": float(np.concatenate(mse)[test].mean())},
    }
    if mse0:
        report["reconstruction"]["mse_context"] = float(np.concatenate(mse0)[test].mean())
    z = encoder.z_dim
    sources = {"z": latents}
    if encoder.kind == "ccvae":
        sources = {"z_t": latents[:, :z], "z_c": latents[:, z:], "zbar": latents}
    moving = "z_t" if encoder.kind == "ccvae" else "z"
    report["temporal_coherence"] = {
        moving: temporal_coherence(
            sources[moving][test], frames.episode_index[test], frames.frame_index[test]
        )
    }
    targets = _targets(ds)
    if targets and len(test_eps):
        report["probes"] = {
            name: {s: ridge_r2(x[train], y[train], x[test], y[test]) for s, x in sources.items()}
            for name, y in targets.items()
        }
        names = ds.features.get(STATE_KEY, {}).get("names")
        if STATE_KEY in targets and names and len(names) == targets[STATE_KEY].shape[1]:
            y = targets[STATE_KEY]
            report["state_probes"] = {}  # which positions each latent holds (hand vs object)
            for s, x in sources.items():
                r2 = ridge_r2_per_dim(x[train], y[train], x[test], y[test])
                report["state_probes"][s] = dict(zip(names, r2, strict=True))
        report["colour_fidelity"] = _colour_fidelity(encoder, frames, test_eps, seed)
    write_json(run_dir / "report.json", report)
    return report


def format_report(report: dict) -> str:
    """The report as a small text table."""
    rec = report["reconstruction"].items()
    lines = [
        f"{report['kind']} run {report['run']} on {report['dataset']} ({report['frames']} frames)",
        "reconstruction MSE (held-out): " + ", ".join(f"{k} {v:.5f}" for k, v in rec),
    ]
    for source, rho in report.get("temporal_coherence", {}).items():
        lines.append(f"temporal coherence of {source} (label-free, rank correlation): {rho:.3f}")
    if "probes" in report:
        sources = list(next(iter(report["probes"].values())))
        lines.append(f"{'linear probe R^2':<24}" + "".join(f"{s:>9}" for s in sources))
        for name, row in report["probes"].items():
            lines.append(f"{name:<24}" + "".join(f"{row[s]:>9.3f}" for s in sources))
    for source, row in report.get("state_probes", {}).items():
        per_dim = ", ".join(f"{k} {v:.3f}" for k, v in row.items())
        lines.append(f"state R^2 per dim, {source}: {per_dim}")
    fid = report.get("colour_fidelity")
    if fid:
        lines.append(
            f"sample colour error {fid['colour_error']:.3f} (chance {fid['chance_colour_error']:.3f}), "
            f"object visible in {fid['object_visible']:.0%} of {fid['contexts']}x"
            f"{fid['samples_per_context']} samples"
        )
    return "\n".join(lines)
