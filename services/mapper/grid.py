"""The fusion core of the fleet map: a sparse grid of terrain cells, pure and in memory.

- Rasterisation: a window's path (map frame) is turned into the exact set of cells it crosses
  (`rasterise_polyline`, an integer DDA; cells are half-open squares).
- Class evidence per cell is a Dirichlet: each observation adds ``w * p_k`` to label k's count
  (as elevation_mapping_cupy fuses semantic classes); the posterior mean with a uniform prior of
  ``prior_count`` per known label gives the cell's probabilities.
- C_r per cell is a drift-weighted running mean and variance (weighted Welford). C_r (eq. (6)) is
  dimensionless, so robots of different mass and wheel size fuse into one figure.
- Drift: odometry error grows with distance driven since the last absolute fix; elevation_mapping
  adds the robot's motion variance to a cell's variance, i.e. the weight of a measurement falls like
  ``1 / sigma^2``. With position error growing roughly linearly in distance, ``sigma^2 ~ d^2``, so
  an observation made ``d`` metres after a fix gets ``w = 1 / (1 + (d / d0)^2)`` (full weight right
  after a fix, half at ``d0``), and none beyond ``d_max``, where the cell it names is no longer
  trustworthy (REP-105: odom drifts without bound).
- Sparse tiles: cells live in ``tile_size_cells``-square tiles created on first touch, so the map
  has no fixed size or origin, and a box query visits only the tiles it overlaps.
- Batches: the mapper fuses thousands of observations at once, so rasterisation (`rasterise_paths`)
  and the cell updates (`TerrainGrid.fuse`) work on whole batches in numpy: a batch's contributions
  to each cell are first reduced to one weighted sum, mean and M2 per cell, then merged into the
  cell with the parallel form of Welford's update (Chan et al.), which equals applying them one by one
  up to rounding. Python runs once per touched cell, not once per (observation, cell).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from itertools import chain

import numpy as np

UNKNOWN = "unknown"
POSITION_QUANTUM_M = 1e-6
"""Path points are rounded to 1 um before rasterising; on that lattice the rasterisation is exact."""

CellIndex = tuple[int, int]


def drift_weights(distance_since_fix_m: np.ndarray, reference_m: float, max_m: float) -> np.ndarray:
    """``1 / (1 + (d / d0)^2)`` for ``0 <= d <= d_max``, else 0 (also for NaN), elementwise."""
    d = np.asarray(distance_since_fix_m, dtype=np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        w = 1.0 / (1.0 + (d / reference_m) ** 2)
        return np.where((d >= 0) & (d <= max_m), w, 0.0)


def drift_weight(distance_since_fix_m: float, reference_m: float, max_m: float) -> float:
    """`drift_weights` of one distance."""
    return float(drift_weights(np.array([distance_since_fix_m], dtype=np.float64), reference_m, max_m)[0])


def resolution_quanta(resolution_m: float) -> int:
    """The cell size in quanta; the resolution must be a whole number of micrometres."""
    q = round(resolution_m / POSITION_QUANTUM_M) if math.isfinite(resolution_m) else 0
    if q <= 0 or abs(q * POSITION_QUANTUM_M - resolution_m) > 1e-12:
        raise ValueError(f"resolution {resolution_m!r} m must be a positive whole number of micrometres")
    return q


def _segment_cells(x0: int, y0: int, x1: int, y1: int, size: int, out: list[CellIndex]) -> None:
    """Append the cells crossed by the segment (x0,y0)-(x1,y1), integer coordinates, cell ``size``.

    A point belongs to cell ``(floor(x/size), floor(y/size))``. Moving in +x the segment enters the next
    column at the parameter where ``x`` reaches its boundary; moving in -x it leaves only after ``x``
    passes below the boundary. Event times are compared exactly by cross-multiplication, and an event
    on the positive side at the same time as one on the negative side happens first.
    """
    ix, iy = x0 // size, y0 // size
    out.append((ix, iy))
    dx, dy = x1 - x0, y1 - y0
    end_ix, end_iy = x1 // size, y1 // size
    sx = 1 if dx > 0 else -1
    sy = 1 if dy > 0 else -1
    adx, ady = abs(dx), abs(dy)
    while (ix, iy) != (end_ix, end_iy):
        # time to the next x event = num_x / adx; next y event = num_y / ady (in [0, 1]).
        if dx != 0:
            bx = (ix + 1) * size if sx > 0 else ix * size
            num_x = abs(bx - x0)
        if dy != 0:
            by = (iy + 1) * size if sy > 0 else iy * size
            num_y = abs(by - y0)
        if dx == 0:
            iy += sy
        elif dy == 0:
            ix += sx
        else:
            lhs, rhs = num_x * ady, num_y * adx  # compare num_x/adx with num_y/ady
            if lhs < rhs or (lhs == rhs and sx > 0 and sy < 0):
                ix += sx
            elif lhs > rhs or (lhs == rhs and sy > 0 and sx < 0):
                iy += sy
            else:
                ix += sx
                iy += sy
        out.append((ix, iy))


def group_rows(*columns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of equal ``columns`` (int arrays of one length) as groups: ``(first, inverse)``, where
    ``first[g]`` is the index of group g's first row and ``inverse[i]`` the group of row i; groups are
    in lexicographic order of the rows. A stable sort, cheaper than `np.unique` over rows."""
    order = np.lexsort(columns[::-1])
    same_as_previous = np.zeros(len(order), dtype=bool)
    same_as_previous[1:] = True
    for col in columns:
        sorted_col = col[order]
        same_as_previous[1:] &= sorted_col[1:] == sorted_col[:-1]
    new_group = ~same_as_previous
    inverse = np.empty(len(order), dtype=np.int64)
    inverse[order] = np.cumsum(new_group) - 1
    return order[new_group], inverse


