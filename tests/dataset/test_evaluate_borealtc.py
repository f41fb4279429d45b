"""End to end on a small subset of the real BorealTC data (skipped when the data is absent)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from rollmap.cli import main
from services.estimator.dataset.evaluate import (
    PreparedDataset,
    _fit_predict,
    classification_metrics,
    evaluate_dataset,
    prepare,
)
from services.estimator.dataset.protocol import PARTITION_S, WINDOW_S, partition_runs, place_windows, samples_for
from services.estimator.dataset.reader import load_dataset, load_mapping_and_profile

from wheel_csv import HEADER, PERIOD_S, wheel_rows, write_csv

DATA = Path(os.environ.get("ROLLMAP_BOREALTC", Path(__file__).resolve().parents[2].parent / "shared" / "data" / "borealtc"))


def test_metrics_come_from_the_confusion_matrix():
    truth = np.array(["a", "a", "a", "b", "b", "c"])
    pred = np.array(["a", "a", "b", "b", "b", "a"])
    m = classification_metrics(truth, pred, ["a", "b", "c"])
    assert m["confusion_matrix"] == [[2, 1, 0], [0, 2, 0], [1, 0, 0]]
    assert m["accuracy"] == pytest.approx(4 / 6)
    assert m["per_class"]["a"] == {"precision": pytest.approx(2 / 3), "recall": pytest.approx(2 / 3), "support": 3}
    assert m["per_class"]["b"]["precision"] == pytest.approx(2 / 3) and m["per_class"]["b"]["recall"] == 1.0
    assert m["per_class"]["c"] == {"precision": None, "recall": 0.0, "support": 1}  # never predicted: undefined
    assert classification_metrics(truth[:0], pred[:0], ["a"])["accuracy"] is None


def _runs_of_known_windows(stretch_features: np.ndarray, stretch_labels: np.ndarray) -> PreparedDataset:
    """Three runs (100, 70 and 130 samples at 6.5 Hz; A, B, B) whose feature row k of run r is (r, k):
    the window starting at sample k."""
    period = 1 / 6.5
    window, partition = samples_for(WINDOW_S, period), samples_for(PARTITION_S, period)
    lengths, labels = [100, 70, 130], ["A", "B", "B"]
    parts = partition_runs(lengths, labels, partition)
    features = [np.column_stack([np.full(n - window + 1, r), np.arange(n - window + 1)]) for r, n in enumerate(lengths)]
    return PreparedDataset(
        runs=[], features=features, partitions=parts, windows=place_windows(parts, window),
        labels=["A", "B"], feature_names=["run", "start"], sample_period_s=period,
        stretch_features=stretch_features, stretch_labels=stretch_labels, mixed_runs=[], mixed_features=[],
    )


def test_a_partition_sample_is_every_window_inside_it():
    """Per-partition scoring reads all 22 one-sample-stride 1.7 s windows of the 5 s partition."""
    prepared = _runs_of_known_windows(np.empty((0, 2)), np.empty(0, str))
    parts, partition, window = prepared.partitions, prepared.partitions.length, prepared.windows.length
    assert prepared.windows_per_partition == 22
    chosen = np.array([0, 3, len(parts) - 1])
    rows = prepared.partition_window_matrix(chosen).reshape(len(chosen), 22, 2)
    for i, p in enumerate(chosen):
        assert np.all(rows[i, :, 0] == parts.run_index[p])
        assert rows[i, :, 1].tolist() == list(range(parts.start[p], parts.start[p] + partition - window + 1))


def test_a_fold_trains_on_every_window_start_of_its_partitions_labelled_by_the_partition():
    prepared = _runs_of_known_windows(np.full((4, 2), -1.0), np.array(["A"] * 4))
    chosen = np.array([0, len(prepared.partitions) - 1])
    x, y = prepared.partition_training_set(chosen)
    assert np.array_equal(x, prepared.partition_window_matrix(chosen))
    assert y.tolist() == ["A"] * 22 + ["B"] * 22
    x, y = prepared.partition_training_set(chosen, with_stretches=True)
    assert x.shape == (48, 2) and np.all(x[-4:] == -1.0) and y[-4:].tolist() == ["A"] * 4


def test_equal_priors_divide_the_training_class_frequencies_out():
    """Features that say nothing of the class, 9 rows of A to 1 of B: the forest's votes follow the
    training frequencies (0.9 / 0.1 on average) and call almost every window A; divided by those
    frequencies (Bayes' rule to equal priors) a large share of the windows goes to B."""
    rng = np.random.default_rng(4)
    x = rng.normal(size=(1000, 3))
    y = np.array(["A"] * 900 + ["B"] * 100)
    x_test = rng.normal(size=(400, 3))
    classes, (raw,) = _fit_predict(x, y, 0, x_test)
    _, (corrected,) = _fit_predict(x, y, 0, x_test, equal_priors=True)
    assert classes.tolist() == ["A", "B"]
    assert raw.mean(axis=0) == pytest.approx([0.9, 0.1], abs=0.03)
    expected = raw / [0.9, 0.1]
    assert np.allclose(corrected, expected / expected.sum(axis=1, keepdims=True))
    assert np.mean(raw.argmax(axis=1) == 1) < 0.05 and 0.25 < np.mean(corrected.argmax(axis=1) == 1) < 0.75


def test_stretch_windows_train_only_on_terrains_that_runs_have(tmp_path):
    """MIXED rows: 20 SNOW, 3 unlabelled, 15 GRAVEL (no GRAVEL run): only the 10 SNOW windows train."""
    write_csv(tmp_path / "ICE" / "pro_00.csv", HEADER, wheel_rows(70))
    write_csv(tmp_path / "SNOW" / "pro_00.csv", HEADER, wheel_rows(70))
    labels = ["SNOW"] * 20 + [""] * 3 + ["GRAVEL"] * 15
    write_csv(tmp_path / "MIXED" / "pro_00.csv", HEADER + ",terrain",
              [f"{row},{lab}" for row, lab in zip(wheel_rows(len(labels)), labels)])
    mapping, profile = load_mapping_and_profile(None)
    prepared = prepare(load_dataset(tmp_path, mapping), mapping, profile)
    assert prepared.labels == ["ICE", "SNOW"]
    assert prepared.stretch_labels.tolist() == ["SNOW"] * (20 - samples_for(WINDOW_S, PERIOD_S) + 1)
    assert prepared.stretch_features.shape == (10, len(prepared.feature_names))
    (mixed_features,) = prepared.mixed_features
    assert np.array_equal(prepared.stretch_features, mixed_features[:10], equal_nan=True)  # the MIXED run's first 10 window starts


def _two_terrains(root: Path, n_rows: int = 70) -> None:
    for terrain in ("ICE", "SNOW"):
        for run in ("pro_00", "pro_01"):
            write_csv(root / terrain / f"{run}.csv", HEADER, wheel_rows(n_rows))


def test_progress_counts_the_folds_that_run(tmp_path):
    """Two runs per terrain cap the grouped protocol at 2 folds whatever is asked; the progress
    total says so from the first step: 3 + 3 published (with and without stretches), 2 + 2
    grouped, 1 MIXED run."""
    _two_terrains(tmp_path, 110)
    write_csv(tmp_path / "MIXED" / "pro_00.csv", HEADER + ",terrain", [f"{row},SNOW" for row in wheel_rows(40)])
    mapping, profile = load_mapping_and_profile(None)
    steps: list[tuple[str, int]] = []
    report = evaluate_dataset(load_dataset(tmp_path, mapping), mapping, profile, n_folds=3, progress=lambda *step: steps.append(step))
    assert [total for _, total in steps] == [11] * 11
    assert [result["n_folds"] for result in report["protocols"].values()] == [3, 3, 2, 2]
    assert steps[-1][0] == "mixed run MIXED/pro_00"


def _evaluate_json(root: Path, capsys) -> tuple[dict, str]:
    """``rollmap dataset evaluate ROOT --json`` (published, 2 folds): the report, parsed strictly
    (a NaN or Infinity is not JSON), and stderr."""
    code = main(["dataset", "evaluate", str(root), "--protocol", "published", "--folds", "2", "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err

    def not_json(constant: str):
        raise AssertionError(f"{constant} in the --json report")

    return json.loads(out.strip().splitlines()[-1], parse_constant=not_json), err


def test_runs_shorter_than_a_partition_are_named_not_dropped_silently(tmp_path, capsys):
    """30 samples at 6.5 Hz are 4.6 s, short of one 5 s partition (32 samples): a whole terrain of
    such runs would vanish from the evaluation, so each is named on stderr and in the report."""
    _two_terrains(tmp_path)
    for run in ("pro_00", "pro_01"):
        write_csv(tmp_path / "ASPHALT" / f"{run}.csv", HEADER, wheel_rows(30))
    report, err = _evaluate_json(tmp_path, capsys)
    assert report["terrains"] == ["ICE", "SNOW"]
    reason = "30 samples, shorter than one 5.0 s partition (32 samples)"
    skipped = [(s["run"], s["reason"]) for s in report["skipped_runs"]]
    assert skipped == [("ASPHALT/pro_00", reason), ("ASPHALT/pro_01", reason)]
    assert f"skipped ASPHALT/pro_00 ({tmp_path / 'ASPHALT' / 'pro_00.csv'}): {reason}" in err


def test_a_mixed_run_shorter_than_a_window_is_skipped_and_the_protocols_still_run(tmp_path, capsys):
    _two_terrains(tmp_path)
    write_csv(tmp_path / "MIXED" / "pro_00.csv", HEADER + ",terrain", [f"{row},SNOW" for row in wheel_rows(8)])
    report, err = _evaluate_json(tmp_path, capsys)
    assert report["mixed"] == [] and report["protocols"]["published"]["n_windows"] > 0
    (skipped,) = report["skipped_runs"]
    assert skipped["run"] == "MIXED/pro_00"
    assert skipped["reason"] == "8 samples, shorter than one 1.7 s window (11 samples)"
    assert "skipped MIXED/pro_00" in err


def test_a_mixed_run_without_labelled_rows_reports_null_not_nan_or_zero(tmp_path, capsys):
    """No labelled row: no accuracy to measure and no true transition to recall, so those are null;
    and with no label no predicted change can be judged."""
    _two_terrains(tmp_path)
    write_csv(tmp_path / "MIXED" / "pro_00.csv", HEADER + ",terrain", [f"{row}," for row in wheel_rows(60)])
    report, _ = _evaluate_json(tmp_path, capsys)
    (mixed,) = report["mixed"]
    assert mixed["n_labelled_samples"] == 0 and mixed["n_true_transitions"] == 0
    assert mixed["accuracy_decoded"] is None and mixed["accuracy_raw_windows"] is None
    assert mixed["transition_recall"] is None and mixed["transition_precision"] is None
    assert mixed["n_unjudged_predictions"] == mixed["n_predicted_transitions"]
    assert all(entry["accuracy"] is None and entry["transition_recall"] is None for entry in mixed["switch_cost_sweep"])


@pytest.mark.skipif(not DATA.is_dir(), reason=f"BorealTC data not found at {DATA} (set ROLLMAP_BOREALTC)")
def test_evaluate_subset_well_above_chance(capsys):
    code = main(["dataset", "evaluate", str(DATA), "--max-runs-per-terrain", "3", "--folds", "3", "--seed", "1", "--json"])
    assert code == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["terrains"] == ["ASPHALT", "FLOORING", "ICE", "SANDY_LOAM", "SNOW"]
    chance = 1 / 5
    assert report["accuracy_published_protocol"] > 3 * chance
    assert report["accuracy_grouped_by_run"] > chance  # 3 runs per terrain: few days to learn from
    grouped = report["protocols"]["grouped"]
    assert grouped["run_fold_overlaps"] == 0 and grouped["n_runs"] == 15
    assert np.sum(grouped["confusion_matrix"]) == grouped["n_windows"]
    for result in report["protocols"].values():
        assert np.sum(result["per_partition"]["confusion_matrix"]) == result["n_partitions"]
    assert report["accuracy_published_protocol_per_partition"] > 3 * chance
    for protocol in ("published", "grouped"):
        strict, stretched = report["protocols"][protocol], report["protocols"][f"{protocol}_with_stretches"]
        assert strict["n_stretch_training_windows"] == 0
        # The MIXED run's labelled stretches (ASPHALT, SNOW, FLOORING) only train: same test windows.
        assert stretched["n_stretch_training_windows"] > 1000
        assert stretched["n_windows"] == strict["n_windows"] and stretched["n_partitions"] == strict["n_partitions"]
        assert stretched["per_class"]["ICE"]["support"] == strict["per_class"]["ICE"]["support"]
    assert report["accuracy_published_protocol_with_stretches"] > 3 * chance
    (mixed,) = report["mixed"]
    assert mixed["n_true_transitions"] > 0 and mixed["accuracy_decoded"] > chance
