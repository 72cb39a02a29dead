"""``python -m blepos.services.ingest``: settings -> site -> handler -> Zenoh runtime."""

from __future__ import annotations

import logging

from blepos.services.common import ConfigError, run_service

from blepos.runtime.ingest import SERVICE, IngestHandler, IngestSettings

log = logging.getLogger("blepos.ingest")


def _build(settings: IngestSettings, site, keys):
    if site.mode != "gateway" and settings.targets is not None:
        log.warning("--targets only applies to gateway-mode sites; ignored",
                    extra={"event": "config", "mode": site.mode})
    handler = IngestHandler(site, keys, settings)
    log.info("ingest configured", extra={"event": "config", "site": keys.site, "mode": site.mode,
                                         "window_s": handler.window_s, "reorder_s": settings.reorder_s,
                                         "anchors": len(site.anchors)})
    return handler, [keys.scan_all()], {"inputs": _mqtt_inputs(settings, site)}


def _mqtt_inputs(settings: IngestSettings, site) -> list:
    """The MQTT input (ESPresense; OpenMQTTGateway / Theengs with --theengs-base-topic) when --mqtt-url is
    given (gateway-mode sites only)."""
    if settings.mqtt_url is None:
        if settings.theengs_base_topic is not None:
            raise ConfigError("--theengs-base-topic reads gateways from an MQTT broker: give --mqtt-url too")
        return []
    if site.mode != "gateway":
        raise ConfigError(f"--mqtt-url reads gateways (ESPresense, OpenMQTTGateway, Theengs): the site {site.site_id!r} must be in "
                          f"gateway mode, it is in {site.mode!r} mode")
    from blepos.services.ingest.mqtt import MqttInput, mqtt_client_module

    mqtt_client_module("--mqtt-url")  # a clear error if the MQTT client is missing
    inp = MqttInput(settings.mqtt_url, settings.mqtt_base_topic,
                    settings.mqtt_client_id or f"blepos-ingest-{settings.instance_id}",
                    theengs_base=settings.theengs_base_topic)
    log.info(f"MQTT input: {', '.join(inp.topics)}", extra={
        "event": "config", "broker": f"{inp.broker.host}:{inp.broker.port}", "topics": inp.topics})
    return [inp]


def main(argv: list[str] | None = None) -> int:
    """Run the ingest service until SIGTERM/SIGINT; 0 on a clean stop, 2 on bad settings or site."""
    return run_service(SERVICE, IngestSettings, argv, _build)


if __name__ == "__main__":
    raise SystemExit(main())
