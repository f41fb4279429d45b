"""``/healthz`` (the process answers) and ``/readyz`` (Zenoh is open and the mapper answers).

Both answer HEAD as well as GET: probes (load balancers, ``curl -I``) often send HEAD."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse

from schemas import keys
from services.api.deps import Link, get_link
from services.api.errors import error_responses
from services.api.mapper_client import MapperFailed, MapperRejected, MapperUnavailable

router = APIRouter(tags=["health"])


@router.head("/healthz", include_in_schema=False)
@router.get("/healthz", summary="Liveness: the API process is serving")
def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.head("/readyz", include_in_schema=False)
@router.get("/readyz", summary="Readiness: the Zenoh session is open and the mapper answers",
            responses=error_responses(503))
def readyz(link: Link = Depends(get_link)) -> JSONResponse:
    if link.session.is_closed():
        return JSONResponse(status_code=503, content={"error": "zenoh session closed", "field": None})
    try:
        link.mapper.query_raw(keys.Q_META)
    except (MapperUnavailable, MapperRejected, MapperFailed) as exc:
        return JSONResponse(status_code=503, content={"error": str(exc), "field": None})
    return JSONResponse(content={"status": "ready"})
