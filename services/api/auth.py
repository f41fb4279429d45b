"""Bearer tokens for the HTTP API: writes always need one, reads only when configured.

- State-changing endpoints depend on `require_write`: the request must carry
  ``Authorization: Bearer <token>`` with the token from ``ROLLMAP_API_TOKEN`` or the file named by
  ``ROLLMAP_API_TOKEN_FILE`` (``rollmap secrets init`` writes one: ``<dir>/api-token``). Missing
  token: 401; wrong token: 403. With no token configured at all the endpoints answer 403: they are
  disabled rather than open.
- Read endpoints are open by default. Setting ``ROLLMAP_API_READ_TOKEN`` (or
  ``ROLLMAP_API_READ_TOKEN_FILE``) closes every route except the probes ``/healthz`` and
  ``/readyz``: a request then needs the read token or the write token. That includes the
  ``WS /v1/stream`` handshake and the OpenAPI document and docs pages (`CloseDocs`).

Tokens are compared in constant time (`secrets.compare_digest`). `install_auth` is called by
`create_app` before the routers are included, so the read rule covers every route; with reads open
it adds nothing to them (no per-request cost on the hot map routes).
"""

from __future__ import annotations

import secrets
from pathlib import Path

from fastapi import Depends, FastAPI, Request
from starlette.requests import HTTPConnection
from starlette.types import ASGIApp, Receive, Scope, Send
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

from services.api.errors import ERROR_MEANINGS, ApiError, error_response
from services.security import CredentialsError, read_token

OPEN_PATHS = frozenset({"/healthz", "/readyz"})
"""Probes that stay open even when reads are closed (container healthchecks carry no token)."""

_bearer = HTTPBearer(auto_error=False, description="`rollmap secrets init` writes the write token to <dir>/api-token")


class AuthSettings(BaseSettings):
    """Where the tokens come from (``ROLLMAP_API_*`` environment variables, or arguments)."""

    model_config = SettingsConfigDict(env_prefix="ROLLMAP_API_", extra="ignore", frozen=True)

    token: SecretStr | None = None
    token_file: Path | None = None
    read_token: SecretStr | None = None
    read_token_file: Path | None = None


def _resolve(value: SecretStr | None, path: Path | None, name: str) -> str | None:
    if value is not None and value.get_secret_value():
        return value.get_secret_value()
    if path is None:
        return None
    try:
        return read_token(path)
    except CredentialsError as exc:
        raise CredentialsError(f"ROLLMAP_API_{name}_FILE: {exc}") from exc


class AuthError(ApiError):
    """401 (no token) or 403 (wrong token, or writes disabled); answered with a WWW-Authenticate header."""


class Authenticator:
    """The configured tokens and the two checks."""

    def __init__(self, settings: AuthSettings) -> None:
        self.write_token = _resolve(settings.token, settings.token_file, "TOKEN")
        self.read_token = _resolve(settings.read_token, settings.read_token_file, "READ_TOKEN")

    @staticmethod
    def _matches(presented: str, expected: str | None) -> bool:
        return expected is not None and secrets.compare_digest(presented.encode(), expected.encode())

    def check_write(self, presented: str | None) -> None:
        if self.write_token is None:
            raise AuthError(403, "state-changing endpoints are disabled: no API token is configured "
                                 "(set ROLLMAP_API_TOKEN or ROLLMAP_API_TOKEN_FILE)", "authorization")
        if presented is None:
            raise AuthError(401, "this endpoint changes state and needs 'Authorization: Bearer <API token>'",
                            "authorization")
        if not self._matches(presented, self.write_token):
            raise AuthError(403, "the bearer token is not the API token", "authorization")

    def check_read(self, presented: str | None) -> None:
        if self.read_token is None:
            return
        if presented is None:
            raise AuthError(401, "reads are closed on this API: send 'Authorization: Bearer <read token>'",
                            "authorization")
        if not (self._matches(presented, self.read_token) or self._matches(presented, self.write_token)):
            raise AuthError(403, "the bearer token is neither the read token nor the API token", "authorization")


def _presented(credentials: HTTPAuthorizationCredentials | None) -> str | None:
    return None if credentials is None else credentials.credentials


async def require_read(connection: HTTPConnection,
                       credentials: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> None:
    """The app-wide read check. It takes an HTTPConnection, not a Request: it also runs for
    ``WS /v1/stream``, where FastAPI has no Request to give (a Request parameter made every
    WebSocket handshake a 500). A refused handshake is answered, before the accept, with the same
    401/403 JSON as a refused request (Starlette sends a Response as a WebSocket denial response)."""
    if connection.url.path not in OPEN_PATHS:
        connection.app.state.auth.check_read(_presented(credentials))


async def require_write(request: Request, credentials: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> None:
    request.app.state.auth.check_write(_presented(credentials))


def install_auth(app: FastAPI, settings: AuthSettings | None = None) -> None:
    """Load the tokens, close reads if configured; call before including the routers."""
    app.state.auth = Authenticator(settings or AuthSettings())

    @app.exception_handler(AuthError)
    async def _auth_error(_: Request, exc: AuthError) -> JSONResponse:
        return auth_error_response(exc)

    if app.state.auth.read_token is not None:
        app.router.dependencies.append(Depends(require_read))
        _document_closed_reads(app)
        docs = frozenset(filter(None, (app.openapi_url, app.docs_url, app.redoc_url,
                                       app.swagger_ui_oauth2_redirect_url)))
        app.add_middleware(CloseDocs, auth=app.state.auth, paths=docs)


def _document_closed_reads(app: FastAPI) -> None:
    """Add the 401 and 403 of closed reads to the OpenAPI document of every operation but the
    probes' (a dependency adds no responses, and route ``responses=`` cannot depend on settings)."""
    generate = app.openapi
    refusals = {str(code): {"description": ERROR_MEANINGS[code],
                            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}}
                for code in (401, 403)}

    def openapi() -> dict:
        if app.openapi_schema is None:
            for path, operations in generate()["paths"].items():
                if path not in OPEN_PATHS:
                    for operation in operations.values():
                        operation["responses"].update(refusals)
        return app.openapi_schema

    app.openapi = openapi


def auth_error_response(exc: AuthError) -> JSONResponse:
    response = error_response(exc.status_code, exc.error, exc.field)
    response.headers["WWW-Authenticate"] = 'Bearer realm="rollmap"'
    return response


class CloseDocs:
    """The read check for the documentation (``/openapi.json``, ``/docs``, ...): FastAPI serves those
    as plain Starlette routes, which the app-wide dependency of `require_read` does not reach. A pure
    ASGI middleware, installed only when reads are closed, that looks at nothing but those paths."""

    def __init__(self, app: ASGIApp, auth: Authenticator, paths: frozenset[str]) -> None:
        self.app = app
        self.auth = auth
        self.paths = paths

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["path"] in self.paths:
            try:
                self.auth.check_read(_presented(await _bearer(HTTPConnection(scope))))
            except AuthError as exc:
                await auth_error_response(exc)(scope, receive, send)
                return
        await self.app(scope, receive, send)
