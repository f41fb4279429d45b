"""The fusion core: exact rasterisation, drift weights, Dirichlet evidence, weighted Welford, tiles."""

from __future__ import annotations

import math
import random
from fractions import Fraction

import numpy as np
import pytest

from services.mapper.grid import TerrainGrid, drift_weight, rasterise_polyline


def _interval(a, d, cell_lo, cell_hi):
    """The t-set of cell_lo <= a + d t < cell_hi as (lo, lo_closed, hi, hi_closed), or None if empty."""
    if d == 0:
        return (Fraction(-10), True, Fraction(10), True) if cell_lo <= a < cell_hi else None
    t_lo, t_hi = (cell_lo - a) / d, (cell_hi - a) / d
    return (t_lo, True, t_hi, False) if d > 0 else (t_hi, False, t_lo, True)


def _cells_by_definition(p0, p1, r) -> set[tuple[int, int]]:
    """Cells whose half-open square [i r, (i+1) r) x [j r, (j+1) r) holds a point of the segment,
    with exact rationals: intersect the t-intervals of both coordinates with [0, 1]."""
    (x0, y0), (x1, y1) = p0, p1
    found = set()
    lo_i, hi_i = sorted((math.floor(x0 / r), math.floor(x1 / r)))
    lo_j, hi_j = sorted((math.floor(y0 / r), math.floor(y1 / r)))
    for i in range(lo_i, hi_i + 1):
        for j in range(lo_j, hi_j + 1):
            parts = [_interval(x0, x1 - x0, i * r, (i + 1) * r), _interval(y0, y1 - y0, j * r, (j + 1) * r),
                     (Fraction(0), True, Fraction(1), True)]
            if None in parts:
                continue
            lo = max(p[0] for p in parts)
            lo_closed = all(p[1] for p in parts if p[0] == lo)
            hi = min(p[2] for p in parts)
            hi_closed = all(p[3] for p in parts if p[2] == hi)
            if lo < hi or (lo == hi and lo_closed and hi_closed):
                found.add((i, j))
    return found


@pytest.mark.parametrize(
    ("p0", "p1", "expected"),
    [
        ((0.1, 0.1), (0.9, 0.1), [(0, 0), (1, 0), (2, 0), (3, 0)]),
        ((0.0, 0.0), (0.5, 0.5), [(0, 0), (1, 1), (2, 2)]),  # through lattice corners: diagonal steps
        ((0.5, 0.0), (0.0, 0.5), [(2, 0), (1, 0), (1, 1), (0, 1), (0, 2)]),
        ((0.3, 0.3), (0.3, 0.3), [(1, 1)]),
        ((-0.1, -0.1), (0.1, 0.1), [(-1, -1), (0, 0)]),
        ((1.0, 0.1), (0.75, 0.1), [(4, 0), (3, 0)]),  # x = 0.75 exactly belongs to column 3
        ((0.5, 0.1), (0.75, 0.1), [(2, 0), (3, 0)]),  # and so does the end at x = 0.75 going +x
    ],
)
def test_rasterise_known_segments(p0, p1, expected):
    assert rasterise_polyline([p0, p1], 0.25) == expected


def test_rasterise_matches_exact_definition_on_random_segments():
    rng = random.Random(4)
    for _ in range(400):
        # points on a 1/80 m lattice so corner hits and boundary-aligned segments are frequent
        p0 = (rng.randint(-80, 80) / 80, rng.randint(-80, 80) / 80)
        p1 = (rng.randint(-80, 80) / 80, rng.randint(-80, 80) / 80)
        got = rasterise_polyline([p0, p1], 0.25)
        assert len(got) == len(set(got))
        exact = _cells_by_definition((Fraction(round(p0[0] * 80), 80), Fraction(round(p0[1] * 80), 80)),
                                     (Fraction(round(p1[0] * 80), 80), Fraction(round(p1[1] * 80), 80)), Fraction(1, 4))
        assert set(got) == exact, (p0, p1)
        # consecutive cells are 4- or 8-neighbours: the path is connected
        assert all(max(abs(a[0] - b[0]), abs(a[1] - b[1])) == 1 for a, b in zip(got, got[1:]))


