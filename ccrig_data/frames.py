"""Bulk image decoding into a memory-mapped uint8 cache, and the (s0, s_t) pair index.

Training a conv VAE reads every frame hundreds of times, and decoding PNGs (or video) per sample
through `LeRobotDataset.__getitem__` would cost far more than the model. So the images are
decoded once, straight from the data parquet files (or the mp4s of video features), resized to the
model size, into a `.npy` file under `$CCRIG_CACHE/frames` (or `~/.cache/ccrig/frames`) that
training reads memory-mapped; its name carries the dataset fingerprint, image key and size. It is
written under a temporary name and renamed when complete, so an interrupted decode (Ctrl-C,
kill -9) never leaves a cache that looks valid; it is not fsynced (after a power loss, delete it).
Decoding holds one chunk of images per thread in memory, so datasets larger than RAM work.
"""

from __future__ import annotations

import functools
import os
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import av
import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch
from tqdm import tqdm

from ccrig_data.columns import data_files, episode_spans
from ccrig_data.dataset import Dataset
from ccrig_data.errors import CcrigError
from ccrig_data.io import RESTORE_DATASET
from ccrig_data.io import cache_dir as default_cache_dir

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


def resize_images(images: np.ndarray, size: int) -> np.ndarray:
    """Resize (N, H, W, 3) uint8 to (N, size, size, 3); area filter when shrinking. The encoder
    uses this too, so env images at eval time are resized exactly like the data."""
    if images.shape[1:3] == (size, size):
        return images
    interp = cv2.INTER_AREA if images.shape[1] > size else cv2.INTER_LINEAR
    return np.stack([cv2.resize(im, (size, size), interpolation=interp) for im in images])


@functools.cache
def _decode_run():
    """TorchScript loop over torchvision's image decoders: `(data, offsets, out, start)`.

    Decodes image i = data[offsets[i]:offsets[i + 1]] (PNG, JPEG, ...; grey, palette and 16-bit
    become 8-bit RGB, as with cv2.imdecode) into out[i] for i >= start; returns `(i, image)` at
    the first image of another size than out's frames, else `(len(out), empty)`. The loop runs in
    C++ with the GIL released, so decode threads scale: 1.39x a threaded cv2.imdecode loop on
    bench/vae.py's 48x48 PNGs (median 28.5k -> 39.5k frames/s, 10 alternating rounds).
    torch.jit.script is deprecated as of torch 2.11 but in every torch lerobot 0.6.1 accepts.
    torchvision is imported here, on the first decode: its import pulls in torch's compiler
    (~1 s), which a command reading cached frames never needs.
    """
    from torchvision.io import ImageReadMode, decode_image

    def decode_run(
        data: torch.Tensor, offsets: list[int], out: torch.Tensor, start: int
    ) -> tuple[int, torch.Tensor]:
        for i in range(start, len(offsets) - 1):
            img = decode_image(data[offsets[i] : offsets[i + 1]], ImageReadMode.RGB)
            img = img.permute(1, 2, 0)
            if img.dtype != torch.uint8:  # 16-bit: keep the high byte
                img = (img.to(torch.int32) >> 8).to(torch.uint8)
            if img.shape != out.shape[1:]:
                return i, img
            out[i].copy_(img)
        return len(offsets) - 1, torch.empty(0, dtype=torch.uint8)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return torch.jit.script(decode_run)


def _decode_into(data: np.ndarray, offsets: np.ndarray, out: np.ndarray, where: str) -> None:
    """Decode image i = data[offsets[i]:offsets[i + 1]] into out[i], resized to out's size
    (`where`: the images' file and frames, for the message when one is not an image)."""
    low = int(offsets[0])
    blob = torch.from_numpy(data[low : int(offsets[-1])].copy())  # writable: torch warns if not
    bounds = (offsets - low).tolist()
    out_t, size = torch.from_numpy(out), out.shape[1]
    i = 0
    while i < len(out):
        try:
            i, other = _decode_run()(blob, bounds, out_t, i)
        except RuntimeError:
            raise CcrigError(
                f"an image of {where} could not be decoded (not an image file); {RESTORE_DATASET}"
            ) from None
        if i < len(out):  # stored at another size than the model's: resize this one
            out[i] = resize_images(np.ascontiguousarray(other.numpy())[None], size)[0]
            i += 1


