"""Kinematic archetype clustering: per-frame action chunks -> router labels (the paper's section 3.2).

For each frame i the H=50 future actions form a chunk a (H, 14). Its descriptor
is the flattened positions (700-D, *where* the arms go) concatenated with the
flattened temporal differences (686-D, *how* they get there): 1386-D. The
descriptors are standardized, reduced to 64 dims by PCA and grouped by K-means;
the cluster id of each frame is the label the supervised router learns.

``source`` picks the paper's ablation inputs: ``action+velocity`` (the method),
``action`` (positions only), ``velocity`` (differences only) or ``task`` (the
task id is the label; nothing is fitted).

The fitted transform is kept as plain arrays (`kinrt_edge.data.archetypes`),
so labelling a chunk later needs numpy only; scikit-learn is used to fit.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from sklearn.cluster import KMeans
from sklearn.decomposition import PCA
from sklearn.preprocessing import StandardScaler

from kinrt_edge.core.joints import ARM_DOF, GRIPPER_INDICES
from kinrt_edge.data.archetypes import SOURCES, ArchetypeLabels, ArchetypeModel, chunk_features
from kinrt_edge.data.dataset import ACTION_HORIZON, DemoDataset

PAPER_ROBOTWIN_SHARES = (36.3, 46.0, 4.4, 13.3)  # % per cluster, 162,545 RoboTwin frames


LABELS_KEYS = {"format_version", "labels", "k", "source", "episode_index", "frame_index"}  # what save_labels writes


def is_labels_file(path: Path) -> bool:
    """Whether ``path`` is a labels file that `kinrt-edge cluster` wrote (the only file ``cluster -o`` replaces),
    by its keys, of any format version: an older labels file is replaced too, any other .npz never."""
    try:
        loaded = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):  # not a .npy/.npz at all (BadZipFile: a broken one)
        return False
    if not isinstance(loaded, np.lib.npyio.NpzFile):  # a single .npy array
        return False
    with loaded:
        return LABELS_KEYS <= set(loaded.files)


def fit_archetypes(
    chunks: np.ndarray,
    k: int,
    *,
    source: str = "action+velocity",
    seed: int = 0,
    pca_dim: int = 64,
    max_fit_frames: int | None = None,
) -> tuple[np.ndarray, ArchetypeModel]:
    """Fit StandardScaler -> PCA(pca_dim) -> KMeans(k) on chunks (N, H, D); return labels (N,) and the model.

    ``max_fit_frames`` fits on a seeded random subset (memory), then labels every
    frame by nearest centroid. PCA keeps at most min(pca_dim, frames, features) dims.
    """
    if k < 1 or k > len(chunks):
        raise ValueError(f"k must be between 1 and the number of frames ({len(chunks)}), got {k}")
    fit_chunks = chunks
    if max_fit_frames is not None and len(chunks) > max_fit_frames:
        rng = np.random.default_rng(seed)
        fit_chunks = chunks[np.sort(rng.choice(len(chunks), max_fit_frames, replace=False))]
    x = chunk_features(fit_chunks, source)
    scaler = StandardScaler().fit(x)
    z = scaler.transform(x)
    dims = min(pca_dim, *z.shape)
    pca = PCA(n_components=dims, svd_solver="covariance_eigh").fit(z)
    kmeans = KMeans(n_clusters=k, n_init=10, random_state=seed).fit(pca.transform(z))
    model = ArchetypeModel(
        source=source,
        scaler_mean=scaler.mean_.astype(np.float32),
        scaler_scale=scaler.scale_.astype(np.float32),
        pca_mean=pca.mean_.astype(np.float32),
        pca_components=pca.components_.astype(np.float32),
        pca_explained_variance_ratio=pca.explained_variance_ratio_.astype(np.float32),
        centroids=kmeans.cluster_centers_.astype(np.float32),
    )
    # One labelling rule for every frame (fitted or not): nearest centroid.
    return model.predict(chunks), model


def cluster_dataset(
    dataset: DemoDataset,
    k: int = 4,
    *,
    source: str = "action+velocity",
    seed: int = 0,
    horizon: int = ACTION_HORIZON,
    pca_dim: int = 64,
    max_fit_frames: int | None = 50_000,
) -> tuple[ArchetypeLabels, np.ndarray]:
    """Label every frame of a dataset; also returns its action chunks (N, H, 14) for describing clusters."""
    if source not in SOURCES:
        raise ValueError(f"unknown clustering source {source!r}; choose one of {SOURCES}")
    table = dataset.frame_table()
    chunks = dataset.all_action_chunks(horizon)  # (N, H, 14)
    if source == "task":
        if k < len(dataset.tasks):
            raise ValueError(
                f"source 'task' gives one label per task ({len(dataset.tasks)} tasks) but k is {k}; pass k >= {len(dataset.tasks)}"
            )
        labels, model = table["task_index"], None
    else:
        labels, model = fit_archetypes(chunks, k, source=source, seed=seed, pca_dim=pca_dim, max_fit_frames=max_fit_frames)
    result = ArchetypeLabels(
        labels=labels,
        k=k,
        source=source,
        horizon=horizon,
        seed=seed,
        episode_index=table["episode_index"],
        frame_index=table["frame_index"],
        task_index=table["task_index"],
        task_names=dataset.tasks,
        model=model,
    )
    return result, chunks


@dataclass(frozen=True)
class ClusterMotion:
    """What a cluster's chunks do, in units an engineer reads (rad/s, episode progress)."""

    cluster: int
    share: float
    left_arm_speed: float  # mean |joint velocity| over the left arm joints, rad/s
    right_arm_speed: float
    gripper_speed: float  # mean |velocity| of both grippers, joint units/s
    progress: float  # mean position in the episode, 0 = start, 1 = end
    top_task: str
    top_task_share: float  # fraction of the cluster's frames from top_task

    @property
    def summary(self) -> str:
        left, right = self.left_arm_speed, self.right_arm_speed
        if max(left, right) < 0.02:
            arms = "near-still"
        elif left > 2 * right:
            arms = "left-arm dominant"
        elif right > 2 * left:
            arms = "right-arm dominant"
        else:
            arms = "bimanual"
        phase = "early" if self.progress < 0.33 else "mid" if self.progress < 0.66 else "late"
        return f"{arms}, {phase} phase, mostly {self.top_task} ({self.top_task_share:.0%})"


