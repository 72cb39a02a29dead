"""``python -m blepos.services.localizer``: settings -> site -> handler -> Zenoh runtime."""

from __future__ import annotations

import logging

from blepos.services.common import run_service

from blepos.runtime.localizer import CLASSIFIER_SERVICE, SERVICE, LocalizerHandler, LocalizerSettings

log = logging.getLogger("blepos.localizer")


def _build(settings: LocalizerSettings, site, keys):
    if settings.model is not None and settings.model_optional and not settings.model.exists():
        log.warning(f"no model file {settings.model}: filtering without a model (the default spec and the "
                    f"site's path loss); restart the localizer once `blepos train` wrote one",
                    extra={"event": "no_model", "model": str(settings.model)})
        settings = settings.model_copy(update={"model": None})
    handler = LocalizerHandler(site, keys, settings)
    log.info(f"localizer configured: {handler.spec_name}, {handler.cfg.n_particles} particles",
             extra={"event": "config", "spec": handler.spec_name, "n_particles": handler.cfg.n_particles,
                    "anchors": len(site.anchors)})
    # a filter without the classifier takes the obs; one with it the los (obs on demand, the fallback).
    # The model info (its p_los) is published when the classifier starts; ask for it in case we start later
    inputs = keys.los_all() if handler.uses_classifier else keys.obs_all()
    return handler, [inputs, keys.model_classifier()], {
        "tick_interval_s": 0.05, "initial_queries": [keys.model_classifier()],
        # the other localizer instances: targets are shared among the live ones; the classifiers: while
        # none is alive, obs/** is subscribed (on demand, see LocalizerHandler.wanted_subscriptions)
        "liveliness": [keys.alive(SERVICE, "*"), keys.alive(CLASSIFIER_SERVICE, "*")]}


def main(argv: list[str] | None = None) -> int:
    """Run the localizer until SIGTERM/SIGINT; 0 on a clean stop, 2 on bad settings."""
    return run_service(SERVICE, LocalizerSettings, argv, _build)


if __name__ == "__main__":
    raise SystemExit(main())
