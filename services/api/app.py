"""The FastAPI application: ``create_app(settings)``.

The API is a thin HTTP face over Zenoh: map, runs and statistics come from the mapper's
queryables on each request, robots from liveliness and their own publications. It holds no
database, so any number of API processes can serve one fleet.

Routers are included from ``ROUTER_MODULES`` (modules of ``services.api.routers`` exposing
``router``); another resource is added by one line there.
"""

from __future__ import annotations

import contextlib
import importlib

import zenoh
from fastapi import FastAPI

from services.api.auth import install_auth
from services.api.deps import open_link
from services.api.errors import install_error_handlers
from services.api.settings import ApiSettings
from services.zenoh_config import client_config

API_VERSION = "1"

ROUTER_MODULES = [
    "health",
    "map",
    "robots",
    "runs",
    "stats",
    "export",
    "stream",
    "metrics",
    "view",
    "library",
]


def zenoh_client_config(settings: ApiSettings) -> zenoh.Config:
    """The session config: the settings' config file if any, else a client of ``zenoh_connect``."""
    config_file = None if settings.zenoh_config_file is None else str(settings.zenoh_config_file)
    credentials = None if settings.zenoh_credentials_file is None else str(settings.zenoh_credentials_file)
    return client_config(settings.zenoh_connect, config_file=config_file, credentials_file=credentials)


def create_app(settings: ApiSettings | None = None) -> FastAPI:
    settings = settings or ApiSettings()
    config = zenoh_client_config(settings)  # now, so that a bad credentials file is an error before serving

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        with open_link(settings, config) as link:
            app.state.link = link
            yield

    app = FastAPI(
        title="rollmap API",
        version=API_VERSION,
        description="Fleet terrain map from sensorless rolling-resistance estimation (DOB/RTOB). "
        "Coordinates are metres in the local metric `map` frame (REP-103/105).",
        lifespan=lifespan,
    )
    app.state.settings = settings
    install_error_handlers(app)
    install_auth(app)
    app.add_middleware(importlib.import_module("services.api.routers.metrics").RequestMetrics)
    for name in ROUTER_MODULES:
        app.include_router(importlib.import_module(f"services.api.routers.{name}").router)
    return app
