"""``/v1/map``: the fused terrain map, answered by the mapper's queryables."""

from __future__ import annotations

from fastapi import APIRouter, Query, Request
from fastapi.responses import Response

from schemas import keys
from schemas.map import CellsReply, GridReply, MapMeta
from services.api.deps import link_of
from services.api.errors import MAPPER_ERRORS, error_responses
from services.api.params import bbox_param, check_layer, parse_bbox

router = APIRouter(prefix="/v1/map", tags=["map"])

BBOX_HELP = "x0,y0,x1,y1 in metres, map frame (x0 < x1, y0 < y1)"


@router.get("", response_model=MapMeta, summary="Frame, resolution, bounds, terrains, counts",
            responses=error_responses(*MAPPER_ERRORS))
async def get_map(request: Request) -> Response:
    return await link_of(request).mapper_reply(request, keys.Q_META, MapMeta)


@router.get("/cells", response_model=CellsReply, responses=error_responses(422, *MAPPER_ERRORS),
            summary="Every mapped cell in a box: label, probabilities, C_r, confidence, counts")
async def get_cells(request: Request, bbox: str = Query(description=BBOX_HELP)) -> Response:
    link = link_of(request)
    box = parse_bbox(bbox, link.settings.max_bbox_area_m2)
    return await link.mapper_reply(request, keys.Q_CELLS, CellsReply, {"bbox": bbox_param(box)})


@router.get("/grid", response_model=GridReply, summary="One layer as a dense row-major array",
            responses=error_responses(422, *MAPPER_ERRORS))
async def get_grid(
    request: Request,
    bbox: str = Query(description=BBOX_HELP),
    layer: str = Query(default="label", description="cr_mean, cr_std, count, weight, label, "
                       "confidence, last_update or p:<label>"),
) -> Response:
    link = link_of(request)
    box = parse_bbox(bbox, link.settings.max_bbox_area_m2)
    params = {"bbox": bbox_param(box), "layer": check_layer(layer)}
    return await link.mapper_reply(request, keys.Q_GRID, GridReply, params)
