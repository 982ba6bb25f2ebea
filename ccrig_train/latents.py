"""The observation space RL works in, per method, and the whole dataset mapped into it once.

- `ccrig`: zbar = [mu(s_t, s0), z_c(s0)] from a CC-VAE run (the last `context_dim` entries are z_c);
- `rig`:   mu(s_t) from a plain VAE run (no context);
- `oracle`: the true state `observation.state` (goals in state space; for the pusher the state
  [hand xy, puck xy] is exactly the env's goal space). The oracle needs goals that are the whole
  state (`check_oracle_goal`): an env whose goal is a slice of its state (FetchPush's object
  position) is refused before any work; its images still serve `ccrig` and `rig`.

`dataset_latents` encodes every frame in big batches and caches the result as .npy keyed by the
encoder's and the dataset's fingerprints (a retrained VAE or appended episodes miss the cache).
`Observer` maps single env observations and goal images into the same space, so evaluation and
finetuning encode exactly as training did.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from ccrig_data.columns import episode_spans
from ccrig_data.dataset import Dataset
from ccrig_data.errors import CcrigError
from ccrig_data.frames import load_frames, read_rows
from ccrig_data.io import cache_dir as default_cache_dir
from ccrig_data.io import read_json
from ccrig_data.schema import ACTION_KEY, CONTEXT_FRAME_KEY, STATE_KEY
from ccrig_train.configs import check_method

if TYPE_CHECKING:  # the encoder module loads the models; these only name its types
    import torch

    from ccrig_train.encoder import LatentEncoder

ENCODE_BATCH = 4096  # frames per encode call: bounds memory, large enough to amortise overhead


@dataclass
class DatasetLatents:
    """Every trajectory frame of a dataset in the method's space, sorted by (episode, frame);
    context frames are left out (their image is the s0 behind z_c)."""

    obs: np.ndarray  # (N, D) float32
    action: np.ndarray  # (N, A) float32: action taken at this frame (the last one has no successor)
    episode_index: np.ndarray  # (N,) int64
    frame_index: np.ndarray  # (N,) int64
    context_dim: int  # trailing entries of obs that are z_c (constant within an episode)
    rollout_goals: dict[int, np.ndarray] = field(default_factory=dict)  # episode -> goal (D,)
    online: set[int] = field(default_factory=set)  # on-policy episodes (those with a record)

    def episodes(self) -> list[tuple[int, slice]]:
        """(episode index, row slice) of each episode, in order."""
        starts, lengths = episode_spans(self.episode_index)
        return [
            (int(self.episode_index[s]), slice(s, s + n))
            for s, n in zip(starts, lengths, strict=True)
        ]


ORACLE_GOAL_RULE = (
    "the oracle needs goals that are the whole state (desired_goal the same size as state, "
    "achieved_goal == state); use --method ccrig or rig, whose goals are images "
    "(ccrig_data/envs/protocol.py)"
)


def check_oracle_goal(where: str, goal_dim: int | None, state_dim: int | None) -> None:
    """Refuse an oracle whose goals are not states (the policy's goal input is a state), in one
    line, before any work; unknown sizes (a dataset collected elsewhere) pass."""
    if goal_dim is not None and state_dim is not None and goal_dim != state_dim:
        raise CcrigError(
            f"--method oracle: {where} has {goal_dim}-D goals but {state_dim}-D states; "
            + ORACLE_GOAL_RULE
        )


def action_bounds(ds: Dataset, action_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """The action box: the env's, as collect recorded it; else from the dataset's stats
    (min/max); [-1, 1] when stats are missing."""
    collected = ds.collection
    box = (collected.action_low, collected.action_high) if collected else (None, None)
    recorded_low, recorded_high = box
    if (
        recorded_low is not None
        and recorded_high is not None
        and len(recorded_low) == len(recorded_high) == action_dim
    ):
        low, high = np.asarray(recorded_low, np.float32), np.asarray(recorded_high, np.float32)
        if np.isfinite(low).all() and np.isfinite(high).all():
            return low, high
    stats_path = ds.root / "meta" / "stats.json"
    stats = read_json(stats_path).get(ACTION_KEY, {}) if stats_path.is_file() else {}
    if "min" not in stats or "max" not in stats:
        return -np.ones(action_dim, np.float32), np.ones(action_dim, np.float32)
    low = np.asarray(stats["min"], np.float32).reshape(action_dim)
    high = np.asarray(stats["max"], np.float32).reshape(action_dim)
    # Random data in a box nearly always touches its bounds; widen to [-1, 1] when inside it so a
    # policy is not forbidden actions the data merely never sampled to the last digit.
    unit = (low >= -1.0) & (high <= 1.0)
    low, high = np.where(unit, -1.0, low), np.where(unit, 1.0, high)
    return low.astype(np.float32), high.astype(np.float32)


def encode_frames(
    encoder: LatentEncoder,
    ds: Dataset,
    vae_dir: Path | None = None,
    cache_dir: Path | None = None,
    progress: bool = False,
) -> np.ndarray:
    """zbar of every frame of the dataset (dataset order), from the cache when it is there."""
    if cache_dir is None:  # $CCRIG_CACHE/latents, else VAE_RUN/latents, else ~/.cache/ccrig/latents
        if vae_dir is not None and not os.environ.get("CCRIG_CACHE"):
            cache_dir = Path(vae_dir) / "latents"
        else:
            cache_dir = default_cache_dir("latents")
    path = Path(cache_dir) / f"{encoder.fingerprint}-{ds.fingerprint}.npy"
    if path.is_file():
        return np.load(path)
    frames = load_frames(ds, image_size=encoder.image_size, progress=progress)
    out = np.empty((len(frames), encoder.latent_dim), np.float32)
    with tqdm(total=len(frames), desc="encoding", unit="frame", disable=not progress) as bar:
        for start in range(0, len(frames), ENCODE_BATCH):
            rows = slice(start, min(start + ENCODE_BATCH, len(frames)))
            context = None
            if encoder.context_dim:
                context = read_rows(frames.images, frames.first_frame[rows])
            out[rows] = encoder.encode(read_rows(frames.images, rows), context).cpu().numpy()
            bar.update(rows.stop - rows.start)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npy")
    np.save(tmp, out)
    os.replace(tmp, path)
    return out


def _rollout_goals(
    records: dict[int, dict], method: str, dim: int, fingerprint: str | None
) -> dict[int, np.ndarray]:
    """Goals of on-policy episodes (meta/ccrig_episodes.jsonl) in this method's space: a latent
    goal only means something to the encoder whose fingerprint its record names."""
    goals = {}
    for episode, record in records.items():
        if method == "oracle" or record.get("encoder") == fingerprint:
            goal = record.get("goal_state" if method == "oracle" else "goal_latent")
            if goal is not None and len(goal) == dim:
                goals[int(episode)] = np.asarray(goal, np.float32)
    return goals


def dataset_latents(
    dataset: Dataset | str | Path,
    method: str,
    encoder: LatentEncoder | None = None,
    vae_dir: Path | None = None,
    cache_dir: Path | None = None,
    progress: bool = False,
) -> DatasetLatents:
    """Map a dataset into the method's observation space (see the module docstring)."""
    check_method(method, encoder)
    ds = Dataset.open(dataset)
    features = ds.features
    if ACTION_KEY not in features:
        raise CcrigError(f"{ds} has no {ACTION_KEY!r} feature; offline RL needs the actions")
    columns = ["episode_index", "frame_index", ACTION_KEY]
    if method == "oracle":
        if STATE_KEY not in features:
            raise CcrigError(
                f"--method oracle needs {STATE_KEY!r} in the dataset; {ds} has none "
                "(use --method ccrig or rig with a VAE)"
            )
        columns.append(STATE_KEY)
    if CONTEXT_FRAME_KEY in features:
        columns.append(CONTEXT_FRAME_KEY)
    cols = ds.checked_columns(columns)
    if encoder is None:  # the oracle: check_method refused every other method without one
        obs = cols[STATE_KEY].astype(np.float32).reshape(len(cols[ACTION_KEY]), -1)
        context_dim, fingerprint = 0, None
    else:
        obs = encode_frames(encoder, ds, vae_dir, cache_dir, progress)
        context_dim, fingerprint = encoder.context_dim, encoder.fingerprint
    episode = cols["episode_index"].astype(np.int64).reshape(-1)
    frame = cols["frame_index"].astype(np.int64).reshape(-1)
    order = np.lexsort((frame, episode))
    if CONTEXT_FRAME_KEY in cols:  # s0 only (already encoded into z_c): no transition leaves it
        order = order[~cols[CONTEXT_FRAME_KEY].reshape(-1)[order].astype(bool)]
    latents = DatasetLatents(
        obs=np.ascontiguousarray(obs[order]),
        action=cols[ACTION_KEY].astype(np.float32).reshape(len(episode), -1)[order],
        episode_index=episode[order],
        frame_index=frame[order],
        context_dim=context_dim,
        rollout_goals=_rollout_goals(ds.records, method, obs.shape[1], fingerprint),
        online=set(ds.records),
    )
    if fingerprint is not None:
        _use_recorded_latents(latents, ds.records, fingerprint)
    return latents


def _use_recorded_latents(
    latents: DatasetLatents, records: dict[int, dict], fingerprint: str
) -> None:
    """On-policy episodes keep the latents their rollout computed (recorded beside the episode
    by finetune, for the same encoder), not a re-encoding of their stored frames: one frame at a
    time and in bulk batches, the encoder differs in the last float bits, and a resumed finetune
    must see exactly the buffer an uninterrupted one had."""
    for episode, rows in latents.episodes():
        record = records.get(episode, {})
        if record.get("encoder") == fingerprint and record.get("latents") is not None:
            recorded = np.asarray(record["latents"], np.float32)
            if recorded.shape == latents.obs[rows].shape:
                latents.obs[rows] = recorded


class Observer:
    """Env observations, goal states and goal images -> the method's space, for one episode or a
    batch of episodes stepped together (`ccrig`: after `reset(s0)` / `reset_batch(s0s)` with
    each episode's context image). The batch methods take and return one row per episode."""

    def __init__(self, method: str, encoder: LatentEncoder | None = None) -> None:
        check_method(method, encoder)
        self.method = method
        self.encoder = encoder
        self._z_c: torch.Tensor | None = None  # each episode's z_c = e0(s0), encoded at reset

    def reset(self, context_image: np.ndarray) -> None:
        """Start an episode: encode its s0 (the image at reset) once for every step that follows."""
        self.reset_batch(np.asarray(context_image)[None])

    def reset_batch(self, context_images: np.ndarray) -> None:
        """Start one episode per row of (N, H, W, 3) s0 images."""
        if self.encoder is not None and self.encoder.context_dim:
            self._z_c = self.encoder.context(np.asarray(context_images, np.uint8))

    def _points(
        self, images: np.ndarray | None, states: np.ndarray | None, no_state: str
    ) -> np.ndarray:
        if self.encoder is None:  # the oracle (check_method)
            if states is None:
                raise CcrigError(no_state)
            states = np.asarray(states, np.float32)
            return states.reshape(len(states), -1)
        if self.encoder.context_dim and self._z_c is None:
            raise CcrigError("Observer.reset(s0) must be called before encoding with a CC-VAE")
        if images is None:
            raise CcrigError(f"a {self.method} policy acts on images; pass the image")
        return self.encoder.encode(np.asarray(images, np.uint8), z_c=self._z_c).cpu().numpy()

    def observe(self, image: np.ndarray | None, state: np.ndarray | None = None) -> np.ndarray:
        """One observation (H, W, 3) image / true state -> (D,) float32."""
        return self.observe_batch(_row(image), _row(state))[0]

    def observe_batch(self, images: np.ndarray | None, states: np.ndarray | None) -> np.ndarray:
        """(N, H, W, 3) images / (N, S) true states, one per episode -> (N, D) float32."""
        return self._points(
            images, states, "an oracle policy acts on the true state; pass the state"
        )

    def observe_envs(self, observations: Sequence[Mapping[str, np.ndarray]]) -> np.ndarray:
        """Env observations (`image`, `state`), one per episode -> (N, D) float32."""
        images = np.stack([o["image"] for o in observations])
        return self.observe_batch(images, np.stack([o["state"] for o in observations]))

    def goal(
        self, goal_image: np.ndarray | None, goal_state: np.ndarray | None = None
    ) -> np.ndarray:
        """The goal in the method's space: z_g = encode(goal image, s0), or the state (oracle)."""
        return self.goal_batch(_row(goal_image), _row(goal_state))[0]

    def goal_batch(
        self, goal_images: np.ndarray | None, goal_states: np.ndarray | None
    ) -> np.ndarray:
        """`goal` for each episode: (N, H, W, 3) goal images / (N, G) goal states -> (N, D)."""
        if self.method != "oracle" and goal_images is None:
            raise CcrigError(f"a {self.method} policy needs a goal image")
        return self._points(
            goal_images, goal_states, "an oracle policy needs the goal state, not a goal image"
        )


def _row(value: np.ndarray | None) -> np.ndarray | None:
    """One episode's value as a batch of one."""
    return None if value is None else np.asarray(value)[None]
