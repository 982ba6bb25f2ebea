"""`ccrig info`: a summary of any LeRobot v3 dataset, read from its metadata and columns only."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from ccrig_data.dataset import Dataset
from ccrig_data.schema import CONTEXT_FRAME_KEY, CONTEXT_PREFIX


def dataset_summary(path_or_repo_id: Dataset | str | Path) -> dict:
    """Episodes, frames, fps, features, tasks (episode counts), context statistics, disk size."""
    ds = Dataset.open(path_or_repo_id)
    root, info = ds.root, ds.info
    task_counts: Counter[str] = Counter()
    for path in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        for tasks in pq.read_table(path, columns=["tasks"]).column("tasks").to_pylist():
            task_counts.update(tasks)
    features = {
        name: {"dtype": ft["dtype"], "shape": list(ft["shape"])}
        for name, ft in info["features"].items()
    }
    context_keys = [k for k in features if k.startswith(CONTEXT_PREFIX)]
    contexts = {}
    if context_keys and info["total_frames"] > 0:
        columns = ds.columns(context_keys + ["episode_index"])
        _, first = np.unique(columns["episode_index"], return_index=True)
        stats = ("mean", "std", "min", "max")
        for key in context_keys:
            per_episode = columns[key][first].reshape(len(first), -1)
            contexts[key] = {
                s: getattr(per_episode, s)(0).astype(float).round(4).tolist() for s in stats
            }
            contexts[key]["distinct_per_episode"] = int(len(np.unique(per_episode, axis=0)))
    floats = [k for k, ft in info["features"].items() if ft["dtype"].startswith("float")]
    bad = ds.non_finite(floats) if floats and info["total_frames"] else {}
    context_frames = 0
    if CONTEXT_FRAME_KEY in features and info["total_frames"]:
        context_frames = int(ds.columns([CONTEXT_FRAME_KEY])[CONTEXT_FRAME_KEY].sum())
    return {
        "root": str(root),
        "codebase_version": info["codebase_version"],
        "robot_type": info.get("robot_type"),
        "episodes": info["total_episodes"],
        "frames": info["total_frames"],
        "context_frames": context_frames,
        "fps": info["fps"],
        "features": features,
        "tasks": dict(task_counts),
        "contexts": contexts,
        "non_finite": bad,
        "disk_bytes": sum(p.stat().st_size for p in root.rglob("*") if p.is_file()),
    }


def format_summary(summary: dict) -> str:
    n_context = summary["context_frames"]
    of_them = f" ({n_context} of them context frames, s0 only)" if n_context else ""
    lines = [
        f"dataset   {summary['root']} (LeRobot {summary['codebase_version']}, "
        f"robot_type={summary['robot_type']})",
        f"episodes  {summary['episodes']}",
        f"frames    {summary['frames']}  at {summary['fps']} fps{of_them}",
        f"disk      {summary['disk_bytes'] / 2**20:.2f} MiB",
        "features:",
    ]
    features = summary["features"].items()
    width = max(len(k) for k, _ in features)
    lines += [f"  {k:<{width}}  {ft['dtype']:<8} {tuple(ft['shape'])}" for k, ft in features]
    lines.append("tasks (episodes):")
    lines += [f"  {count:>6}  {task}" for task, count in summary["tasks"].items()]
    if summary["contexts"]:
        lines.append("contexts (over episodes):")
        for key, st in summary["contexts"].items():
            lines.append(
                f"  {key}: mean {st['mean']} std {st['std']} min {st['min']} max {st['max']}"
                f" distinct {st['distinct_per_episode']}"
            )
    for key, where in summary["non_finite"].items():
        lines.append(
            f"warning: {key} has NaN/inf in {where['count']} frames (first: episode "
            f"{where['first_episode']} frame {where['first_frame']}); training refuses it"
        )
    return "\n".join(lines)
