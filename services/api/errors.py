"""One error body for every 4xx/5xx the API sends: ``{"error": "...", "field": "..."}``.

It is the same shape as the mapper's error replies (``schemas`` ``ErrorReply``), so a client
sees which parameter was wrong whether the API or the mapper caught it.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from services.api.mapper_client import MapperContractError, MapperFailed, MapperRejected, MapperUnavailable


class ErrorBody(BaseModel):
    """The body of every 4xx/5xx (declared in the OpenAPI document in place of FastAPI's own
    HTTPValidationError, which the API never sends)."""

    error: str = Field(description="What was wrong, naming the parameter")
    field: str | None = Field(default=None, description="The offending parameter; null when none is to blame")


ERROR_MEANINGS = {
    401: "No bearer token where one is needed (writes; reads when they are closed)",
    403: "The bearer token is not the right one, or writes are disabled",
    404: "No such robot, run, route or uploaded library",
    409: "The map cannot be exported as asked (no cells yet, or too large for one raster)",
    413: "The request body is too large",
    422: "A malformed parameter or body; `field` names it",
    502: "The mapper failed on a valid query or broke the contract",
    503: "The mapper did not answer within the query timeout",
}


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The ``responses=`` of a route for the error codes it gives, each with the `ErrorBody` model."""
    return {code: {"model": ErrorBody, "description": ERROR_MEANINGS[code]} for code in codes}


MAPPER_ERRORS = (502, 503)
"""What every route that queries the mapper can answer besides its own errors."""


class ApiError(Exception):
    """An error the API detects itself, with the HTTP status and the offending parameter."""

    def __init__(self, status_code: int, error: str, field: str | None = None):
        super().__init__(error)
        self.status_code = status_code
        self.error = error
        self.field = field


def error_response(status_code: int, error: str, field: str | None) -> JSONResponse:
    return JSONResponse(status_code=status_code, content={"error": error, "field": field})


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def _api_error(_: Request, exc: ApiError) -> JSONResponse:
        return error_response(exc.status_code, exc.error, exc.field)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        """Starlette's own 404 (no route) and 405 (method) in the API's shape, keeping ``Allow``."""
        response = error_response(exc.status_code, f"{exc.detail}: {request.method} {request.url.path}", None)
        response.headers.update(exc.headers or {})
        return response

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        first = exc.errors()[0]
        loc = [str(p) for p in first.get("loc", ()) if p not in ("query", "path", "body")]
        name = ".".join(loc) or None
        return error_response(422, f"parameter '{name}': {first.get('msg')}", name)

    @app.exception_handler(MapperRejected)
    async def _rejected(_: Request, exc: MapperRejected) -> JSONResponse:
        """The mapper refuses a query only for a parameter (a bbox past the coordinate bound or the
        grid's cell limit, a ``p:`` layer of an unknown label), which it names: the client's 422,
        like the API's own checks. A refusal naming no parameter is the API's query, not the client's."""
        if exc.field is None:
            return error_response(502, f"the mapper refused the API's query: {exc.error}", None)
        return error_response(422, exc.error, exc.field)

    @app.exception_handler(MapperUnavailable)
    async def _unavailable(_: Request, exc: MapperUnavailable) -> JSONResponse:
        return error_response(503, str(exc), None)

    @app.exception_handler(MapperContractError)
    @app.exception_handler(MapperFailed)
    async def _upstream(_: Request, exc: MapperContractError | MapperFailed) -> JSONResponse:
        return error_response(502, str(exc), None)
