"""``blepos dashboard``: settings -> site -> Zenoh subscriptions -> state <- HTTP (uvicorn thread).

Threads: Zenoh callbacks only drop samples into the latest-wins :class:`~.state.Inbox`;
one feeder thread decodes them into the :class:`~.state.DashboardState` (and
reports undecodable ones on errors/dashboard); uvicorn serves the page and the
API on its own thread and event loop; the main thread waits for SIGTERM/SIGINT,
then stops the web server, the feeder and the session, and exits 0.
"""

from __future__ import annotations

import logging
import sys
import threading
import time

import zenoh
from pydantic import ValidationError

from blepos.runtime.logs import setup_logging
from blepos.runtime.messages import Rejections
from blepos.runtime.session import Publisher, open_session
from blepos.wire.keys import Keys
from blepos.services.common import fail
from blepos.runtime.settings import parse_settings
from blepos.runtime.signals import on_signals
from blepos.wire.site import SiteError, load_site

from blepos.services.dashboard import SERVICE
from blepos.services.dashboard.settings import DashboardSettings
from blepos.services.dashboard.state import DashboardState, Inbox, RawSample, apply_samples, site_json

log = logging.getLogger("blepos.dashboard")

MODEL_REQUERY_S = 5.0  # ask for the model again while none has been seen


def _on_data(inbox: Inbox, kind: str):
    def cb(sample: zenoh.Sample) -> None:
        inbox.put(RawSample(kind, str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding), time.time()))

    return cb


def _on_alive(inbox: Inbox):
    def cb(sample: zenoh.Sample) -> None:
        alive = b"1" if sample.kind == zenoh.SampleKind.PUT else b"0"
        inbox.put(RawSample("alive", str(sample.key_expr), alive, "", time.time()))

    return cb


def _feed(session: zenoh.Session, keys: Keys, state: DashboardState, inbox: Inbox, stop: threading.Event) -> None:
    """Decode what arrives into the state; ask for the model until one is known; forget idle targets."""
    pub = Publisher(session)
    rejections = Rejections(SERVICE, keys)
    next_query = 0.0
    try:
        while not stop.is_set():
            now = time.time()
            if state.model() is None and now >= next_query:
                next_query = now + MODEL_REQUERY_S
                try:
                    for reply in session.get(keys.model_classifier(), timeout=1.0):
                        if reply.ok is not None:
                            _on_data(inbox, "model")(reply.ok)
                except Exception:  # noqa: BLE001 - nobody answering is normal
                    pass
            for s, exc in apply_samples(state, inbox.take(0.2)):
                rep = rejections.reject(exc.reason_code, exc.detail, s.key, time.time())
                log.warning("rejected", extra={"event": "rejected", "reason": exc.reason_code, "key": s.key})
                try:
                    pub.put(rep.key, rep.message)
                except Exception:  # noqa: BLE001 - counted in the state already
                    log.exception("could not publish an error report", extra={"event": "publish_error"})
            state.forget_idle(time.time())
    finally:
        pub.close()


def main(argv: list[str] | None = None) -> int:
    """Run the dashboard until SIGTERM/SIGINT; 0 on a clean stop, 2 on bad settings or a missing extra."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        settings = parse_settings(DashboardSettings, argv, f"blepos {SERVICE}")
    except ValidationError as exc:
        return fail(SERVICE, f"invalid settings:\n{exc}")
    setup_logging(settings.log_level, settings.log_format)
    try:
        import uvicorn

        from blepos.services.dashboard.app import build_app
    except ImportError as exc:
        return fail(SERVICE, f"starlette and uvicorn are missing (a broken install?): pip install blepos ({exc})")
    if settings.site is None:
        return fail(SERVICE, "no site file: give --site FILE (or BLEPOS_SITE)")
    try:
        site = load_site(settings.site)
        keys = Keys(settings.site_id or site.site_id, settings.prefix)
    except (SiteError, ValueError, OSError) as exc:
        return fail(SERVICE, str(exc))

    stop = threading.Event()
    on_signals(stop.set)
    state = DashboardState(site, keys, trail_points=settings.trail_points, forget_after_s=settings.forget_after_s,
                           expected_services=settings.expected_services)
    inbox = Inbox()
    session = open_session(settings, stop)  # waits for the router, but not past a stop
    if session is None:
        log.info("service stopped while connecting", extra={"event": "stop", "service": SERVICE})
        return 0
    with session:
        client = settings.mode == "client"

        def connected() -> bool:
            # a client reaches the bus only through a router; a peer is its own part of it
            return bool(list(session.info.routers_zid())) if client else True

        app = build_app(state, site_json(site, keys), connected=connected, stopping=stop,
                        stream_interval_s=settings.stream_interval_s)
        server = uvicorn.Server(uvicorn.Config(app, host=settings.http_host, port=settings.http_port,
                                               log_config=None, access_log=False, lifespan="off",
                                               timeout_graceful_shutdown=2))
        # not the main thread: uvicorn then installs no signal handlers, and main stays in charge
        web = threading.Thread(target=server.run, name="http", daemon=True)
        subs = [session.declare_subscriber(keys.pose_all(), _on_data(inbox, "pose")),
                session.declare_subscriber(keys.truth_all(), _on_data(inbox, "truth")),
                session.declare_subscriber(keys.model_classifier(), _on_data(inbox, "model")),
                session.declare_subscriber(keys.errors_all(), _on_data(inbox, "errors")),
                session.declare_subscriber(keys.health_all(), _on_data(inbox, "health")),
                session.declare_subscriber(keys.all("selfcal"), _on_data(inbox, "selfcal")),
                session.liveliness().declare_subscriber(keys.alive_all(), _on_alive(inbox), history=True)]
        feeder = threading.Thread(target=_feed, args=(session, keys, state, inbox, stop), name="feed", daemon=True)
        feeder.start()
        web.start()
        while not server.started and web.is_alive() and not stop.is_set():
            time.sleep(0.05)
        token = None
        rc = 0
        if not server.started and not stop.is_set():
            rc = fail(SERVICE, f"cannot serve on http://{settings.http_host}:{settings.http_port}/ (see the log)")
            stop.set()
        else:
            # alive once the page is served
            token = session.liveliness().declare_token(keys.alive(SERVICE, settings.instance_id))
            host = "127.0.0.1" if settings.http_host in ("0.0.0.0", "::", "") else settings.http_host
            url = f"http://{host}:{settings.http_port}/"
            log.info(f"dashboard on {url}", extra={"event": "start", "service": SERVICE, "url": url,
                                                   "site": keys.site})
            while not stop.wait(0.5):
                pass
        server.should_exit = True
        web.join(10.0)
        feeder.join(5.0)
        for s in subs:
            s.undeclare()
        if token is not None:
            token.undeclare()
        log.info("service stopped", extra={"event": "stop", "service": SERVICE, **state.health(time.time())["counts"]})
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
