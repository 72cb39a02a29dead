"""``python -m blepos.services.localizer``: settings -> site -> handler -> Zenoh runtime."""

from __future__ import annotations

import logging

from blepos.services.common import run_service

from .handler import CLASSIFIER_SERVICE, SERVICE, LocalizerHandler, LocalizerSettings

log = logging.getLogger("blepos.localizer")


def _build(settings: LocalizerSettings, site, keys):
    handler = LocalizerHandler(site, keys, settings)
    log.info("localizer configured", extra={"event": "config", "variant": handler.variant,
                                            "n_particles": settings.n_particles, "anchors": len(site.anchors)})
    # the model info (its p_los) is published when the classifier starts; ask for it in case we start later
    return handler, [keys.los_all(), keys.model_classifier()], {
        "tick_interval_s": 0.05, "initial_queries": [keys.model_classifier()],
        # the other localizer instances: targets are shared among the live ones; the classifiers: while
        # none is alive, obs/** is subscribed (on demand, see LocalizerHandler.wanted_subscriptions)
        "liveliness": [keys.alive(SERVICE, "*"), keys.alive(CLASSIFIER_SERVICE, "*")]}


def main(argv: list[str] | None = None) -> int:
    """Run the localizer until SIGTERM/SIGINT; 0 on a clean stop, 2 on bad settings."""
    return run_service(SERVICE, LocalizerSettings, argv, _build)


if __name__ == "__main__":
    raise SystemExit(main())
