"""``/v1/stats``: what the mapper has applied and refused, fleet-wide."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from fastapi.responses import Response

from schemas import keys
from schemas.map import FleetStats
from services.api.deps import Link, get_link
from services.api.errors import MAPPER_ERRORS, error_responses

router = APIRouter(prefix="/v1/stats", tags=["stats"])


@router.get("", response_model=FleetStats, summary="Observations applied, rejects by reason, queue, cells",
            responses=error_responses(*MAPPER_ERRORS))
def fleet_stats(link: Link = Depends(get_link)) -> Response:
    _, raw = link.mapper.query(keys.Q_STATS, FleetStats)
    return Response(content=raw, media_type="application/json")