def test_rasterise_polyline_joins_segments_without_repeats():
    cells = rasterise_polyline(np.array([[0.1, 0.1], [0.6, 0.1], [0.6, 0.6], [0.1, 0.1]]), 0.25)
    assert cells[:3] == [(0, 0), (1, 0), (2, 0)]
    assert len(cells) == len(set(cells))
    with pytest.raises(ValueError, match="micrometres"):
        rasterise_polyline([(0, 0)], 0.1234567)


def test_drift_weight_follows_the_documented_law():
    assert drift_weight(0.0, 200.0, 1000.0) == 1.0
    assert drift_weight(200.0, 200.0, 1000.0) == pytest.approx(0.5)
    assert drift_weight(600.0, 200.0, 1000.0) == pytest.approx(0.1)
    assert drift_weight(1000.1, 200.0, 1000.0) == 0.0
    assert drift_weight(float("nan"), 200.0, 1000.0) == 0.0


def test_weighted_welford_matches_numpy_and_dirichlet_counts():
    grid = TerrainGrid(0.25)
    rng = np.random.default_rng(1)
    crs = rng.normal(0.02, 0.004, 50)
    weights = rng.uniform(0.1, 1.0, 50)
    for i, (cr, w) in enumerate(zip(crs, weights)):
        probs = {"tar_road": 0.75, "gravel": 0.25} if i % 2 else {"tar_road": 1.0}
        grid.apply([(3, -2)], float(w), float(cr), probs, f"r{i % 3}", now_unix_s=100.0 + i)
    cell = grid.get(3, -2)
    mean = np.average(crs, weights=weights)
    assert cell.cr_mean == pytest.approx(mean, rel=1e-12)
    assert cell.cr_var == pytest.approx(np.average((crs - mean) ** 2, weights=weights), rel=1e-9)
    assert cell.count == 50 and cell.weight == pytest.approx(weights.sum())
    odd = weights[1::2].sum()
    assert cell.evidence["gravel"] == pytest.approx(0.25 * odd)
    assert cell.evidence["tar_road"] == pytest.approx(weights.sum() - 0.25 * odd)
    probs = cell.probabilities(grid.labels, grid.prior_count)
    total = weights.sum() + 2 * 1.0
    assert probs["gravel"] == pytest.approx((0.25 * odd + 1.0) / total)
    assert cell.label() == "tar_road" and cell.robots == {"r0", "r1", "r2"}
    assert cell.last_update_unix_s == 149.0


@pytest.mark.parametrize("resolution_m", [0.25, 0.1, 0.3])
def test_a_box_starting_at_a_cell_edge_starts_in_the_cell_a_point_there_is_rasterised_into(resolution_m):
    """At 0.1 m, floor(0.7 / 0.1) is 6 in floating point, while the point (0.7, 0.05) lies in cell 7
    (the 1 um lattice): a box from 0.7 to 1.0 m is cells 7-9, its far edge excluded."""
    grid = TerrainGrid(resolution_m)
    for k in range(1, 8):
        edge = round(k * resolution_m, 9)
        (cell,) = rasterise_polyline([(edge, 0.05)], resolution_m)
        assert grid.cell_range(edge, 0.0, edge + 3 * resolution_m, 0.05)[::2] == (cell[0], cell[0] + 2)


def test_sparse_tiles_box_queries_and_dense_layers():
    grid = TerrainGrid(0.25, tile_size_cells=4)
    grid.apply([(0, 0), (1, 0)], 1.0, 0.012, {"polished_cement": 1.0}, "a", 1.0)
    grid.apply([(1000, -1000)], 1.0, 0.12, {"sand": 1.0}, "b", 2.0)
    assert grid.cell_count == 3 and len(grid.tiles) == 2
    assert grid.bounds() == (0, -1000, 1000, 0)
    assert [k for k, _ in grid.iter_box(*grid.cell_range(0.0, 0.0, 0.3, 0.1))] == [(0, 0), (1, 0)]
    assert [k for k, _ in grid.iter_box(999, -1001, 1001, -999)] == [(1000, -1000)]
    assert grid.dense(0, 0, 2, 0, "cr_mean") == [0.012, 0.012, None]
    assert grid.dense(0, 0, 0, 0, "label") == [float(list(grid.labels).index("polished_cement"))]
    assert grid.dense(0, 0, 0, 0, "p:sand") == [pytest.approx(1 / 3)]
    assert grid.apply([(5, 5)], 0.0, 0.1, {"sand": 1.0}, "c", 3.0) == []