def _png_buffer(col, root: Path, where: str) -> tuple[np.ndarray, np.ndarray]:
    """The PNG bytes of an image struct column as one uint8 buffer plus offsets, zero-copy; rows
    stored as paths next to the data (no embedded bytes) are read from disk instead; a row with
    neither is refused, naming `where` (its file and frames)."""
    blobs, paths = pc.struct_field(col, "bytes"), pc.struct_field(col, "path")
    if blobs.null_count:
        rows = list(zip(blobs.to_pylist(), paths.to_pylist(), strict=True))
        if any(b is None and p is None for b, p in rows):
            raise CcrigError(f"an image of {where} is empty (no bytes, no path); {RESTORE_DATASET}")
        blobs = pa.array(
            [b if b is not None else (root / p).read_bytes() for b, p in rows], pa.large_binary()
        )
    kind = np.int64 if pa.types.is_large_binary(blobs.type) else np.int32
    _, offsets_buf, data_buf = blobs.buffers()
    offsets = np.frombuffer(offsets_buf, kind, len(blobs) + 1, blobs.offset * kind().itemsize)
    return np.frombuffer(data_buf, np.uint8), offsets


def _row_group_tasks(files: list[Path]) -> tuple[list[tuple[Path, list[int], int]], int]:
    """The data files as (file, row groups, first row) tasks of about CHUNK rows, and the row count.

    Row counts come from the parquet footers, so every task knows where its rows go before
    anything is decoded, and the tasks can run in any order, in parallel.
    """
    tasks, row = [], 0
    for path in files:
        meta = pq.ParquetFile(path).metadata
        group, start = [], row
        for rg in range(meta.num_row_groups):
            group.append(rg)
            row += meta.row_group(rg).num_rows
            if row - start >= CHUNK or rg == meta.num_row_groups - 1:
                tasks.append((path, group, start))
                group, start = [], row
    return tasks, row


def _write_all(fd: int, data: np.ndarray, offset: int) -> None:
    """pwrite the whole C-contiguous array at `offset` (pwrite may write less than asked)."""
    view = memoryview(data).cast("B")
    while view:
        written = os.pwrite(fd, view, offset)
        view, offset = view[written:], offset + written


def read_rows(images: np.ndarray, rows: slice | np.ndarray) -> np.ndarray:
    """`images[rows]` as a fresh array; from a memory-mapped cache with pread, not through the map.

    A pass over the whole cache through the map leaves every page of it resident in the process
    (encoding 1M frames peaked at 7.74 GB RSS, the whole cache); read this way, only the chunk is.
    Even a few rows per episode through the map (the s0 of each) made the kernel map ~all of it.
    """
    if not isinstance(images, np.memmap) or images.filename is None:  # None: no file behind it
        return np.array(images[rows])
    if isinstance(rows, slice):
        starts, counts, inverse = [rows.start], [rows.stop - rows.start], None
    else:
        unique, inverse = np.unique(rows, return_inverse=True)
        starts, counts = unique.tolist(), [1] * len(unique)
    out = np.empty((sum(counts), *images.shape[1:]), images.dtype)
    row_bytes = out[0].nbytes if len(out) else 0
    with open(images.filename, "rb") as f:
        at = 0
        for start, count in zip(starts, counts, strict=True):
            view = memoryview(out[at : at + count]).cast("B")
            offset = images.offset + start * row_bytes
            while view:
                read = os.preadv(f.fileno(), [view], offset)
                view, offset = view[read:], offset + read
            at += count
    return out if inverse is None else out[inverse.reshape(-1)]


