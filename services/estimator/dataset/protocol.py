"""The two evaluation protocols for run-labelled datasets: the published one and grouped-by-run.

Published (LaRocque et al., IROS 2024, as in their code): each run is cut into back-to-back 5 s
partitions (an incomplete tail is dropped); partitions are split by a shuffled stratified 5-fold;
inside every partition, of train and test alike, 1.7 s windows are slid with a per-class stride
chosen so that every class yields about as many windows as the smallest class at a one-sample
stride (their "homogeneous" oversampling). Partitions of one run land in both train and test, so
this protocol leaks the run (same day, same snow, same driver): it is kept faithfully to compare
with their figures. Their samples, train and test, are the 1.7 s windows (``augment_data`` in
their ``utils/preprocessing.py`` windows the test partitions too); the 5 s partition is the unit
of the split, and a partition can also be scored as one sample from all the windows inside it.

Grouped: the same partitions and windows, but folds grouped by run (StratifiedGroupKFold), so no
run is in both train and test: what a robot sees on a new day.

Both protocols can also train on the row-labelled runs (BorealTC's MIXED, 19 min, never a test
sample): every 1.7 s window lying wholly inside one labelled stretch is added to every fold's
training windows, so the test windows stay exactly those of the protocol.

Everything here is index bookkeeping over numpy arrays; no features, no classifier.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sklearn.model_selection import StratifiedGroupKFold, StratifiedKFold

PARTITION_S = 5.0
WINDOW_S = 1.7
PROTOCOLS = ("published", "grouped")


def samples_for(duration_s: float, sample_period_s: float) -> int:
    """Whole samples in ``duration_s`` (truncated, as the published code does: int(d * f))."""
    return int(duration_s / sample_period_s + 1e-9)


@dataclass(frozen=True)
class Partitions:
    """Back-to-back partitions of every run: partition p covers samples
    ``[start[p], start[p] + length)`` of run ``run_index[p]``."""

    run_index: np.ndarray
    start: np.ndarray
    label: np.ndarray
    length: int

    def __len__(self) -> int:
        return int(self.run_index.shape[0])


def partition_runs(run_lengths: list[int], run_labels: list[str], partition_samples: int) -> Partitions:
    """Cut each run into complete partitions of ``partition_samples`` (the tail is dropped)."""
    if partition_samples < 1:
        raise ValueError(f"partition_samples must be >= 1, got {partition_samples}")
    run_index, start, label = [], [], []
    for r, (n, lab) in enumerate(zip(run_lengths, run_labels)):
        starts = np.arange(0, n - partition_samples + 1, partition_samples)
        run_index.append(np.full(starts.shape, r))
        start.append(starts)
        label.append(np.full(starts.shape, lab, dtype=object))
    return Partitions(
        run_index=np.concatenate(run_index) if run_index else np.empty(0, int),
        start=np.concatenate(start) if start else np.empty(0, int),
        label=np.concatenate(label) if label else np.empty(0, object),
        length=partition_samples,
    )


def window_offsets_per_class(
    labels: np.ndarray, partition_samples: int, window_samples: int, stride_samples: int = 1
) -> dict[str, np.ndarray]:
    """Window start offsets inside one partition, per class, for class balance.

    The smallest class gets every ``stride_samples`` offset; a class with c times as many
    partitions gets about 1/c as many windows per partition, spread evenly over the partition.
    """
    if window_samples > partition_samples:
        raise ValueError(f"window ({window_samples} samples) longer than partition ({partition_samples})")
    classes, counts = np.unique(labels.astype(str), return_counts=True)
    slides_per_partition = (partition_samples - window_samples) // stride_samples + 1
    target_windows = slides_per_partition * counts.min()
    offsets = {}
    last_offset = (slides_per_partition - 1) * stride_samples
    for cls, count in zip(classes, counts):
        n_slides = min(slides_per_partition, max(1, int(target_windows // count)))
        offsets[str(cls)] = np.round(np.linspace(0, last_offset, n_slides)).astype(int)
    return offsets


@dataclass(frozen=True)
class Windows:
    """Windows placed in partitions: window i starts at sample ``start[i]`` of run ``run_index[i]``
    and lies inside partition ``partition[i]``."""

    partition: np.ndarray
    run_index: np.ndarray
    start: np.ndarray
    label: np.ndarray
    length: int


def place_windows(partitions: Partitions, window_samples: int, stride_samples: int = 1) -> Windows:
    """Class-balanced windows in every partition (the same rule for train and test folds)."""
    offsets = window_offsets_per_class(partitions.label, partitions.length, window_samples, stride_samples)
    part, run, start, label = [], [], [], []
    for p in range(len(partitions)):
        off = offsets[str(partitions.label[p])]
        part.append(np.full(off.shape, p))
        run.append(np.full(off.shape, partitions.run_index[p]))
        start.append(partitions.start[p] + off)
        label.append(np.full(off.shape, partitions.label[p], dtype=object))
    return Windows(
        partition=np.concatenate(part),
        run_index=np.concatenate(run),
        start=np.concatenate(start),
        label=np.concatenate(label),
        length=window_samples,
    )


def published_folds(partitions: Partitions, n_folds: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Shuffled stratified k-fold over partitions: (train, test) partition indices per fold."""
    splitter = StratifiedKFold(n_splits=n_folds, shuffle=True, random_state=seed)
    return list(splitter.split(np.zeros(len(partitions)), partitions.label.astype(str)))


def grouped_folds(
    partitions: Partitions, run_groups: np.ndarray, n_folds: int, seed: int
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Stratified k-fold with every run's partitions in one fold: no run in both train and test.

    ``run_groups[r]`` is the group of run r (its id); the number of folds is capped by the
    smallest class's number of runs, and a ValueError says so when that is below 2.
    """
    groups = np.asarray(run_groups)[partitions.run_index]
    labels = partitions.label.astype(str)
    runs_per_class = {str(c): len(np.unique(groups[labels == c])) for c in np.unique(labels)}
    fewest = min(runs_per_class.values())
    if fewest < 2:
        poorest = min(runs_per_class, key=runs_per_class.get)
        raise ValueError(f"grouped folds need >= 2 runs per class; {poorest!r} has {fewest}")
    splitter = StratifiedGroupKFold(n_splits=min(n_folds, fewest), shuffle=True, random_state=seed)
    return list(splitter.split(np.zeros(len(partitions)), labels, groups))


def labelled_stretch_windows(row_labels: np.ndarray, window_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """Start and label of every window (one-sample stride) whose samples all carry one non-empty
    row label: a window across a terrain change or an unlabelled gap is left out."""
    labels = np.asarray(row_labels).astype(str)
    n_starts = labels.shape[0] - window_samples + 1
    if window_samples < 1 or n_starts < 1:
        return np.empty(0, int), np.empty(0, str)
    changes = np.concatenate([[0], np.cumsum(labels[1:] != labels[:-1])])
    starts = np.arange(n_starts)
    same = changes[starts + window_samples - 1] == changes[starts]
    keep = starts[same & (labels[:n_starts] != "")]
    return keep, labels[keep]


def windows_in(windows: Windows, partitions: np.ndarray) -> np.ndarray:
    """Indices of the windows inside ``partitions`` (a fold's test partitions, say)."""
    return np.flatnonzero(np.isin(windows.partition, partitions))
