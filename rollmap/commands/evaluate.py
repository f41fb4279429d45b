"""``rollmap evaluate``: how well the fleet's map matches the world it drove over.

Reads every mapped cell from a running API, looks up the true terrain at each cell centre in
the world file, and reports the fraction of labelled cells that match (``cell_accuracy``), the
coverage of the world's regions, and the per-terrain confusion. The last line printed is one
JSON object (``cell_accuracy``, ``cells_mapped`` and the rest).
"""

from __future__ import annotations

import argparse
import json
from collections import Counter, defaultdict
from dataclasses import dataclass

UNKNOWN = "unknown"
QUERY_SPAN_M = 64.0
"""Cells are fetched in squares of this side, so no single reply nears the mapper's cell cap."""


@dataclass(frozen=True)
class MapScore:
    """Agreement between mapped labels and the true terrain, per cell."""

    cells_mapped: int
    cells_correct: int
    cells_unknown: int
    cells_in_world: int
    cells_mapped_in_world: int
    confusion: dict[str, dict[str, int]]

    @property
    def cell_accuracy(self) -> float:
        return self.cells_correct / self.cells_mapped if self.cells_mapped else 0.0

    @property
    def coverage(self) -> float:
        return self.cells_mapped_in_world / self.cells_in_world if self.cells_in_world else 0.0

    def per_terrain_accuracy(self) -> dict[str, float]:
        return {truth: row.get(truth, 0) / sum(row.values()) for truth, row in self.confusion.items()}

    def to_dict(self) -> dict:
        return {
            "cell_accuracy": round(self.cell_accuracy, 6),
            "cells_mapped": self.cells_mapped,
            "cells_correct": self.cells_correct,
            "cells_unknown": self.cells_unknown,
            "coverage": round(self.coverage, 6),
            "cells_in_world": self.cells_in_world,
            "per_terrain_accuracy": {k: round(v, 6) for k, v in self.per_terrain_accuracy().items()},
            "confusion": self.confusion,
        }


def score_labels(mapped: list[str], truth: list[str], in_world: list[bool], cells_in_world: int) -> MapScore:
    """Score mapped labels against true terrains, cell by cell; ``unknown`` cells are not mapped."""
    confusion: dict[str, Counter] = defaultdict(Counter)
    unknown = mapped_in_world = 0
    for label, true, inside in zip(mapped, truth, in_world, strict=True):
        if label == UNKNOWN:
            unknown += 1
            continue
        confusion[true][label] += 1
        mapped_in_world += inside
    n_mapped = sum(sum(row.values()) for row in confusion.values())
    correct = sum(row.get(true, 0) for true, row in confusion.items())
    return MapScore(
        cells_mapped=n_mapped,
        cells_correct=correct,
        cells_unknown=unknown,
        cells_in_world=cells_in_world,
        cells_mapped_in_world=mapped_in_world,
        confusion={t: dict(sorted(row.items())) for t, row in sorted(confusion.items())},
    )


def fetch_cells(client, bbox: tuple[float, float, float, float]) -> list[dict]:
    """Every mapped cell in ``bbox`` through ``GET /v1/map/cells``, in squares of QUERY_SPAN_M."""
    import numpy as np

    x0, y0, x1, y1 = bbox
    seen: dict[tuple[int, int], dict] = {}
    for qx in np.arange(x0, x1, QUERY_SPAN_M):
        for qy in np.arange(y0, y1, QUERY_SPAN_M):
            box = f"{qx},{qy},{min(qx + QUERY_SPAN_M, x1)},{min(qy + QUERY_SPAN_M, y1)}"
            resp = client.get("/v1/map/cells", params={"bbox": box})
            resp.raise_for_status()
            body = resp.json()
            if body["truncated"]:
                raise RuntimeError(f"the cells reply for bbox {box} was truncated at {len(body['cells'])} cells")
            for cell in body["cells"]:
                seen[(cell["ix"], cell["iy"])] = cell
    return list(seen.values())


def evaluate(api_url: str, world_path: str | None, terrains_path: str | None = None) -> MapScore:
    import httpx
    import numpy as np

    from services.estimator.fleet_missions import world_bounds
    from services.estimator.twin.terrain import load_terrains
    from services.estimator.twin.world import load_world

    world = load_world(world_path)
    catalogue = load_terrains(terrains_path)
    world.compile(catalogue)  # an unknown terrain is an error naming the region, before the API is asked
    wx0, wy0, wx1, wy1 = world_bounds(world)
    with httpx.Client(base_url=api_url, timeout=30.0) as client:
        resp = client.get("/v1/map")
        resp.raise_for_status()
        meta = resp.json()
        res = float(meta["resolution_m"])
        box = meta["bbox"]
        if box is None:
            cells = []
        else:
            cells = fetch_cells(client, (box["x0_m"], box["y0_m"], box["x1_m"], box["y1_m"]))
    cx = np.array([(c["ix"] + 0.5) * res for c in cells], dtype=np.float64)
    cy = np.array([(c["iy"] + 0.5) * res for c in cells], dtype=np.float64)
    truth_idx = world.terrain_at(catalogue, cx, cy) if cells else np.zeros(0, dtype=np.int64)
    truth = [catalogue.names[int(i)] for i in truth_idx]
    inside = ((cx >= wx0) & (cx < wx1) & (cy >= wy0) & (cy < wy1)).tolist()
    n_world = int(np.floor(wx1 / res) - np.floor(wx0 / res)) * int(np.floor(wy1 / res) - np.floor(wy0 / res))
    return score_labels([c["label"] for c in cells], truth, inside, n_world)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="score the fleet's map against the world's true terrains",
        description="Fraction of mapped cells whose label matches the world's terrain, coverage and "
        "per-terrain confusion. The last line is one JSON object.",
    )
    p.add_argument("--api", required=True, help="base URL of a running rollmap API, e.g. http://127.0.0.1:8080")
    p.add_argument("--world", default=None, help="world TOML (default: the twin's default world)")
    p.add_argument("--terrains", default=None, help="terrain catalogue TOML (default: the twin's)")
    p.add_argument("--json", action="store_true", help="print only the JSON line")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import sys

    import httpx

    try:
        score = evaluate(args.api, args.world, args.terrains)
    except ValueError as exc:  # the world or terrain file (named in the message)
        print(f"rollmap evaluate: {exc}", file=sys.stderr)
        return 2
    except (httpx.HTTPError, RuntimeError) as exc:  # no API at --api, or it failed to answer
        print(f"rollmap evaluate: --api {args.api}: {exc}", file=sys.stderr)
        return 1
    if not args.json:
        print(f"cells mapped: {score.cells_mapped} ({score.cells_unknown} more still unknown)")
        print(f"cell accuracy: {100 * score.cell_accuracy:.2f} %   coverage: {100 * score.coverage:.2f} %")
        for truth, row in score.confusion.items():
            print(f"  {truth:>16}: " + ", ".join(f"{label} {n}" for label, n in row.items()))
    print(json.dumps(score.to_dict()))
    return 0