def _decode_image_feature(
    root: Path, key: str, target: Path, data_offset: int, shape: tuple, bar
) -> dict[str, np.ndarray]:
    """Decode the PNG column into the .npy file `target`; the index columns come in the same pass.

    Each thread decodes whole tasks (pyarrow and the decoder release the GIL) into its own reused
    buffer and `pwrite`s it at the rows' place in the file: a fresh memmap costs a page fault per
    4 KiB plus an msync (10k 48x48 frames, 20 rounds: median 23.7k frames/s, pwrite 24.7k).
    """
    tasks, total = _row_group_tasks(data_files(root))
    if total != shape[0]:
        raise CcrigError(f"{root}: the data files hold {total} rows but info.json lists {shape[0]}")
    frame_bytes = int(np.prod(shape[1:]))
    buffers = threading.local()

    def run(task: tuple[Path, list[int], int]) -> list[dict[str, np.ndarray]]:
        path, groups, row = task
        if not hasattr(buffers, "images"):
            buffers.images = np.empty((CHUNK, *shape[1:]), np.uint8)
        parts = []
        batches = pq.ParquetFile(path).iter_batches(CHUNK, groups, columns=[key, *INDEX_COLUMNS])
        for batch in batches:
            frames = batch.column("index")
            where = f"{path} (frames {frames[0]} to {frames[-1]})"
            data, offsets = _png_buffer(batch.column(key), root, where)
            images = buffers.images[: batch.num_rows]
            _decode_into(data, offsets, images, where)
            _write_all(fd, images, data_offset + row * frame_bytes)
            parts.append({c: batch.column(c).to_numpy() for c in INDEX_COLUMNS})
            row += batch.num_rows
            bar.update(batch.num_rows)
        return parts

    _decode_run()  # compiled once, here: threads must not race to compile it
    fd = os.open(target, os.O_WRONLY)
    try:
        with ThreadPoolExecutor(os.cpu_count() or 1) as pool:
            parts = [p for task_parts in pool.map(run, tasks) for p in task_parts]
    finally:
        os.close(fd)
    return {c: np.concatenate([p[c] for p in parts]) for c in INDEX_COLUMNS}


