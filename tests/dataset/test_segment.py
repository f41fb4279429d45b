"""Decoding a terrain sequence with a switching penalty, and matching transitions along the path."""

from __future__ import annotations

import numpy as np
import pytest

from services.estimator.dataset.evaluate import match_transitions
from services.estimator.dataset.segment import viterbi_labels


def test_zero_switch_cost_is_the_per_sample_argmax():
    rng = np.random.default_rng(4)
    proba = rng.dirichlet(np.ones(3), size=50)
    assert viterbi_labels(proba, 0.0).tolist() == proba.argmax(axis=1).tolist()


def test_a_short_flicker_costs_less_than_two_switches():
    """Class 0 everywhere but 3 samples favour class 1 by log(0.7/0.3) = 0.85 nats each: the
    flicker saves 2.54 nats, so it survives a switch cost of 1 but not one of 2 (two switches)."""
    proba = np.tile([0.7, 0.3], (30, 1))
    proba[10:13] = [0.3, 0.7]
    gain = 3 * np.log(0.7 / 0.3)
    assert viterbi_labels(proba, 0.99 * gain / 2)[10:13].tolist() == [1, 1, 1]
    assert viterbi_labels(proba, 1.01 * gain / 2).tolist() == [0] * 30


def test_a_real_change_is_kept_at_its_sample():
    proba = np.vstack([np.tile([0.9, 0.1], (40, 1)), np.tile([0.2, 0.8], (40, 1))])
    path = viterbi_labels(proba, 20.0)
    assert path.tolist() == [0] * 40 + [1] * 40
    with pytest.raises(ValueError, match="switch_cost"):
        viterbi_labels(proba, -1.0)


def test_transitions_match_within_the_tolerance_and_into_the_same_terrain():
    true = [{"to": "SNOW", "distance_m": 10.0}, {"to": "ASPHALT", "distance_m": 50.0}]
    predicted = [
        {"to": "SNOW", "distance_m": 12.0},
        {"to": "FLOORING", "distance_m": 49.0},  # right place, wrong terrain: no match
        {"to": "ASPHALT", "distance_m": 56.0},  # right terrain, 6 m off: outside 5 m
        {"to": "SNOW", "distance_m": 90.0},
    ]
    labelled_m = np.arange(0.0, 100.0, 1.0)  # every metre of the path labelled: every prediction judged
    scores = match_transitions(true, predicted, 5.0, labelled_m)
    assert scores["transitions_found"] == 1 and scores["n_predicted_transitions"] == 4
    assert scores["transition_recall"] == 0.5 and scores["transition_precision"] == 0.25
    assert scores["n_unjudged_predictions"] == 0
    assert scores["transition_median_error_m"] == pytest.approx(2.0)


def test_predictions_deep_in_unlabelled_stretches_are_not_judged():
    """Labels cover 0-20 m and 60-100 m; the labelled change into ASPHALT sits mid-gap at 40 m.
    A prediction at 40 m matches it though 20 m from any label; 23 m is within 5 m of the label at
    20 m, a false positive; 35 m is 15 m from any label, not judged. Precision 1 / 2, not 1 / 3."""
    labelled_m = np.concatenate([np.arange(0.0, 20.5, 0.5), np.arange(60.0, 100.5, 0.5)])
    true = [{"to": "ASPHALT", "distance_m": 40.0}]
    predicted = [
        {"to": "SNOW", "distance_m": 23.0},
        {"to": "FLOORING", "distance_m": 35.0},
        {"to": "ASPHALT", "distance_m": 40.0},
    ]
    scores = match_transitions(true, predicted, 5.0, labelled_m)
    assert scores["transitions_found"] == 1 and scores["transition_recall"] == 1.0
    assert scores["n_unjudged_predictions"] == 1 and scores["transition_precision"] == 0.5
    nothing = match_transitions([], predicted, 5.0, np.empty(0))
    assert nothing["transition_recall"] is None and nothing["transition_precision"] is None
    assert nothing["n_unjudged_predictions"] == 3
