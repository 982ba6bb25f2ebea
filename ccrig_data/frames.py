"""Bulk image decoding into a memory-mapped uint8 cache, and the (s0, s_t) pair index.

Training a conv VAE reads every frame hundreds of times; decoding PNGs (or video) per sample
through `LeRobotDataset.__getitem__` would cost far more than the model. So the images of a
dataset are decoded once, straight from the data parquet files (or the mp4 files for video
features), resized to the model size, and streamed into an `np.memmap` file under the cache
directory (`$CCRIG_CACHE` or `~/.cache/ccrig/frames`). The file name carries the dataset
fingerprint, image key and size; it is written under a temporary name and renamed when complete,
so an interrupted decode never leaves a cache that looks valid. Datasets larger than RAM work:
nothing but one chunk of images is held in memory while decoding, and training reads the memmap.
"""

from __future__ import annotations

import hashlib
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ccrig_data.dataset import check_version, data_files, read_columns, recover, resolve_root
from ccrig_data.errors import CcrigError

CHUNK = 1024  # rows decoded per batch: bounds memory while streaming into the memmap
INDEX_COLUMNS = ["episode_index", "frame_index", "index"]


@dataclass
class Frames:
    """Every frame of a dataset as uint8 images plus the episode structure needed for pairs."""

    root: Path
    image_key: str
    images: np.ndarray  # (N, S, S, 3) uint8, memory-mapped, dataset frame order, resized to S
    episode_index: np.ndarray  # (N,) int64
    frame_index: np.ndarray  # (N,) int64
    first_frame: np.ndarray  # (N,) int64: row of this frame's episode's first frame (s0)

    def __len__(self) -> int:
        return len(self.images)


def pick_image_key(features: dict, image_key: str | None) -> str:
    """The requested image key, or the dataset's only image/video feature; else name candidates."""
    candidates = [k for k, f in features.items() if f.get("dtype") in ("image", "video")]
    if image_key is not None:
        if image_key in candidates:
            return image_key
        raise CcrigError(
            f"image key {image_key!r} is not an image/video feature of this dataset; "
            f"candidates: {', '.join(candidates) or 'none'}"
        )
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        raise CcrigError("the dataset has no image or video feature; a VAE needs images")
    raise CcrigError(
        f"the dataset has several image features; pick one with --image-key: {', '.join(candidates)}"
    )


def dataset_fingerprint(root: Path) -> str:
    """A short hash of info.json and the names, sizes and mtimes of the data and video files.

    Appending episodes rewrites info.json and adds or grows files, so the cache is invalidated.
    """
    root = Path(root)
    h = hashlib.sha256((root / "meta" / "info.json").read_bytes())
    for sub in ("data", "videos"):
        for path in sorted((root / sub).rglob("*")) if (root / sub).is_dir() else []:
            if path.is_file():
                st = path.stat()
                h.update(f"{path.relative_to(root)}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:16]


def resize_images(images: np.ndarray, size: int) -> np.ndarray:
    """Resize (N, H, W, 3) uint8 to (N, size, size, 3); area filter when shrinking.

    The encoder uses this too, so env images at eval time are resized exactly like the data.
    """
    if images.shape[1:3] == (size, size):
        return images
    interp = cv2.INTER_AREA if images.shape[1] > size else cv2.INTER_LINEAR
    return np.stack([cv2.resize(im, (size, size), interpolation=interp) for im in images])


def _default_cache_dir() -> Path:
    return Path(os.environ.get("CCRIG_CACHE", Path.home() / ".cache" / "ccrig" / "frames"))


def _decode_png(data: bytes, size: int) -> np.ndarray:
    rgb = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB)  # no BGR->RGB pass
    if rgb is None:
        raise CcrigError("an image in the dataset could not be decoded; the file may be corrupt")
    return rgb if rgb.shape[:2] == (size, size) else resize_images(rgb[None], size)[0]


