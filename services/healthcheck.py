"""``python -m blepos.services.healthcheck SERVICE [--http]``: exit 0 if this host's SERVICE is alive.

For container healthchecks (docker-compose.yml). Reads the same ``BLEPOS_*``
environment as the service (router endpoints, site file or site id, prefix),
asks the router for the liveliness tokens ``{prefix}/{site}/alive/{SERVICE}/*``
and looks for this service's own: the id in ``BLEPOS_INSTANCE_ID`` when set,
otherwise any id of this host (a service's default id is ``{host}-{pid}``, and
in a container the host name is the container's). ``--http`` also requires
``http://127.0.0.1:{BLEPOS_HTTP_PORT}/healthz`` to answer 200 (the dashboard).
Exit codes: 0 healthy, 1 not healthy (reason on stderr), 2 bad configuration.
"""

from __future__ import annotations

import argparse
import os
import sys
import urllib.error
import urllib.request

import zenoh

from blepos.runtime.session import zenoh_config
from blepos.wire.keys import Keys
from blepos.runtime.settings import BusSettings, host_label
from blepos.wire.site import SiteError, load_site

CONNECT_TIMEOUT_MS = 3000


def _own(ids: list[str], instance: str | None) -> list[str]:
    """Token ids that belong to this process's service instance (see the module doc)."""
    if instance:
        return [i for i in ids if i == instance]
    return [i for i in ids if i.startswith(host_label() + "-")]


def check(service: str, settings: BusSettings, http_port: int | None, timeout_s: float = 3.0) -> str | None:
    """None when healthy, else why not."""
    if settings.site_id:
        site_id = settings.site_id
    elif settings.site is not None:
        site_id = load_site(settings.site).site_id
    else:
        raise ValueError("give BLEPOS_SITE or BLEPOS_SITE_ID")
    keys = Keys(site_id, settings.prefix)
    cfg = zenoh_config(settings.mode, settings.connect, (), str(settings.zenoh_config) if settings.zenoh_config else None)
    cfg.insert_json5("connect/timeout_ms", str(CONNECT_TIMEOUT_MS))  # a healthcheck must not wait forever
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as exc:
        return f"cannot reach the router {settings.connect}: {exc}"
    with session:
        replies = session.liveliness().get(keys.alive(service, "*"), timeout=timeout_s)
        ids = [str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None]
    instance = os.environ.get("BLEPOS_INSTANCE_ID")
    if not _own(ids, instance):
        who = f"instance {instance!r}" if instance else f"an instance on host {host_label()!r}"
        return f"no liveliness token of {service} from {who} (tokens seen: {ids or 'none'})"
    if http_port is not None:
        url = f"http://127.0.0.1:{http_port}/healthz"
        try:
            with urllib.request.urlopen(url, timeout=timeout_s) as resp:
                if resp.status != 200:
                    return f"{url} answered {resp.status}"
        except (urllib.error.URLError, OSError) as exc:
            return f"{url}: {exc}"
    return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m blepos.services.healthcheck", description=__doc__.split("\n\n")[0])
    p.add_argument("service", help="service name in alive/{service}/{id}: ingest, classifier, localizer, dashboard")
    p.add_argument("--http", action="store_true", help="also GET /healthz on 127.0.0.1:$BLEPOS_HTTP_PORT (default 8080)")
    args = p.parse_args(argv)
    try:
        settings = BusSettings()
        http_port = int(os.environ.get("BLEPOS_HTTP_PORT", "8080")) if args.http else None
        problem = check(args.service, settings, http_port)
    except (ValueError, SiteError, OSError) as exc:
        print(f"healthcheck {args.service}: {exc}", file=sys.stderr)
        return 2
    if problem:
        print(f"healthcheck {args.service}: unhealthy: {problem}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
