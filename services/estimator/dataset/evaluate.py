"""Evaluate terrain classification on a wheel-service dataset: both protocols and the MIXED run.

Classifier: scikit-learn ExtraTreesClassifier (300 trees, sqrt features, seeded, one thread).
Chosen over HistGradientBoosting because on BorealTC it matched it within about a point under the
published protocol while fitting 3-4x faster on two shared cores, needs no feature scaling, and
takes the NaN a window gives for an undefined feature (``cr_straight`` in a turning window).

On BorealTC, wheel service only, every 1.7 s window classified from its own 11 samples (6.5 Hz),
features of ``features.py``, seeds 0, 1, 2: 91.32, 91.36, 90.86 % per window under the published
protocol (94.53, 94.95, 94.88 % per 5 s partition), 75.50, 76.35, 74.40 % per window grouped by run
(77.82, 78.95, 78.32 % per partition). The authors' 93.96 % uses the IMU as well.

Training set (since 2026-12-24): each fold trains on every window start inside its training
partitions (about 25,000 rows, a one-sample stride), not only on the protocol's class-balanced
windows placed in them (about 9,400), and the forest's probabilities are divided by the training
class frequencies (``_fit_predict``'s ``equal_priors``). Against the placed windows, seeds 0, 1, 2:
published 90.67, 91.00, 90.30 %, grouped 73.62, 75.52, 72.79 % per window; per partition it is
lower, 95.02 -> 94.53 % published and 78.53 -> 77.82 % grouped at seed 0 (ASPHALT recall per window
79 -> 86 %, SNOW 87 -> 81 %). Every start without the correction: 89.79, 89.89, 89.26 %. It costs
1.8x the CPU (6 min 41 s for the whole evaluation on a 2-core AMD EPYC, against 3 min 46 s).

More data from another day helps too: training each fold also on the MIXED run's labelled stretches
(2,902 windows: 1,620 ASPHALT, 1,089 SNOW, 193 FLOORING; a separate recording, no 20-sample stretch
in common with any test run but standstill; their share is divided out with the rest) gives
91.98, 91.70, 91.69 % published and 77.12, 77.99, 77.09 % grouped on the same test windows (with
the placed windows: 91.79, 91.60, 91.49 and 74.30, 74.59, 72.83 %). Both are reported, the
``_with_stretches`` variants beside the protocols as published.

Measured with this training set at seed 0 and not kept (against 91.32 %): window starts outside the
test partitions added (their gaps and the dropped tails, 91.38 %, 1.3x the CPU), max_features 0.25
(91.38 %, 1.9x), the acceleration-conditioned features below (91.33 %). Measured 2026-12-25:
naive-Bayes log-likelihoods of each sample's quantised levels (currents in 0.13 A steps, speeds in
1/127 m/s; per side, summed, left-right differences and speed changes), histograms of the training
partitions with the training rows' features from an inner 3-fold, as forest features: 90.70-91.42 %
published, but grouped 75.50 -> 68.53 % (they learn which run a tuple came from; alone 83.0 %
published, 48.9 % grouped); a second forest on 10-sample windows scoring each test window's two
10-sample sub-windows, blended: 91.38-91.42 %, grouped 75.2-75.4 %, 2.1x the CPU, no more than a
second 11-sample forest of another seed averaged in (91.28 %); LightGBM (600 trees, 63 leaves,
learning rate 0.05, a 0.3 feature and 0.7 row sample): alone 90.77 % at 2.5x the CPU, its
probabilities blended with the forest's at a weight of 0.2-0.3: 91.48 % (0.4: 91.28 %, 0.5: 91.11
%), grouped not measured; transductive self-training (every window start of the fold's test
partitions that the forest gives a probability of at least 0.9 or 0.7, with that label, joins the
training rows and the forest is fitted again, 2x the CPU): 91.27 and 91.45 %; cross-correlations of
current with acceleration (lags 0-2) and with speed, per side and summed: 91.36 %; a copy of every
training run with dequantisation noise (±0.065 A on non-zero currents, ±0.5/127 m/s on non-zero
speeds) added to the training rows: 91.23 %, 2.3x the CPU; a small 1-D CNN (PyTorch, three
convolutions over 17 channels computed from the window's own 11 samples: currents, speeds, their
sums and differences, accelerations, rolling torque, 0 A flags; dequantisation noise as
augmentation; early stopping on an inner split of the training partitions, grouped by run for the
grouped protocol): alone 89.06 % published, 66.00 % grouped; with these features joined at its dense
layer 89.52 / 66.73 % (three nets averaged 90.41 / 68.63 %); blended with the forest at a weight
chosen on the inner split 91.25-91.80 % published but grouped 75.50 -> 72.75-73.92 % (a weight of
0.25 chosen on the test folds themselves: at most 91.89 / 75.07 %). With the placed windows, against
90.67 %: per-side quantisation and robust statistics (distinct speed and current levels,
constant-speed runs, sign reversals of the speed derivative and of current steps, samples at 0 A and
at the 0.59 A bias, skew, kurtosis, MAD, jerk: 90.72 %); acceleration-conditioned features (mean
current on steady, accelerating and decelerating samples per side, the intercept and slope of
current against speed change: 90.72 %); pairwise forests for the most confused pairs, applied when
the main forest's top two are that pair (90.60 %); per-class log-probability offsets fitted by an
inner 3-fold over the training partitions (90.86 %); a forest over every 3-sample sub-window, its
mean log-probability blended in (90.36-90.70 %); an RBF SVM on quantile-scaled features (89.07 %,
90.18 % blended). The true class is among the forest's two most probable in 97.4 % of windows; class
offsets tuned on the test folds themselves add at most 0.1 point more.

Everything below this paragraph was measured before the rotor's reflected inertia joined the
inertial torque (``features.inertia_matrix_kgm2``), against the figures of then (published 90.69 %,
91.65 % with the stretches, grouped 74.15 %), and not measured again. Training also on every window
start outside the test partitions (their gaps and the dropped tails, class-balanced) gave 90.8 %:
more windows of the same runs are not new information. Measured under the published protocol and
not kept, because none gained more than seed-to-seed noise (about 0.2 point) per window over this
classifier: 500 trees or max_features 0.15-0.3 (+0.1, twice the
CPU); HistGradientBoosting (90.6 %, six times the CPU) and soft votes of it with random forest
(90.8 %); k-nearest neighbours (87 %) and an MLP (88 %); training on every window start of the
training partitions, class-weighted (89.6 %: fully grown trees have pure leaves, so weights do
not rebalance them); left-right mirrored training windows; run identity as the training target;
further window features (spectra of current and speed, left-right differences, derivative
statistics, current per speed, the samples in time order; the last lowers grouped to 66.7 %);
random convolution kernels over the window's current, speed, yaw rate and rolling torque
(ROCKET-style, 300 kernels, their proportion of positive values and maximum: 69.4 % alone with a
ridge classifier, 89.3 % added to these features). Also measured and not kept, against 90.7 %:
bagging six 100-tree forests, each on a class-balanced sample of every window start (90.9 %);
skid-steer turn features (outer and inner current sum and difference, the turn ratio
``(v_R - v_L) / (|v_R + v_L| + |v_R - v_L|)``, their slopes, means over turning samples only:
90.7 %); soft votes with k-nearest neighbours or logistic regression on quantile-scaled features
(89.9-90.7 %); per-terrain regressors of the current on outer and inner wheel speed and
acceleration, their residuals under each terrain hypothesis as features (90.8 %); entropy
criterion, log2 features, two-sample leaves, balanced class weights, random forest (90.4-90.8 %).
Against 91.65 % with the MIXED stretches: the 30, 50 or 70 features of highest importance in each
training fold (90.8, 91.3, 91.4 %), and the fold's linear discriminants or 20 principal components
of the scaled features appended as oblique directions (91.5-91.6 %; grouped 73.3-73.6 %); balanced
class weights, now that the stretches unbalance the training set (91.55 %); each tree on a
bootstrap half of the windows (91.3 %); and further sorted window signals per side or summed
(wheel speeds 91.4 %, current sum and left-right difference 91.3 %), or the mean current per
wheel-speed band (91.35 %, grouped 73.65 %). Averaging each test window's probabilities with those
of its left-right mirror image gives 88.6 %: the forest uses which side reads what (on a skid-steer
robot, which side is the outer one in a turn), and a mirror image swaps them.
Even ASPHALT's probability scaled up by a factor tuned on the test folds themselves reaches only
91.0 %: its errors are turning windows at about 0.2 m/s whose currents match SNOW's, and straight
windows at FLOORING's one speed. FLOORING is driven only at 0.231 m/s, ASPHALT there for about
50 s in all (4 runs): of its 183 straight test windows at 0.225-0.24 m/s, 9 % are right (115 read
FLOORING), against 96 % of its straights above 0.45 m/s, though their current is 1.3 A above
FLOORING's. A forest without the kinematic features (speeds, acceleration, yaw rates, motion
fractions, mechanical power) reaches 87.7 %, and soft votes of it with this one 89.9-90.5 %: speed
tells more windows apart than it confuses.

Two levels of sample are scored in every fold. *Per window*: each 1.7 s window is one test
sample, as in the authors' code (``augment_data`` windows the test partitions too and the CNN
classifies each window; its spectrogram uses 0.4 s Hamming sub-windows inside the 1.7 s window),
so this is the figure comparable with their 93.96 %. *Per partition*: each 5 s partition is one
test sample, decided from every 1.7 s window inside it (mean of the window class probabilities):
the robot's decision every 5 s, not the authors' protocol.

Metrics are computed from the confusion matrix here (accuracy, per-class precision and recall),
so the numbers in the report are exactly the ones the matrix shows.

MIXED run (labelled row by row): a classifier trained on every labelled run classifies a window
at every sample; window probabilities are averaged over the centred 5 s partition span, and the
label sequence is decoded with a switching penalty (``segment.viterbi_labels``). Terrain
transitions are located along the path (distance travelled from the wheel speeds, position by
dead reckoning, eq. (16)-(18)) and matched to the labelled ones within a tolerance in metres of
path; precision and recall are reported for the default penalty and for a sweep of penalties.
Precision is over the predicted transitions the labels can judge (``match_transitions``); those
inside long unlabelled stretches are counted apart, as ``n_unjudged_predictions``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import uniform_filter1d
from sklearn.ensemble import ExtraTreesClassifier
from threadpoolctl import threadpool_limits

from services.estimator.dataset.features import feature_names, run_window_features, wheel_signals
from services.estimator.dataset.protocol import (
    PARTITION_S,
    WINDOW_S,
    Partitions,
    Windows,
    grouped_folds,
    labelled_stretch_windows,
    partition_runs,
    place_windows,
    published_folds,
    samples_for,
    windows_in,
)
from services.estimator.dataset.reader import Dataset, DatasetMapping, WheelRun
from services.estimator.dataset.segment import viterbi_labels
from services.estimator.profile import RobotProfile

CLASSIFIER_NAME = "ExtraTreesClassifier(n_estimators=300, max_features='sqrt')"
FoldProgress = Callable[[str], None]
"""Called after each fold of one protocol with the step's name."""
Progress = Callable[[str, int], None]
"""Called after each step of a whole evaluation with the step's name and the number of steps in
all, so that a progress bar sizes itself from the same folds that the evaluation runs."""
# Prior of the MIXED decoding, fixed before looking at the run: one terrain lasts about 30 s of
# driving, so a change per sample has prior probability period / 30 s and costs log(30 s / period).
TERRAIN_STRETCH_S = 30.0
SWITCH_COST_SWEEP = (0.0, 2.0, 5.0, 10.0, 20.0, 40.0)


