"""``python -m blepos.services.classifier``: settings -> model -> handler -> Zenoh runtime."""

from __future__ import annotations

import logging

from blepos.model import LosModel
from blepos.services.common import ConfigError, run_service

from .handler import SERVICE, ClassifierHandler, ClassifierSettings

log = logging.getLogger("blepos.classifier")


def _build(settings: ClassifierSettings, site, keys):
    if settings.model is None:
        raise ConfigError("no model file: give --model FILE (or BLEPOS_MODEL); write one with `blepos train`")
    model = LosModel.load(settings.model)
    handler = ClassifierHandler(model, site, keys, settings)
    log.info("classifier configured", extra={"event": "config", "model": str(settings.model),
                                             "model_version": handler.model_version,
                                             "p_los": model.p_los, "wire_grid_n": handler.grid.n})
    # the model's info is answered on query; `blepos tail` and dashboards ask for it
    # calib/**: labelled readings for online retraining (--retrain-min-new 0 turns retraining off)
    subs = [keys.obs_all()] + ([keys.calib_all()] if settings.retrain_min_new > 0 else [])
    return handler, subs, {"queryables": {keys.model_classifier(): handler.info},
                                       "announce": [handler.info]}


def main(argv: list[str] | None = None) -> int:
    """Run the classifier service until SIGTERM/SIGINT; 0 on a clean stop, 2 on bad settings."""
    return run_service(SERVICE, ClassifierSettings, argv, _build)


if __name__ == "__main__":
    raise SystemExit(main())