def rasterise_paths(points_m: np.ndarray, path_of_point: np.ndarray, resolution_m: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cells crossed by many polylines at once: ``(path, ix, iy)`` int64 arrays, each cell once per
    path, in path order (first visit).

    ``points_m`` (n, 2) holds every path's points one path after the other (map frame, metres) and
    ``path_of_point`` (n,) the path index of each point (non-decreasing). Points are rounded to the
    1 um lattice. A segment whose end points share a row or a column cannot leave it (the square is
    convex), so its cells are a range, computed in numpy; only segments that change both row and
    column go through the exact integer DDA (`_segment_cells`), in Python.
    """
    size = resolution_quanta(resolution_m)
    empty = np.empty(0, dtype=np.int64)
    if len(points_m) == 0:
        return empty, empty, empty
    q = np.rint(np.asarray(points_m, dtype=np.float64).reshape(-1, 2) / POSITION_QUANTUM_M).astype(np.int64)
    path_of_point = np.asarray(path_of_point, dtype=np.int64)
    cx, cy = q[:, 0] // size, q[:, 1] // size
    n = len(q)
    same_path = path_of_point[1:] == path_of_point[:-1]
    seg = np.flatnonzero(same_path)  # segment k runs from point seg[k] to seg[k] + 1
    alone = np.ones(n, dtype=bool)  # a path of one point: its cell
    alone[seg] = False
    alone[seg + 1] = False
    x0, y0, x1, y1 = cx[seg], cy[seg], cx[seg + 1], cy[seg + 1]
    ranged = (x0 == x1) | (y0 == y1)
    rs = seg[ranged]
    lengths = np.abs(x1 - x0)[ranged] + np.abs(y1 - y0)[ranged] + 1
    first = np.repeat(np.cumsum(lengths) - lengths, lengths)
    step = np.arange(int(lengths.sum()), dtype=np.int64) - first
    owner = np.repeat(rs, lengths)
    parts_point = [owner, np.flatnonzero(alone)]
    parts_step = [step, np.zeros(int(alone.sum()), dtype=np.int64)]
    parts_ix = [cx[owner] + step * np.sign(cx[owner + 1] - cx[owner]), cx[alone]]
    parts_iy = [cy[owner] + step * np.sign(cy[owner + 1] - cy[owner]), cy[alone]]
    for i in seg[~ranged].tolist():
        cells: list[CellIndex] = []
        _segment_cells(int(q[i, 0]), int(q[i, 1]), int(q[i + 1, 0]), int(q[i + 1, 1]), size, cells)
        parts_point.append(np.full(len(cells), i, dtype=np.int64))
        parts_step.append(np.arange(len(cells), dtype=np.int64))
        arr = np.array(cells, dtype=np.int64)
        parts_ix.append(arr[:, 0])
        parts_iy.append(arr[:, 1])
    point, steps = np.concatenate(parts_point), np.concatenate(parts_step)
    order = np.lexsort((steps, point))
    path = path_of_point[point[order]]
    ix, iy = np.concatenate(parts_ix)[order], np.concatenate(parts_iy)[order]
    if bool(np.any(np.diff(seg) == 1)):
        # a path of three or more points visits its joints twice: keep each cell's first visit
        keep, _ = group_rows(path, ix, iy)
        keep.sort()
        path, ix, iy = path[keep], ix[keep], iy[keep]
    return path, ix, iy


def rasterise_polyline(points_m: np.ndarray | Iterable[tuple[float, float]], resolution_m: float) -> list[CellIndex]:
    """Every cell the polyline passes through, in path order, each once (a single point: its cell)."""
    pts = np.asarray(points_m if isinstance(points_m, np.ndarray) else list(points_m), dtype=np.float64)
    pts = pts.reshape(-1, 2)
    _, ix, iy = rasterise_paths(pts, np.zeros(len(pts), dtype=np.int64), resolution_m)
    return list(zip(ix.tolist(), iy.tolist()))


class CellState:
    """One cell: Dirichlet evidence, weighted C_r moments, count, last update, contributing robots."""

    __slots__ = ("evidence", "weight", "cr_mean", "cr_m2", "count", "last_update_unix_s", "robots")

    def __init__(self) -> None:
        self.evidence: dict[str, float] = {}
        self.weight = 0.0
        self.cr_mean = 0.0
        self.cr_m2 = 0.0
        self.count = 0
        self.last_update_unix_s = 0.0
        self.robots: set[str] = set()

    def merge(self, weight: float, cr_mean: float, cr_m2: float, count: int, now_unix_s: float) -> None:
        """Fold in ``count`` observations of total weight ``weight`` > 0 whose weighted C_r mean and sum of
        weighted squared deviations are ``cr_mean`` and ``cr_m2`` (the parallel form of weighted Welford;
        for one observation ``cr_m2`` is 0 and this is the one-by-one update)."""
        total = self.weight + weight
        delta = cr_mean - self.cr_mean
        self.cr_mean += delta * weight / total
        self.cr_m2 += cr_m2 + delta * delta * self.weight * weight / total
        self.weight = total
        self.count += count
        self.last_update_unix_s = max(self.last_update_unix_s, now_unix_s)

    @property
    def cr_var(self) -> float:
        """Weighted (population) variance of C_r."""
        return max(self.cr_m2 / self.weight, 0.0) if self.weight > 0 else 0.0

    def probabilities(self, labels: Iterable[str], prior_count: float) -> dict[str, float]:
        """Posterior mean of the Dirichlet over ``labels`` (the map's known labels)."""
        get = self.evidence.get
        alphas = {name: get(name, 0.0) + prior_count for name in (labels or self.evidence)}
        total = sum(alphas.values())
        if total <= 0:
            return {name: 1.0 / len(alphas) for name in alphas}
        return {name: a / total for name, a in alphas.items()}

    def label(self) -> str:
        """The label with the most evidence (``unknown`` when there is none)."""
        if len(self.evidence) < 2:
            return next(iter(self.evidence), UNKNOWN)
        return max(sorted(self.evidence), key=self.evidence.__getitem__)


class TerrainGrid:
    """Sparse tiles of `CellState`; cell ``(ix, iy)`` covers ``[ix*r, (ix+1)*r) x [iy*r, (iy+1)*r)``."""

    def __init__(self, resolution_m: float, *, tile_size_cells: int = 64, prior_count: float = 1.0) -> None:
        self._size_quanta = resolution_quanta(resolution_m)
        if tile_size_cells <= 0:
            raise ValueError("tile_size_cells must be positive")
        self.resolution_m = float(resolution_m)
        self.tile_size_cells = int(tile_size_cells)
        self.prior_count = float(prior_count)
        self.tiles: dict[CellIndex, dict[CellIndex, CellState]] = {}
        self.labels: dict[str, None] = {}
        self.cell_count = 0

    def _tile_of(self, ix: int, iy: int) -> CellIndex:
        return ix // self.tile_size_cells, iy // self.tile_size_cells

    def get(self, ix: int, iy: int) -> CellState | None:
        tile = self.tiles.get(self._tile_of(ix, iy))
        return None if tile is None else tile.get((ix, iy))

    def cell(self, ix: int, iy: int) -> CellState:
        """The cell, created empty on first touch."""
        return self._cell_in(self._tile_of(ix, iy), (ix, iy))

    def _cell_in(self, tile_key: CellIndex, key: CellIndex) -> CellState:
        """`cell` with its tile already known (`fuse` computes a batch's tiles in numpy)."""
        tile = self.tiles.get(tile_key)
        if tile is None:
            tile = self.tiles[tile_key] = {}
        state = tile.get(key)
        if state is None:
            state = tile[key] = CellState()
            self.cell_count += 1
        return state

    def note_labels(self, labels: Iterable[str]) -> None:
        for label in labels:
            self.labels.setdefault(label, None)

    def apply(
        self, cells: Iterable[CellIndex], weight: float, cr: float, probabilities: Mapping[str, float],
        robot_id: str, now_unix_s: float,
    ) -> list[CellIndex]:
        """Fuse one observation into each of ``cells``; returns the cells changed (none if weight is 0)."""
        if weight <= 0:
            return []
        idx = np.array(list(cells), dtype=np.int64).reshape(-1, 2)
        return self.fuse(np.zeros(len(idx), dtype=np.int64), idx[:, 0], idx[:, 1], np.array([weight]),
                         np.array([cr]), [probabilities], [robot_id], now_unix_s)

    def fuse(
        self, hit_obs: np.ndarray, hit_ix: np.ndarray, hit_iy: np.ndarray, weights: np.ndarray, crs: np.ndarray,
        probabilities: Sequence[Mapping[str, float]], robot_ids: Sequence[str], now_unix_s: float,
    ) -> list[CellIndex]:
        """Fuse a batch of observations: observation ``k`` (drift weight ``weights[k]`` > 0, C_r ``crs[k]``,
        class ``probabilities[k]``, robot ``robot_ids[k]``) adds to each cell ``(hit_ix[h], hit_iy[h])``
        with ``hit_obs[h] == k``. Returns the changed cells (sorted)."""
        if len(hit_obs) == 0:
            return []
        self.note_labels(dict.fromkeys(chain.from_iterable(probabilities)))
        labels = list(self.labels)
        column = {label: j for j, label in enumerate(labels)}
        entries = [(k, column[label], p) for k, probs in enumerate(probabilities) for label, p in probs.items() if p > 0]
        ent_obs, ent_col, ent_p = zip(*entries) if entries else ((), (), ())
        robot_index: dict[str, int] = {}
        obs_robot = np.array([robot_index.setdefault(r, len(robot_index)) for r in robot_ids], dtype=np.int64)

        first, inv = group_rows(hit_ix, hit_iy)
        n_cells, n_labels, n_robots = len(first), len(labels), len(robot_index)
        w, cr = np.asarray(weights, dtype=np.float64)[hit_obs], np.asarray(crs, dtype=np.float64)[hit_obs]
        w_sum = np.bincount(inv, w, n_cells)
        mean = np.bincount(inv, w * cr, n_cells) / w_sum
        m2 = np.bincount(inv, w * (cr - mean[inv]) ** 2, n_cells)
        count = np.bincount(inv, minlength=n_cells)
        # Dirichlet evidence: hit h adds w * p for every label entry of its observation
        ent_obs_a = np.array(ent_obs, dtype=np.int64)
        per_obs = np.bincount(ent_obs_a, minlength=len(probabilities))
        obs_first = np.cumsum(per_obs) - per_obs
        rep = per_obs[hit_obs]
        hit_rep = np.repeat(np.arange(len(hit_obs)), rep)
        entry = obs_first[hit_obs][hit_rep] + np.arange(int(rep.sum())) - np.repeat(np.cumsum(rep) - rep, rep)
        evidence = np.bincount(inv[hit_rep] * n_labels + np.array(ent_col, dtype=np.int64)[entry],
                               w[hit_rep] * np.array(ent_p, dtype=np.float64)[entry], n_cells * n_labels)
        cell_robot = np.sort(inv * n_robots + obs_robot[hit_obs])
        cell_robot = cell_robot[np.r_[True, cell_robot[1:] != cell_robot[:-1]]]  # np.unique, 15x faster

        names = list(robot_index)
        cell_ix, cell_iy = hit_ix[first], hit_iy[first]
        changed = list(zip(cell_ix.tolist(), cell_iy.tolist()))
        tile_keys = zip((cell_ix // self.tile_size_cells).tolist(), (cell_iy // self.tile_size_cells).tolist())
        states = []
        for key, tile_key, ws, mu, dev, n, ev in zip(changed, tile_keys, w_sum.tolist(), mean.tolist(), m2.tolist(),
                                                     count.tolist(), evidence.reshape(n_cells, n_labels).tolist()):
            state = self._cell_in(tile_key, key)
            state.merge(ws, mu, dev, n, now_unix_s)
            evidence_of = state.evidence
            for j, value in enumerate(ev):
                if value > 0:
                    evidence_of[labels[j]] = evidence_of.get(labels[j], 0.0) + value
            states.append(state)
        for c, r in zip((cell_robot // n_robots).tolist(), (cell_robot % n_robots).tolist()):
            states[c].robots.add(names[r])
        return changed

    def cell_range(self, x0_m: float, y0_m: float, x1_m: float, y1_m: float) -> tuple[int, int, int, int]:
        """Inclusive index range ``(ix0, iy0, ix1, iy1)`` of the cells the box overlaps with positive area.

        Cells are half-open, ``[ix r, (ix + 1) r)``, so a far edge exactly on a cell boundary does not
        take in the next cell (``0,0,1,1`` at 0.25 m is 4 x 4 cells, not 5 x 5); a box of zero width
        or height still gets the one cell its edge lies in. Computed on the 1 um lattice that
        `rasterise_paths` places points on, in integers: at a resolution that binary floating point
        cannot hold (0.1 m), ``floor(0.7 / 0.1)`` is 6 while the point 0.7 lies in cell 7."""
        size = self._size_quanta
        x0, y0, x1, y1 = (round(v / POSITION_QUANTUM_M) for v in (x0_m, y0_m, x1_m, y1_m))
        ix0, iy0 = x0 // size, y0 // size
        return ix0, iy0, max(ix0, -(-x1 // size) - 1), max(iy0, -(-y1 // size) - 1)

    def iter_box(self, ix0: int, iy0: int, ix1: int, iy1: int) -> Iterator[tuple[CellIndex, CellState]]:
        """Stored cells with ``ix0 <= ix <= ix1`` and ``iy0 <= iy <= iy1``, visiting only overlapping tiles."""
        t = self.tile_size_cells
        tx0, ty0, tx1, ty1 = ix0 // t, iy0 // t, ix1 // t, iy1 // t
        if (tx1 - tx0 + 1) * (ty1 - ty0 + 1) > len(self.tiles):
            tiles = [key for key in self.tiles if tx0 <= key[0] <= tx1 and ty0 <= key[1] <= ty1]
        else:
            tiles = [(tx, ty) for tx in range(tx0, tx1 + 1) for ty in range(ty0, ty1 + 1) if (tx, ty) in self.tiles]
        for key in sorted(tiles):
            for (ix, iy), state in sorted(self.tiles[key].items()):
                if ix0 <= ix <= ix1 and iy0 <= iy <= iy1:
                    yield (ix, iy), state

    def bounds(self) -> tuple[int, int, int, int] | None:
        """Inclusive index range of every stored cell, or None for an empty map."""
        if not self.cell_count:
            return None
        xs = [ix for tile in self.tiles.values() for ix, _ in tile]
        ys = [iy for tile in self.tiles.values() for _, iy in tile]
        return min(xs), min(ys), max(xs), max(ys)

    def layer_value(self, state: CellState, layer: str, labels: list[str]) -> float:
        """One cell's value in a dense layer (see `schemas.map.GridLayer`)."""
        if layer == "cr_mean":
            return state.cr_mean
        if layer == "cr_std":
            return math.sqrt(state.cr_var)
        if layer == "count":
            return float(state.count)
        if layer == "weight":
            return state.weight
        if layer == "last_update":
            return state.last_update_unix_s
        if layer == "label":
            return float(labels.index(state.label())) if state.label() in labels else -1.0
        probs = state.probabilities(labels, self.prior_count)
        if layer == "confidence":
            return probs.get(state.label(), 0.0)
        if layer.startswith("p:"):
            return probs.get(layer[2:], 0.0)
        raise ValueError(f"unknown layer {layer!r}")

    def dense(self, ix0: int, iy0: int, ix1: int, iy1: int, layer: str) -> list[float | None]:
        """Row-major values of ``layer`` over the index box, row 0 = ``iy0``; None where no cell."""
        width = ix1 - ix0 + 1
        values: list[float | None] = [None] * (width * (iy1 - iy0 + 1))
        labels = list(self.labels)
        for (ix, iy), state in self.iter_box(ix0, iy0, ix1, iy1):
            values[(iy - iy0) * width + (ix - ix0)] = self.layer_value(state, layer, labels)
        return values
