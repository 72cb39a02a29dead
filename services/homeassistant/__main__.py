"""``python -m blepos.services.homeassistant``: settings -> site -> handler with an MQTT client -> runtime."""

from __future__ import annotations

import logging

from blepos.services.common import run_service

from blepos.services.homeassistant.handler import SERVICE, HomeAssistantHandler, HomeAssistantSettings

log = logging.getLogger("blepos.homeassistant")


def _build(settings: HomeAssistantSettings, site, keys):
    from blepos.services.ingest.mqtt import mqtt_client_module, parse_broker_url

    mqtt = mqtt_client_module("blepos homeassistant")

    broker = parse_broker_url(settings.mqtt_url)
    client = mqtt.Client(callback_api_version=mqtt.CallbackAPIVersion.VERSION2,
                         client_id=f"blepos-homeassistant-{settings.instance_id}"[:64], protocol=mqtt.MQTTv311)
    if broker.username is not None:
        client.username_pw_set(broker.username, broker.password)
    if broker.tls:
        client.tls_set()
    client.reconnect_delay_set(min_delay=1, max_delay=30)
    client.connect_async(broker.host, broker.port, keepalive=30)
    client.loop_start()  # paho's thread sends; publish() only queues, so the worker never blocks on it

    def publish(topic: str, payload: bytes, retain: bool) -> None:
        client.publish(topic, payload, qos=1, retain=retain)

    handler = HomeAssistantHandler(site, keys, settings, publish)
    log.info(f"publishing to MQTT {broker.host}:{broker.port}, discovery prefix {settings.discovery_prefix}",
             extra={"event": "config"})
    return handler, [keys.pose_all()], {}


def main(argv: list[str] | None = None) -> int:
    """Run until SIGTERM/SIGINT; 0 on a clean stop, 2 on bad settings."""
    return run_service(SERVICE, HomeAssistantSettings, argv, _build)


if __name__ == "__main__":
    raise SystemExit(main())