def make_classifier(seed: int) -> ExtraTreesClassifier:
    return ExtraTreesClassifier(n_estimators=300, max_features="sqrt", n_jobs=1, random_state=seed)


def _ratio(count: float, total: float) -> float | None:
    """count / total, or None when there is nothing to count (an undefined rate, null in JSON)."""
    return float(count / total) if total else None


def classification_metrics(y_true: np.ndarray, y_pred: np.ndarray, labels: list[str]) -> dict:
    """Accuracy, per-class precision/recall/support and the confusion matrix (rows = truth).

    A ratio with nothing to divide by (no sample; a class never predicted, or never true) is
    None, not 0: it is undefined, and a 0 would read as a measured failure."""
    index = {label: i for i, label in enumerate(labels)}
    confusion = np.zeros((len(labels), len(labels)), dtype=np.int64)
    np.add.at(confusion, ([index[t] for t in y_true], [index[p] for p in y_pred]), 1)
    predicted = confusion.sum(axis=0)
    support = confusion.sum(axis=1)
    per_class = {
        label: {
            "precision": _ratio(confusion[i, i], predicted[i]),
            "recall": _ratio(confusion[i, i], support[i]),
            "support": int(support[i]),
        }
        for i, label in enumerate(labels)
    }
    total = int(confusion.sum())
    return {
        "accuracy": _ratio(np.trace(confusion), total),
        "per_class": per_class,
        "labels": labels,
        "confusion_matrix": confusion.tolist(),
    }


