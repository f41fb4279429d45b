"""``/v1/runs``: the mapper's per-run statistics (the paper's Fig. 12-17 figures per terrain and speed)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response

from schemas import keys
from schemas.map import RunsReply, RunStats
from services.api.deps import Link, get_link
from services.api.errors import MAPPER_ERRORS, ApiError, error_responses
from services.api.mapper_client import MapperRejected
from services.api.params import check_run_id

router = APIRouter(prefix="/v1/runs", tags=["runs"])


@router.get("", response_model=RunsReply, summary="Every run the mapper has observations of",
            responses=error_responses(*MAPPER_ERRORS))
async def list_runs(request: Request, link: Link = Depends(get_link)) -> Response:
    return await link.mapper_reply(request, keys.Q_RUNS, RunsReply)


@router.get("/{run_id}/stats", response_model=RunStats, responses=error_responses(404, 422, *MAPPER_ERRORS),
            summary="Per terrain and speed: mean/std torque, box plot, cutoff, eccentricity, distance, time")
async def run_stats(run_id: str, request: Request, link: Link = Depends(get_link)) -> Response:
    check_run_id(run_id)
    try:
        return await link.mapper_reply(request, keys.run_query_key(run_id), RunStats)
    except MapperRejected as exc:
        raise ApiError(404, exc.error, exc.field or "run_id") from exc
