"""The MQTT input of ingest: gateway messages from a broker into the ingest queue (paho-mqtt).

:class:`MqttInput` is a :class:`blepos.runtime.messages.Input`: ``start`` connects, subscribes
to its topic filters (ESPresense's ``{base}/#``; OpenMQTTGateway / Theengs Gateway's
``{base}/+/BTtoMQTT/+`` when asked) and waits (up to ``ready_timeout_s``) for the broker to
confirm them; paho's network thread then hands every message to the
runtime's queue as an :class:`~blepos.runtime.messages.Incoming` whose ``key`` is the MQTT
topic, ``encoding`` that of the first filter the topic matches (:data:`.espresense.ENCODING`,
:data:`.theengs.ENCODING`) and ``t_recv_s`` the arrival time. The callback only copies and queues (never blocks); the ingest handler
converts and validates on its own thread. Lost connections are retried by
paho (1 s doubling to 30 s) and the subscription is renewed on reconnect.
QoS 0, as ESPresense publishes.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from urllib.parse import unquote, urlsplit

from blepos.runtime.messages import Incoming

from blepos.runtime import espresense, theengs

log = logging.getLogger("blepos.ingest.mqtt")

__all__ = ["BrokerUrl", "MqttInput", "MqttMissing", "mqtt_client_module", "parse_broker_url"]


class MqttMissing(ImportError):
    """paho-mqtt, a dependency of blepos, cannot be imported (an install without it)."""


def mqtt_client_module(what: str):
    """``paho.mqtt.client``, or :class:`MqttMissing` saying what needs it and how to install it."""
    try:
        import paho.mqtt.client as mqtt
    except ImportError as exc:
        raise MqttMissing(f"{what} needs the MQTT client paho-mqtt, which blepos depends on but which cannot be "
                          f"imported here ({exc}); install it with: pip install 'paho-mqtt>=2.0'") from None
    return mqtt


@dataclass(frozen=True)
class BrokerUrl:
    """Where the broker is: host, port, TLS, optional credentials."""

    host: str
    port: int
    tls: bool = False
    username: str | None = None
    password: str | None = None


def parse_broker_url(url: str) -> BrokerUrl:
    """``mqtt://[user[:pass]@]host[:port]`` (default port 1883) or ``mqtts://...`` (TLS, 8883)."""
    parts = urlsplit(url)
    if parts.scheme not in ("mqtt", "mqtts"):
        raise ValueError(f"MQTT url {url!r}: scheme must be mqtt:// or mqtts://")
    if not parts.hostname:
        raise ValueError(f"MQTT url {url!r}: no host")
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise ValueError(f"MQTT url {url!r}: only scheme, credentials, host and port are allowed")
    tls = parts.scheme == "mqtts"
    try:
        port = parts.port or (8883 if tls else 1883)
    except ValueError as exc:
        raise ValueError(f"MQTT url {url!r}: {exc}") from exc
    return BrokerUrl(parts.hostname, port, tls,
                     unquote(parts.username) if parts.username else None,
                     unquote(parts.password) if parts.password else None)


class MqttInput:
    """Gateways over MQTT as an input of a :class:`blepos.runtime.service.ServiceRuntime`.

    url: broker (see :func:`parse_broker_url`); base: ESPresense topic base
    (``espresense/devices``); theengs_base: OpenMQTTGateway / Theengs Gateway topic base
    (``home``; None: not subscribed); client_id: MQTT client id; ready_timeout_s:
    how long ``start`` waits for the subscriptions (then it goes on, and
    paho keeps trying in the background).
    """

    def __init__(self, url: str, base: str = espresense.DEFAULT_BASE, client_id: str = "blepos-ingest",
                 ready_timeout_s: float = 10.0, theengs_base: str | None = None):
        mqtt = mqtt_client_module("the MQTT input")
        self._mqtt = mqtt
        self.broker = parse_broker_url(url)
        self.topic = base.rstrip("/") + "/#"
        # (topic filter, encoding): a message takes the encoding of the first filter its topic matches
        self.subscriptions: list[tuple[str, str]] = [(self.topic, espresense.ENCODING)]
        if theengs_base is not None:
            self.subscriptions.insert(0, (theengs.topic_filter(theengs_base), theengs.ENCODING))
        self.ready_timeout_s = ready_timeout_s
        self._subscribed = threading.Event()
        self._submit: Callable[[Incoming], bool] | None = None
        self.received = 0
        self.connects = 0
        client = mqtt.Client(callback_api_version=mqtt.CallbackAPIVersion.VERSION2, client_id=client_id,
                             protocol=mqtt.MQTTv311, clean_session=True)
        if self.broker.username is not None:
            client.username_pw_set(self.broker.username, self.broker.password)
        if self.broker.tls:
            client.tls_set()
        client.reconnect_delay_set(min_delay=1, max_delay=30)
        client.on_connect = self._on_connect
        client.on_subscribe = self._on_subscribe
        client.on_message = self._on_message
        client.on_disconnect = self._on_disconnect
        self._client = client

    # paho callbacks (its network thread): never block
    def _on_connect(self, client, _userdata, _flags, reason_code, _properties) -> None:
        if reason_code.is_failure:
            log.warning("MQTT connect refused", extra={"event": "mqtt_refused", "reason": str(reason_code)})
            return
        self.connects += 1
        client.subscribe([(topic, 0) for topic, _ in self.subscriptions])

    def _on_subscribe(self, _client, _userdata, _mid, reason_codes, _properties) -> None:
        if any(rc.is_failure for rc in reason_codes):
            log.warning("MQTT subscription refused", extra={"event": "mqtt_refused", "topics": self.topics})
            return
        log.info("MQTT subscribed", extra={"event": "mqtt_subscribed", "topics": self.topics,
                                           "broker": f"{self.broker.host}:{self.broker.port}"})
        self._subscribed.set()

    def _on_disconnect(self, _client, _userdata, _flags, reason_code, _properties) -> None:
        self._subscribed.clear()
        log.warning("MQTT disconnected", extra={"event": "mqtt_disconnected", "reason": str(reason_code)})

    def _on_message(self, _client, _userdata, msg) -> None:
        self.received += 1
        if self._submit is not None:
            self._submit(Incoming(msg.topic, bytes(msg.payload), self.encoding_of(msg.topic), time.time()))

    def encoding_of(self, topic: str) -> str:
        """The encoding of the first subscription ``topic`` matches (the last one's if none does)."""
        for filt, encoding in self.subscriptions:
            if self._mqtt.topic_matches_sub(filt, topic):
                return encoding
        return self.subscriptions[-1][1]

    @property
    def topics(self) -> list[str]:
        return [topic for topic, _ in self.subscriptions]

    # Input protocol
    def start(self, submit: Callable[[Incoming], bool]) -> None:
        """Connect and subscribe; returns once subscribed or after ``ready_timeout_s``."""
        self._submit = submit
        self._client.connect_async(self.broker.host, self.broker.port, keepalive=30)
        self._client.loop_start()
        if not self._subscribed.wait(self.ready_timeout_s):
            log.warning("MQTT not subscribed yet; retrying in the background",
                        extra={"event": "mqtt_waiting", "broker": f"{self.broker.host}:{self.broker.port}"})

    def stop(self) -> None:
        """Disconnect and stop paho's thread; no message is queued after this returns."""
        self._client.disconnect()
        self._client.loop_stop()
        self._submit = None

    @property
    def subscribed(self) -> bool:
        return self._subscribed.is_set()