@dataclass(frozen=True)
class PreparedDataset:
    """Every run's window features at every start, with the protocol's partitions and windows;
    the row-labelled runs (``mixed_runs``) with their window features at every start
    (``mixed_features``), and the windows of their labelled stretches (``stretch_features`` rows,
    ``stretch_labels``), which only ever train. ``skipped_runs`` names each run too short to use and
    why (``{"run", "source", "reason"}``), so that no run, nor a whole terrain, drops out unseen."""

    runs: list[WheelRun]
    features: list[np.ndarray]
    partitions: Partitions
    windows: Windows
    labels: list[str]
    feature_names: list[str]
    sample_period_s: float
    stretch_features: np.ndarray
    stretch_labels: np.ndarray
    mixed_runs: list[WheelRun]
    mixed_features: list[np.ndarray]
    skipped_runs: list[dict] = field(default_factory=list)

    def window_matrix(self, index: np.ndarray) -> np.ndarray:
        w = self.windows
        if index.size == 0:
            return np.empty((0, len(self.feature_names)))
        return np.vstack([self.features[r][s] for r, s in zip(w.run_index[index], w.start[index])])

    @property
    def window_labels(self) -> np.ndarray:
        """Each window's terrain as ``str``, the type the classifier is trained and scored with."""
        return self.windows.label.astype(str)

    def training_set(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Feature rows and labels of windows ``index``: what the row-labelled runs' classifier trains on."""
        return self.window_matrix(index), self.windows.label[index].astype(str)

    def partition_training_set(
        self, partitions: np.ndarray, *, with_stretches: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """Every 1.7 s window start inside each of ``partitions`` (a one-sample stride, not the
        protocol's class-balanced placement) with its partition's terrain, then every stretch window
        with ``with_stretches``: what a protocol fold trains on. Its classes are unbalanced (a terrain
        with more partitions gives more windows), so ``_fit_predict(..., equal_priors=True)`` divides
        the training class frequencies back out of the forest's probabilities."""
        x = self.partition_window_matrix(partitions)
        y = np.repeat(self.partitions.label[partitions].astype(str), self.windows_per_partition)
        if with_stretches:
            return np.vstack([x, self.stretch_features]), np.concatenate([y, self.stretch_labels])
        return x, y

    @property
    def windows_per_partition(self) -> int:
        """Window starts inside one partition at a one-sample stride."""
        return self.partitions.length - self.windows.length + 1

    def partition_window_matrix(self, partitions: np.ndarray) -> np.ndarray:
        """Every 1.7 s window inside each of ``partitions``, partition after partition."""
        p, n = self.partitions, self.windows_per_partition
        return np.vstack([self.features[p.run_index[i]][p.start[i] : p.start[i] + n] for i in partitions])


def _long_enough(runs: list[WheelRun], n_samples: int, unit: str) -> tuple[list[WheelRun], list[dict]]:
    """The runs of at least ``n_samples`` (one ``unit``), and a ``skipped_runs`` entry for each shorter one."""
    reason = f"shorter than one {unit} ({n_samples} samples)"
    skipped = [
        {"run": run.run_id, "source": run.source, "reason": f"{run.n_samples} samples, {reason}"}
        for run in runs
        if run.n_samples < n_samples
    ]
    return [run for run in runs if run.n_samples >= n_samples], skipped


def prepare(dataset: Dataset, mapping: DatasetMapping, profile: RobotProfile) -> PreparedDataset:
    period = mapping.timing.sample_period_s
    window = samples_for(WINDOW_S, period)
    partition = samples_for(PARTITION_S, period)
    runs, skipped = _long_enough(dataset.runs, partition, f"{PARTITION_S} s partition")
    long_mixed, skipped_mixed = _long_enough(dataset.mixed, window, f"{WINDOW_S} s window")
    if not runs:
        raise ValueError(f"{dataset.root}: no run is as long as one {PARTITION_S} s partition ({partition} samples)")

    def window_features(run: WheelRun) -> np.ndarray:
        return run_window_features(wheel_signals(run, profile, mapping.current, period), window)

    features = [window_features(run) for run in runs]
    terrains = sorted({r.terrain for r in runs})
    names = feature_names(window, period)
    mixed_runs = [run for run in long_mixed if run.row_labels is not None]
    mixed_features = [window_features(run) for run in mixed_runs]
    # Row labels naming a terrain that no run has are never tested, so they do not train either.
    stretch_features, stretch_labels = [np.empty((0, len(names)))], [np.empty(0, str)]
    for run, run_features in zip(mixed_runs, mixed_features):
        starts, labels = labelled_stretch_windows(run.row_labels, window)
        known = np.isin(labels, terrains)
        stretch_features.append(run_features[starts[known]])
        stretch_labels.append(labels[known])
    partitions = partition_runs([r.n_samples for r in runs], [r.terrain for r in runs], partition)
    return PreparedDataset(
        runs=runs,
        features=features,
        partitions=partitions,
        windows=place_windows(partitions, window),
        labels=terrains,
        feature_names=names,
        sample_period_s=period,
        stretch_features=np.vstack(stretch_features),
        stretch_labels=np.concatenate(stretch_labels),
        mixed_runs=mixed_runs,
        mixed_features=mixed_features,
        skipped_runs=skipped + skipped_mixed,
    )


def _fit_predict(
    x_train: np.ndarray, y_train: np.ndarray, seed: int, *x_tests: np.ndarray, equal_priors: bool = False
) -> tuple[np.ndarray, list[np.ndarray]]:
    """The classes of the classifier fitted on ``(x_train, y_train)`` and its class probabilities of
    each of ``x_tests``. One function for the protocol folds and the row-labelled runs, so both fit
    and predict alike: on one thread (BLAS and OpenMP pools too), as the README's CPU times were taken.

    With ``equal_priors`` each class's probability is divided by its frequency in ``y_train`` and each
    row normalised again (Bayes' rule back to equal class priors): the protocol's test windows are
    class-balanced, a training set of every window start is not. Fully grown trees have pure leaves,
    so class weights in the fit do not rebalance them (89.6 %); this correction of the averaged votes
    does."""
    with threadpool_limits(1):
        model = make_classifier(seed).fit(x_train, y_train)
        classes = np.asarray(model.classes_)
        probas = [model.predict_proba(x) for x in x_tests]
    if equal_priors:
        prior = np.array([np.mean(y_train == c) for c in classes])
        probas = [p / prior for p in probas]
        probas = [p / p.sum(axis=1, keepdims=True) for p in probas]
    return classes, probas


def _pooled_metrics(folds: list[tuple[np.ndarray, np.ndarray]], labels: list[str]) -> tuple[dict, list[float]]:
    """``classification_metrics`` over every fold's ``(truth, predicted)`` together, and each fold's accuracy."""
    truth, predicted = (np.concatenate(column) for column in zip(*folds))
    return classification_metrics(truth, predicted, labels), [float(np.mean(p == t)) for t, p in folds]


def protocol_folds(
    prepared: PreparedDataset, protocol: str, n_folds: int, seed: int
) -> list[tuple[np.ndarray, np.ndarray]]:
    """(train, test) partition indices of each fold of ``protocol`` ("published" or "grouped")."""
    parts = prepared.partitions
    if protocol == "published":
        return published_folds(parts, n_folds, seed)
    if protocol == "grouped":
        return grouped_folds(parts, np.array([r.run_id for r in prepared.runs]), n_folds, seed)
    raise ValueError(f"unknown protocol {protocol!r} (published or grouped)")


def evaluate_protocol(
    prepared: PreparedDataset,
    protocol: str,
    folds: list[tuple[np.ndarray, np.ndarray]],
    *,
    seed: int = 0,
    train_on_stretches: bool = False,
    progress: FoldProgress | None = None,
) -> dict:
    """Cross-validated metrics over all windows of ``folds`` (``protocol_folds(prepared, protocol,
    ...)``); with ``train_on_stretches`` every fold also trains on the row-labelled runs' stretch
    windows."""
    parts = prepared.partitions
    run_ids = np.array([r.run_id for r in prepared.runs])
    y = prepared.window_labels
    y_part = parts.label.astype(str)
    n_per_part = prepared.windows_per_partition
    window_folds, partition_folds, shared_runs = [], [], 0
    for k, (train_parts, test_parts) in enumerate(folds):
        test = windows_in(prepared.windows, test_parts)
        shared_runs += len(set(run_ids[parts.run_index[train_parts]]) & set(run_ids[parts.run_index[test_parts]]))
        x_train, y_train = prepared.partition_training_set(train_parts, with_stretches=train_on_stretches)
        classes, (proba, part_proba) = _fit_predict(
            x_train, y_train, seed + k, prepared.window_matrix(test), prepared.partition_window_matrix(test_parts),
            equal_priors=True,
        )
        window_folds.append((y[test], classes[proba.argmax(axis=1)]))
        part_pred = classes[part_proba.reshape(len(test_parts), n_per_part, -1).mean(axis=1).argmax(axis=1)]
        partition_folds.append((y_part[test_parts], part_pred))
        if progress:
            progress(f"{protocol}{' + stretches' if train_on_stretches else ''} fold {k + 1}/{len(folds)}")
    report, fold_accuracy = _pooled_metrics(window_folds, prepared.labels)
    per_partition, part_fold_accuracy = _pooled_metrics(partition_folds, prepared.labels)
    per_partition.update(fold_accuracy=part_fold_accuracy, windows_per_partition=n_per_part)
    report.update(
        protocol=protocol,
        n_folds=len(folds),
        fold_accuracy=fold_accuracy,
        n_windows=int(sum(len(t) for t, _ in window_folds)),
        n_partitions=len(parts),
        n_runs=len(prepared.runs),
        run_fold_overlaps=shared_runs,
        n_stretch_training_windows=int(prepared.stretch_labels.size) if train_on_stretches else 0,
        per_partition=per_partition,
    )
    return report


def path_distance_m(
    run: WheelRun, sample_period_s: float, track_width_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cumulative distance travelled and the dead-reckoned x, y (eq. (16)-(18)), per sample."""
    v = run.speed_mps.mean(axis=1)
    yaw_rate = (run.speed_mps[1:, 1] - run.speed_mps[1:, 0]) / track_width_m
    yaw = np.concatenate([[0.0], np.cumsum(yaw_rate * sample_period_s)])
    mid_yaw = np.concatenate([[0.0], 0.5 * (yaw[1:] + yaw[:-1])])
    step = v * sample_period_s
    step[0] = 0.0
    return np.cumsum(np.abs(step)), np.cumsum(step * np.cos(mid_yaw)), np.cumsum(step * np.sin(mid_yaw))


def _segments(labels: np.ndarray) -> list[tuple[int, int, str]]:
    """Maximal runs of one non-empty label: (first sample, last sample, label)."""
    out: list[tuple[int, int, str]] = []
    for i, lab in enumerate(labels):
        if not lab:
            continue
        if out and out[-1][2] == lab and out[-1][1] == i - 1:
            out[-1] = (out[-1][0], i, lab)
        else:
            out.append((i, i, lab))
    return out


def labelled_transitions(row_labels: np.ndarray, distance_m: np.ndarray) -> list[dict]:
    """Changes of terrain between consecutive labelled stretches, placed mid-gap along the path."""
    segs = _segments(row_labels)
    out = []
    for (_, end, a), (start, _, b) in zip(segs, segs[1:]):
        if a != b:
            distance = float(0.5 * (distance_m[end] + distance_m[start]))
            out.append({"from": a, "to": b, "distance_m": distance, "sample": (end + start) // 2})
    return out


def _changes(labels: np.ndarray, distance_m: np.ndarray, first: int, last: int) -> list[dict]:
    """Every change of a sample label between samples ``first`` and ``last``, along the path."""
    return [
        {"from": labels[i - 1], "to": labels[i], "distance_m": float(distance_m[i]), "sample": int(i)}
        for i in range(first + 1, last + 1)
        if labels[i] != labels[i - 1]
    ]


def match_transitions(
    true_tr: list[dict], predicted_tr: list[dict], tolerance_m: float, labelled_distance_m: np.ndarray
) -> dict:
    """Match each labelled transition to the nearest unused predicted one into the same terrain
    within ``tolerance_m`` of path; recall = matched / labelled.

    Precision counts only the predictions that the labels can judge: a matched one, or one within
    ``tolerance_m`` of path of a labelled row (``labelled_distance_m``, the path distance of every
    labelled row). A change predicted inside an unlabelled stretch, farther than that from any
    label, may be a real change nobody labelled: it is counted in ``n_unjudged_predictions``, not
    as a false positive (on BorealTC's MIXED run 59 % of the rows are unlabelled). Rates without
    anything to divide by are None.
    """
    errors, used = [], set()
    for tr in true_tr:
        best = min(
            (j for j in range(len(predicted_tr)) if j not in used and predicted_tr[j]["to"] == tr["to"]),
            key=lambda j: abs(predicted_tr[j]["distance_m"] - tr["distance_m"]),
            default=None,
        )
        if best is not None and abs(predicted_tr[best]["distance_m"] - tr["distance_m"]) <= tolerance_m:
            used.add(best)
            errors.append(abs(predicted_tr[best]["distance_m"] - tr["distance_m"]))
    near_label = [
        labelled_distance_m.size > 0 and float(np.min(np.abs(labelled_distance_m - tr["distance_m"]))) <= tolerance_m
        for tr in predicted_tr
    ]
    judged = sum(1 for j, near in enumerate(near_label) if near or j in used)
    return {
        "n_predicted_transitions": len(predicted_tr),
        "n_unjudged_predictions": len(predicted_tr) - judged,
        "transitions_found": len(errors),
        "transition_recall": _ratio(len(errors), len(true_tr)),
        "transition_precision": _ratio(len(errors), judged),
        "transition_median_error_m": float(np.median(errors)) if errors else None,
    }


def evaluate_mixed(
    prepared: PreparedDataset,
    index: int,
    profile: RobotProfile,
    *,
    seed: int = 0,
    transition_tolerance_m: float = 5.0,
) -> dict:
    """Classify row-labelled run ``prepared.mixed_runs[index]`` along its path; report sample
    accuracy and transitions (None where the run has no labelled row or no labelled change)."""
    run, feats = prepared.mixed_runs[index], prepared.mixed_features[index]
    period = prepared.sample_period_s
    window = prepared.windows.length
    classes, (proba,) = _fit_predict(*prepared.training_set(np.arange(prepared.windows.label.size)), seed, feats)
    # The 5 s decision: mean probability of the windows inside the centred partition span.
    partition_proba = uniform_filter1d(proba, size=prepared.windows_per_partition, axis=0, mode="nearest")
    switch_cost = float(np.log(TERRAIN_STRETCH_S / period))
    centre = np.arange(feats.shape[0]) + window // 2
    distance_m, _, _ = path_distance_m(run, period, profile.body.track_width_m)
    true_tr = labelled_transitions(run.row_labels, distance_m)
    labelled_distance_m = distance_m[run.row_labels != ""]

    def sample_labels(class_index: np.ndarray) -> np.ndarray:
        labels = np.full(run.n_samples, "", dtype=object)
        labels[centre] = classes[class_index]
        return labels

    def transitions(labels: np.ndarray) -> dict:
        predicted = _changes(labels, distance_m, centre[0], centre[-1])
        return match_transitions(true_tr, predicted, transition_tolerance_m, labelled_distance_m)

    raw_label = sample_labels(proba.argmax(axis=1))
    decoded = sample_labels(viterbi_labels(partition_proba, switch_cost))
    labelled = (run.row_labels != "") & (raw_label != "")
    truth = run.row_labels[labelled].astype(str)
    labels = sorted(set(prepared.labels) | set(truth))
    decoded_metrics = classification_metrics(truth, decoded[labelled].astype(str), labels)

    def accuracy(sample_label: np.ndarray) -> float | None:
        return _ratio(np.sum(sample_label[labelled].astype(str) == truth), truth.size)

    sweep = []
    for cost in SWITCH_COST_SWEEP:
        swept = sample_labels(viterbi_labels(partition_proba, cost))
        sweep.append({"switch_cost": cost, "accuracy": accuracy(swept), **transitions(swept)})
    return {
        "run": run.run_id,
        "n_labelled_samples": int(labelled.sum()),
        "path_length_m": float(distance_m[-1]),
        "terrain_stretch_s": TERRAIN_STRETCH_S,
        "switch_cost": switch_cost,
        "accuracy_raw_windows": accuracy(raw_label),
        "accuracy_decoded": decoded_metrics["accuracy"],
        "decoded": decoded_metrics,
        "transition_tolerance_m": transition_tolerance_m,
        "n_true_transitions": len(true_tr),
        "raw_windows": transitions(raw_label),
        **transitions(decoded),
        "switch_cost_sweep": sweep,
    }


def evaluate_dataset(
    dataset: Dataset,
    mapping: DatasetMapping,
    profile: RobotProfile,
    *,
    protocols: tuple[str, ...] = ("published", "grouped"),
    n_folds: int = 5,
    seed: int = 0,
    progress: Progress | None = None,
) -> dict:
    """The whole report: each protocol, each again trained on the labelled stretches too (when the
    dataset has row-labelled runs), the row-labelled runs, and the headline accuracies last."""
    prepared = prepare(dataset, mapping, profile)
    report: dict = {
        "dataset": mapping.name,
        "classifier": CLASSIFIER_NAME,
        "seed": seed,
        "window_s": WINDOW_S,
        "partition_s": PARTITION_S,
        "sample_period_s": mapping.timing.sample_period_s,
        "n_features": len(prepared.feature_names),
        "terrains": prepared.labels,
        "rejected_files": dataset.rejected,
        "skipped_runs": prepared.skipped_runs,
        "protocols": {},
    }
    stretch_variants = (False, True) if prepared.stretch_labels.size else (False,)
    variants = [(protocol, stretches) for protocol in protocols for stretches in stretch_variants]
    folds = {protocol: protocol_folds(prepared, protocol, n_folds, seed) for protocol in protocols}
    total = sum(len(folds[protocol]) for protocol, _ in variants) + len(prepared.mixed_runs)

    def step(name: str) -> None:
        if progress:
            progress(name, total)

    for protocol, stretches in variants:
        report["protocols"][f"{protocol}_with_stretches" if stretches else protocol] = evaluate_protocol(
            prepared, protocol, folds[protocol], seed=seed, train_on_stretches=stretches, progress=step
        )
    report["mixed"] = []
    for k, run in enumerate(prepared.mixed_runs):
        report["mixed"].append(evaluate_mixed(prepared, k, profile, seed=seed))
        step(f"mixed run {run.run_id}")
    for protocol, key in (("published", "accuracy_published_protocol"), ("grouped", "accuracy_grouped_by_run")):
        result = report["protocols"].get(f"{protocol}_with_stretches")
        report[f"{key}_with_stretches"] = result["accuracy"] if result else None
        result = report["protocols"].get(protocol)
        report[f"{key}_per_partition"] = result["per_partition"]["accuracy"] if result else None
        report[key] = result["accuracy"] if result else None
    return report
