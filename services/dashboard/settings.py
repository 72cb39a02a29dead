"""Settings of the dashboard service (``BLEPOS_*`` environment variables or flags)."""

from __future__ import annotations

from pydantic import Field

from blepos.runtime.settings import BusSettings

__all__ = ["DashboardSettings"]


class DashboardSettings(BusSettings):
    """
    blepos dashboard: a live map of the site in the browser.

    Subscribes to {prefix}/{site}/pose/** (latest wins per target), truth/**, model/classifier,
    errors/**, health/** and the liveliness tokens alive/**, and serves on http://HOST:PORT/ a
    page drawing the site's rooms, walls and anchors (one floor at a time), each target's pose
    with its 2-sigma uncertainty ellipse and a short trail, its truth and error over time when
    the truth is published, the anchors judged NLOS, the model version and which services are
    alive. JSON: /api/site, /api/poses, /api/health, /api/model; Server-Sent Events:
    /api/stream; /healthz answers 200 while connected to a router. Every flag is also a
    BLEPOS_* environment variable (BLEPOS_HTTP_HOST=0.0.0.0, BLEPOS_HTTP_PORT=8080).
    """

    http_host: str = Field("127.0.0.1", description="address the web server binds (0.0.0.0: every interface)",
                           json_schema_extra={"cli": "main", "metavar": "HOST"})
    http_port: int = Field(8080, ge=1, le=65535, description="web server port",
                           json_schema_extra={"cli": "main", "metavar": "PORT"})
    trail_points: int = Field(40, ge=1, le=10_000, description="poses kept per target for its trail")
    stream_interval_s: float = Field(0.1, gt=0.0, le=10.0, description="how often the event stream sends updates, s")
    forget_after_s: float = Field(300.0, gt=0.0, description="drop a target without a pose for this long (wall), s")
    expected_services: list[str] = Field(
        ["ingest", "classifier", "localizer"], description="services shown as down until their token appears"
    )