def _decode_video_feature(
    root: Path, key: str, info: dict, index: np.ndarray, out: np.ndarray, bar
) -> None:
    """Decode each mp4 once, in order, placing frames by their timestamp within each episode."""
    fps, size = info["fps"], out.shape[1]
    video_cols = [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp")]
    cols = ["length", "dataset_from_index", *video_cols]
    paths = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    tables = [pq.read_table(p, columns=cols) for p in paths]
    length, from_index, chunk_of, file_of, start_of = (
        np.concatenate([np.asarray(t[c]) for t in tables]) for c in cols
    )
    row_of = np.full(index.max() + 1, -1, np.int64)
    row_of[index] = np.arange(len(index))
    filled = np.zeros(len(out), bool)
    for chunk, file in sorted(set(zip(chunk_of.tolist(), file_of.tolist(), strict=True))):
        sel = np.flatnonzero((chunk_of == chunk) & (file_of == file))
        sel = sel[np.argsort(start_of[sel])]
        starts, lengths, first_rows = start_of[sel], length[sel], from_index[sel]
        rel = info["video_path"].format(video_key=key, chunk_index=chunk, file_index=file)
        with av.open(str(root / rel)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            time_base = stream.time_base
            assert time_base is not None  # a stream lerobot encoded has one, and pts on each frame
            for frame in container.decode(stream):
                assert frame.pts is not None
                t = float(frame.pts * time_base)
                e = int(np.searchsorted(starts, t + 0.5 / fps, side="right")) - 1
                local = int(round((t - starts[e]) * fps)) if e >= 0 else -1
                if 0 <= local < lengths[e]:
                    r = row_of[first_rows[e] + local]
                    out[r] = resize_images(frame.to_ndarray(format="rgb24")[None], size)[0]
                    filled[r] = True
                    bar.update(1)
    missing = int((~filled).sum())
    if missing:
        raise CcrigError(f"{root}: {missing} frames of {key!r} missing from the videos")


def _first_frames(episode_index: np.ndarray, frame_index: np.ndarray) -> np.ndarray:
    """For every row, the row of the lowest frame_index of the same episode."""
    order = np.lexsort((frame_index, episode_index))
    starts, lengths = episode_spans(episode_index[order])
    first = np.empty(len(order), np.int64)
    first[order] = np.repeat(order[starts], lengths)
    return first


def load_frames(
    dataset: Dataset | str | Path,
    image_key: str | None = None,
    image_size: int = 48,
    cache_dir: Path | None = None,
    progress: bool = False,
) -> Frames:
    """Open a v3.0 dataset's images as a memory-mapped uint8 array, decoding on first use."""
    ds = Dataset.open(dataset)
    root, info = ds.root, ds.info
    key = pick_image_key(info["features"], image_key)
    n = int(info["total_frames"])
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir("frames")
    cache_dir.mkdir(parents=True, exist_ok=True)
    path = cache_dir / f"{ds.fingerprint}-{key.replace('/', '_')}-{image_size}.npy"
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
                    cols = ds.columns(INDEX_COLUMNS)
                    index = cols["index"].astype(np.int64).reshape(-1)
                    _decode_video_feature(root, key, info, index, out, bar)
                    del out
                else:  # only the header and the file's size come from the memmap
                    offset = out.offset
                    del out
                    cols = _decode_image_feature(root, key, tmp, offset, shape, bar)
            # numpy's stub: a **dict might name savez's allow_pickle; these keys are columns
            np.savez(tmp_index, **cols)  # type: ignore[arg-type]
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
    n = len(unique)
    n_val = min(max(1, round(val_fraction * n)), n - 1) if n > 1 else 0
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


@dataclass(frozen=True)
class EpisodeOrder:
    """The frames sorted by (episode, frame_index), however the dataset stores them: each frame's
    neighbour and other frames of its episode, the pairs a slowness term compares."""

    order: np.ndarray  # rows sorted by episode, then frame_index
    place: np.ndarray  # each row's position in `order`
    start: np.ndarray  # each row's episode's first position in `order`
    count: np.ndarray  # each row's episode's number of frames

    @classmethod
    def of(cls, frames: Frames) -> EpisodeOrder:
        order = np.lexsort((frames.frame_index, frames.episode_index))
        place = np.empty_like(order)
        place[order] = np.arange(len(order))
        _, first, inverse, counts = np.unique(
            frames.episode_index[order], return_index=True, return_inverse=True, return_counts=True
        )
        return cls(order, place, first[inverse][place], counts[inverse][place])

    def neighbour(self, rows: np.ndarray) -> np.ndarray:
        """Each row's next frame (its previous one for an episode's last frame; itself alone)."""
        at, start = self.place[rows], self.start[rows]
        last = at == start + self.count[rows] - 1
        return self.order[np.where(last, np.maximum(at - 1, start), at + 1)]

    def same_episode(self, rows: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """A random frame of each row's episode (the row itself among them)."""
        return self.order[self.start[rows] + rng.integers(0, self.count[rows])]


def pair_rows(frames: Frames, episodes: np.ndarray) -> np.ndarray:
    """Rows usable as s_t: frames of `episodes` whose episode has at least 2 frames. The matching
    s0 row is `frames.first_frame[row]`, so a pair never crosses an episode."""
    ids, counts = np.unique(frames.episode_index, return_counts=True)
    usable = np.isin(ids, episodes) & (counts >= 2)
    return np.flatnonzero(np.isin(frames.episode_index, ids[usable]))