def _decode_into(blobs: list[bytes], out: np.ndarray, size: int) -> None:
    for i, data in enumerate(blobs):
        out[i] = _decode_png(data, size)


def _decode_image_feature(
    root: Path, key: str, out: np.ndarray, pool: ThreadPoolExecutor, threads: int, bar
) -> dict[str, np.ndarray]:
    """Decode the PNG column into `out`; the index columns come along in the same pass."""
    import pyarrow.parquet as pq

    size = out.shape[1]
    row = 0
    parts: dict[str, list[np.ndarray]] = {c: [] for c in INDEX_COLUMNS}
    for path in data_files(root):
        reader = pq.ParquetFile(path)
        for batch in reader.iter_batches(batch_size=CHUNK, columns=[key, *INDEX_COLUMNS]):
            for c in INDEX_COLUMNS:
                parts[c].append(batch.column(c).to_numpy())
            col = batch.column(key)
            blobs = col.field("bytes").to_pylist()
            if col.field("bytes").null_count:  # images stored as paths next to the data
                paths = col.field("path").to_pylist()
                blobs = [
                    b if b is not None else (root / p).read_bytes()
                    for b, p in zip(blobs, paths, strict=True)
                ]
            step = -(-len(blobs) // threads)  # one slice per thread: no per-image futures
            chunk = np.empty((len(blobs), size, size, 3), np.uint8)
            parts_in = [
                (blobs[i : i + step], chunk[i : i + step]) for i in range(0, len(blobs), step)
            ]
            list(pool.map(lambda part: _decode_into(*part, size), parts_in))  # noqa: B023 (waited for here)
            out[row : row + len(blobs)] = chunk  # one write per chunk into the memmap
            row += len(blobs)
            bar.update(len(blobs))
    if row != len(out):
        raise CcrigError(f"{root}: read {row} images but info.json lists {len(out)} frames")
    return {c: np.concatenate(v) for c, v in parts.items()}


def _decode_video_feature(
    root: Path, key: str, info: dict, index: np.ndarray, out: np.ndarray, bar
) -> None:
    """Decode each mp4 once, in order, placing frames by their timestamp within each episode."""
    import av
    import pyarrow.parquet as pq

    fps = info["fps"]
    size = out.shape[1]
    cols = [
        "episode_index",
        "length",
        "dataset_from_index",
        f"videos/{key}/chunk_index",
        f"videos/{key}/file_index",
        f"videos/{key}/from_timestamp",
    ]
    episodes = [
        pq.read_table(p, columns=cols).to_pydict()
        for p in sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    ]
    meta = {c: np.concatenate([np.asarray(e[c]) for e in episodes]) for c in cols}
    row_of = np.full(index.max() + 1, -1, np.int64)
    row_of[index] = np.arange(len(index))
    filled = np.zeros(len(out), bool)
    files = sorted(set(zip(meta[cols[3]].tolist(), meta[cols[4]].tolist(), strict=True)))
    for chunk, file in files:
        sel = np.flatnonzero((meta[cols[3]] == chunk) & (meta[cols[4]] == file))
        sel = sel[np.argsort(meta[cols[5]][sel])]
        starts, lengths = meta[cols[5]][sel], meta["length"][sel]
        first_rows = meta["dataset_from_index"][sel]
        rel = info["video_path"].format(video_key=key, chunk_index=chunk, file_index=file)
        with av.open(str(root / rel)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            for frame in container.decode(stream):
                t = float(frame.pts * stream.time_base)
                e = int(np.searchsorted(starts, t + 0.5 / fps, side="right")) - 1
                local = int(round((t - starts[e]) * fps)) if e >= 0 else -1
                if 0 <= local < lengths[e]:
                    r = row_of[first_rows[e] + local]
                    out[r] = resize_images(frame.to_ndarray(format="rgb24")[None], size)[0]
                    filled[r] = True
                    bar.update(1)
    if not filled.all():
        raise CcrigError(
            f"{root}: {int((~filled).sum())} frames of {key!r} missing from the videos"
        )


def _first_frames(episode_index: np.ndarray, frame_index: np.ndarray) -> np.ndarray:
    """For every row, the row of the lowest frame_index of the same episode."""
    order = np.lexsort((frame_index, episode_index))
    ep_sorted = episode_index[order]
    starts = np.r_[0, np.flatnonzero(np.diff(ep_sorted)) + 1]
    first = np.empty(len(order), np.int64)
    first[order] = np.repeat(order[starts], np.diff(np.r_[starts, len(order)]))
    return first


def load_frames(
    dataset: str | Path,
    image_key: str | None = None,
    image_size: int = 48,
    cache_dir: Path | None = None,
    progress: bool = False,
) -> Frames:
    """Open a v3.0 dataset's images as a memory-mapped uint8 array, decoding on first use."""
    from tqdm import tqdm

    root = resolve_root(dataset)
    recover(root)
    info = check_version(root)
    key = pick_image_key(info["features"], image_key)
    n = int(info["total_frames"])
    cache_dir = Path(cache_dir) if cache_dir is not None else _default_cache_dir()
    cache_dir.mkdir(parents=True, exist_ok=True)
    safe_key = key.replace("/", "_")
    path = cache_dir / f"{dataset_fingerprint(root)}-{safe_key}-{image_size}.npy"
    index_path = path.with_suffix(".index.npz")
    shape = (n, image_size, image_size, 3)
    if not (path.is_file() and index_path.is_file()):
        pid = os.getpid()
        tmp = path.with_name(f".{path.name}.{pid}.tmp")
        tmp_index = index_path.with_name(f".{index_path.stem}.{pid}.tmp.npz")
        out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=shape)
        try:
            with tqdm(total=n, desc=f"decoding {key}", unit="frame", disable=not progress) as bar:
                if info["features"][key]["dtype"] == "video":
                    cols = read_columns(root, INDEX_COLUMNS)
                    index = cols["index"].astype(np.int64).reshape(-1)
                    _decode_video_feature(root, key, info, index, out, bar)
                else:
                    threads = os.cpu_count() or 1
                    with ThreadPoolExecutor(threads) as pool:
                        cols = _decode_image_feature(root, key, out, pool, threads, bar)
            out.flush()
            del out
            np.savez(tmp_index, **cols)
            os.replace(tmp_index, index_path)  # the images last: their presence marks completion
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
            tmp_index.unlink(missing_ok=True)
    images = np.load(path, mmap_mode="r")
    if images.shape != shape:
        raise CcrigError(
            f"frame cache {path} has shape {images.shape}, expected {shape}; delete it"
        )
    with np.load(index_path) as cols:
        episode_index = cols["episode_index"].astype(np.int64).reshape(-1)
        frame_index = cols["frame_index"].astype(np.int64).reshape(-1)
    return Frames(
        root, key, images, episode_index, frame_index, _first_frames(episode_index, frame_index)
    )


def split_episodes(
    episodes: np.ndarray, val_fraction: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Seeded split of unique episode ids into (train, val); val gets at least one when possible."""
    unique = np.unique(episodes)
    perm = np.random.default_rng(seed).permutation(unique)
    n_val = (
        min(max(1, round(val_fraction * len(unique))), len(unique) - 1) if len(unique) > 1 else 0
    )
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def pair_rows(frames: Frames, episodes: np.ndarray) -> np.ndarray:
    """Rows usable as s_t: frames of `episodes` whose episode has at least 2 frames.

    The matching s0 row is `frames.first_frame[row]`, so a pair never crosses an episode.
    """
    ids, counts = np.unique(frames.episode_index, return_counts=True)
    usable = np.isin(ids, episodes) & (counts >= 2)
    return np.flatnonzero(np.isin(frames.episode_index, ids[usable]))
