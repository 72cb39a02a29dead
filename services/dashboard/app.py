"""The dashboard's HTTP side: a Starlette app over a :class:`~.state.DashboardState`.

Routes (all GET):

=====================  =============================================================
``/``                  the page (static/index.html with the site inline; plain JS + SVG, no build step)
``/static/...``        its script and style sheet
``/api/site``          the site file as JSON (anchors, bounds, walls, ...) plus ``key_base``
``/api/poses``         ``{"version", "targets": [...], "removed": []}``: every target's latest pose
                       with ``ellipse`` (2-sigma), ``trail`` and ``uses_classifier`` (whether its
                       spec uses the classifier); ``?since=V`` only newer ones
``/api/poses/{id}``    one target (404 if unknown)
``/api/model``         the classifier model's metadata without the surface (404 before one is seen)
``/api/health``        services alive (liveliness tokens), their rejection totals, counters
``/api/stream``        Server-Sent Events: ``poses`` (changed targets), ``health`` (on change and
                       every second), ``model`` (on change)
``/healthz``           200 while the Zenoh session reaches a router (503 otherwise)
=====================  =============================================================
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections.abc import Callable
from importlib.resources import files
from pathlib import Path

from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from blepos.services.dashboard.state import DashboardState

__all__ = ["build_app", "static_dir"]

SITE_MARKER = "__BLEPOS_SITE_JSON__"
"""Where index.html takes the site (/api/site's JSON) inline."""
KEEPALIVE_S = 15.0
HEALTH_EVERY_S = 1.0


def static_dir() -> Path:
    """Where the page's files are (package data of blepos.services.dashboard)."""
    return Path(str(files("blepos.services.dashboard") / "static"))


def _sse(event: str, data: dict) -> str:
    return f"event: {event}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n"


def build_app(state: DashboardState, site_json: dict, *, connected: Callable[[], bool],
              stopping: threading.Event, stream_interval_s: float = 0.1) -> Starlette:
    """The Starlette app. connected(): whether the bus reaches a router; stopping: set on shutdown
    (open event streams end so the server can stop)."""
    root = static_dir()

    # the site goes into the page itself, so that the map is drawn before the first event arrives
    page = (root / "index.html").read_text(encoding="utf-8").replace(
        SITE_MARKER, json.dumps(site_json, separators=(",", ":")).replace("</", "<\\/"))

    async def index(_request: Request) -> Response:
        return HTMLResponse(page, headers={"Cache-Control": "no-cache"})

    async def favicon(_request: Request) -> Response:
        return Response(status_code=204)

    async def api_site(_request: Request) -> Response:
        return JSONResponse(site_json)

    async def api_poses(request: Request) -> Response:
        try:
            since = int(request.query_params.get("since", "0"))
        except ValueError:
            return JSONResponse({"error": "since must be an integer"}, status_code=400)
        return JSONResponse(state.poses(since, now_s=time.time()))

    async def api_pose(request: Request) -> Response:
        target = request.path_params["target"]
        for t in state.poses(0, now_s=time.time())["targets"]:
            if t["target_id"] == target:
                return JSONResponse(t)
        return JSONResponse({"error": f"no pose of {target!r} yet"}, status_code=404)

    async def api_model(_request: Request) -> Response:
        m = state.model()
        return JSONResponse(m) if m is not None else JSONResponse({"error": "no model seen yet"}, status_code=404)

    async def api_health(_request: Request) -> Response:
        return JSONResponse({**state.health(time.time()), "bus_connected": connected()})

    async def healthz(_request: Request) -> Response:
        ok = connected()
        return JSONResponse({"ok": ok}, status_code=200 if ok else 503)

    async def stream(request: Request) -> Response:
        async def events():
            last_pose, last_health, last_model = 0, -1, 0
            last_sent = last_health_sent = time.monotonic()
            yield "retry: 2000\n\n"
            while not stopping.is_set():
                chunks = []
                snap = state.poses(last_pose, now_s=time.time())
                if snap["targets"] or snap["removed"]:
                    chunks.append(_sse("poses", snap))
                last_pose = snap["version"]
                hv = state.health_version()
                if hv != last_health or time.monotonic() - last_health_sent >= HEALTH_EVERY_S:
                    # on every change, and now and then for the counters and up times
                    chunks.append(_sse("health", {**state.health(time.time()), "bus_connected": connected()}))
                    last_health, last_health_sent = hv, time.monotonic()
                mv = state.model_version_counter()
                if mv != last_model:
                    chunks.append(_sse("model", state.model() or {}))
                    last_model = mv
                if not chunks and time.monotonic() - last_sent > KEEPALIVE_S:
                    chunks.append(": keepalive\n\n")
                if chunks:
                    last_sent = time.monotonic()
                    yield "".join(chunks)
                if await request.is_disconnected():
                    break
                await asyncio.sleep(stream_interval_s)

        return StreamingResponse(events(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})

    routes = [
        Route("/", index),
        Route("/favicon.ico", favicon),
        Route("/api/site", api_site),
        Route("/api/poses", api_poses),
        Route("/api/poses/{target}", api_pose),
        Route("/api/model", api_model),
        Route("/api/health", api_health),
        Route("/api/stream", stream),
        Route("/healthz", healthz),
        Mount("/static", app=StaticFiles(directory=str(root)), name="static"),
    ]
    return Starlette(routes=routes)
