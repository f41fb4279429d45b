"""Split logic of the two protocols: partitions, windows inside them, stratification, grouping."""

from __future__ import annotations

import numpy as np
import pytest

from services.estimator.dataset.protocol import (
    PARTITION_S,
    WINDOW_S,
    grouped_folds,
    labelled_stretch_windows,
    partition_runs,
    place_windows,
    published_folds,
    samples_for,
    window_offsets_per_class,
    windows_in,
)

PERIOD_S = 1 / 6.5
PARTITION = samples_for(PARTITION_S, PERIOD_S)
WINDOW = samples_for(WINDOW_S, PERIOD_S)

# Runs of unequal length and unequal class sizes, as in BorealTC (lengths in samples).
RUN_LENGTHS = [400, 250, 90, 700, 120, 330, 64, 500, 95, 260, 180, 150]
RUN_LABELS = ["A", "A", "A", "B", "B", "B", "C", "C", "C", "D", "D", "D"]
RUN_IDS = np.array([f"{lab}/run{i}" for i, lab in enumerate(RUN_LABELS)])


def test_published_sizes_follow_the_paper_at_6_5_hz():
    assert PARTITION == 32  # int(5 s * 6.5 Hz)
    assert WINDOW == 11  # int(1.7 s * 6.5 Hz)


def test_partitions_are_back_to_back_and_drop_the_tail():
    parts = partition_runs(RUN_LENGTHS, RUN_LABELS, PARTITION)
    for r, n in enumerate(RUN_LENGTHS):
        starts = parts.start[parts.run_index == r]
        assert starts.tolist() == list(range(0, n - PARTITION + 1, PARTITION))
        assert len(starts) == n // PARTITION
    assert set(parts.label[parts.run_index == 3]) == {"B"}


def test_windows_lie_inside_one_partition_and_balance_the_classes():
    parts = partition_runs(RUN_LENGTHS, RUN_LABELS, PARTITION)
    windows = place_windows(parts, WINDOW)
    part_start = parts.start[windows.partition]
    assert np.all(windows.start >= part_start)
    assert np.all(windows.start + WINDOW <= part_start + PARTITION)
    assert np.all(windows.run_index == parts.run_index[windows.partition])
    assert np.all(windows.label == parts.label[windows.partition])
    classes, counts = np.unique(windows.label.astype(str), return_counts=True)
    smallest = np.unique(parts.label.astype(str), return_counts=True)[1].min()
    # The smallest class gets every offset; the others about as many windows in total.
    assert counts.min() >= 0.75 * (PARTITION - WINDOW + 1) * smallest
    assert counts.max() <= 1.34 * counts.min()


def test_window_offsets_spread_evenly_and_never_repeat():
    labels = np.array(["x"] * 10 + ["y"] * 45)
    offsets = window_offsets_per_class(labels, PARTITION, WINDOW)
    assert offsets["x"].tolist() == list(range(PARTITION - WINDOW + 1))
    assert len(offsets["y"]) == 22 * 10 // 45 and len(set(offsets["y"])) == len(offsets["y"])
    assert offsets["y"][0] == 0 and offsets["y"][-1] == PARTITION - WINDOW
    with pytest.raises(ValueError, match="longer than partition"):
        window_offsets_per_class(labels, 8, WINDOW)


def test_published_folds_are_stratified_partitions_that_cover_everything_once():
    parts = partition_runs(RUN_LENGTHS, RUN_LABELS, PARTITION)
    folds = published_folds(parts, 5, seed=3)
    tested = np.concatenate([test for _, test in folds])
    assert sorted(tested.tolist()) == list(range(len(parts)))
    for train, test in folds:
        assert not set(train) & set(test)
        for label in "ABCD":
            per_fold = np.sum(parts.label[test] == label)
            assert abs(per_fold - np.sum(parts.label == label) / 5) <= 1
    # The published protocol shuffles partitions, so runs do appear on both sides (the leak).
    shared = [set(parts.run_index[train]) & set(parts.run_index[test]) for train, test in folds]
    assert any(shared)
    assert [t.tolist() for _, t in published_folds(parts, 5, seed=3)] == [t.tolist() for _, t in folds]


def test_grouped_folds_never_put_a_run_in_train_and_test():
    parts = partition_runs(RUN_LENGTHS, RUN_LABELS, PARTITION)
    windows = place_windows(parts, WINDOW)
    folds = grouped_folds(parts, RUN_IDS, 5, seed=0)
    assert len(folds) == 3  # capped by the 3 runs per class
    seen_in_test = []
    for train, test in folds:
        train_runs = set(RUN_IDS[parts.run_index[train]])
        test_runs = set(RUN_IDS[parts.run_index[test]])
        assert not train_runs & test_runs
        w_train, w_test = windows_in(windows, train), windows_in(windows, test)
        assert not set(RUN_IDS[windows.run_index[w_train]]) & set(RUN_IDS[windows.run_index[w_test]])
        assert set(parts.label[test]) == set("ABCD")  # every class tested in every fold
        seen_in_test += sorted(test_runs)
    assert sorted(seen_in_test) == sorted(RUN_IDS.tolist())


def test_grouped_folds_need_two_runs_per_class():
    parts = partition_runs([100, 100, 100], ["A", "A", "B"], PARTITION)
    with pytest.raises(ValueError, match="'B' has 1"):
        grouped_folds(parts, np.array(["a0", "a1", "b0"]), 5, seed=0)


def test_labelled_stretch_windows_stay_inside_one_label():
    """Stretches of 12 A, 3 unlabelled, 11 A, 10 B (too short), 14 B: 2 + 1 + 0 + 4 windows."""
    rows = np.array(["A"] * 12 + [""] * 3 + ["A"] * 11 + ["B"] * 10 + [""] + ["B"] * 14)
    starts, labels = labelled_stretch_windows(rows, WINDOW)
    assert starts.tolist() == [0, 1, 15, 37, 38, 39, 40]
    assert labels.tolist() == ["A", "A", "A", "B", "B", "B", "B"]
    for s, lab in zip(starts, labels):
        assert set(rows[s : s + WINDOW]) == {lab}
    assert labelled_stretch_windows(rows[:5], WINDOW)[0].size == 0