def describe_clusters(result: ArchetypeLabels, chunks: np.ndarray, control_hz: float) -> list[ClusterMotion]:
    """Dominant motion of each cluster from its frames' chunks (N, H, 14)."""
    speed = np.abs(np.diff(chunks, axis=1)).mean(axis=1) * control_hz  # (N, 14)
    episode = np.unique(result.episode_index, return_inverse=True)[1]  # (N,) 0..E-1
    episode_len = np.bincount(episode)[episode]  # (N,) frames in each frame's episode
    progress = result.frame_index / np.maximum(episode_len - 1, 1)
    left = list(range(ARM_DOF))
    right = list(range(ARM_DOF + 1, 2 * ARM_DOF + 1))
    motions = []
    for c, share in enumerate(result.shares()):
        members = result.labels == c
        if not members.any():
            motions.append(ClusterMotion(c, 0.0, 0.0, 0.0, 0.0, 0.0, "-", 0.0))
            continue
        task_counts = np.bincount(result.task_index[members], minlength=len(result.task_names))
        s = speed[members]
        motions.append(
            ClusterMotion(
                cluster=c,
                share=float(share),
                left_arm_speed=float(s[:, left].mean()),
                right_arm_speed=float(s[:, right].mean()),
                gripper_speed=float(s[:, list(GRIPPER_INDICES)].mean()),
                progress=float(progress[members].mean()),
                top_task=result.task_names[int(task_counts.argmax())],
                top_task_share=float(task_counts.max() / members.sum()),
            )
        )
    return motions


def report_tables(result: ArchetypeLabels, motions: list[ClusterMotion]) -> list:
    """Rich tables: cluster shares overall and per task (beside the paper's), and each cluster's motion."""
    from rich.table import Table

    shares = Table(title=f"archetype shares, source={result.source}, {len(result.labels)} frames")
    shares.add_column("frames of")
    for c in range(result.k):
        shares.add_column(f"cluster {c}", justify="right")
    shares.add_row("all tasks", *(f"{100 * s:.1f} %" for s in result.shares()), style="bold")
    for task, row in zip(result.task_names, result.shares_by_task()):
        shares.add_row(task, *(f"{100 * s:.1f} %" for s in row))
    if result.k == len(PAPER_ROBOTWIN_SHARES):
        shares.add_row("paper: RoboTwin", *(f"{s:.1f} %" for s in PAPER_ROBOTWIN_SHARES), style="dim")

    motion = Table(title="dominant motion per cluster (means over each cluster's 50-step chunks)")
    for name in ("cluster", "share", "left arm rad/s", "right arm rad/s", "grippers /s", "progress", "reads as"):
        motion.add_column(name, justify="left" if name == "reads as" else "right")
    for m in motions:
        motion.add_row(
            str(m.cluster),
            f"{100 * m.share:.1f} %",
            f"{m.left_arm_speed:.3f}",
            f"{m.right_arm_speed:.3f}",
            f"{m.gripper_speed:.3f}",
            f"{m.progress:.2f}",
            m.summary,
        )
    return [shares, motion]
