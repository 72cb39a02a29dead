"""``python -m blepos.services.classifier``: settings -> model -> handler -> Zenoh runtime."""

from __future__ import annotations

import logging
import threading
from pathlib import Path

from blepos.engine.model import LosModel
from blepos.services.common import ConfigError, run_service
from blepos.runtime.signals import on_signals

from blepos.runtime.classifier import SERVICE, ClassifierHandler, ClassifierSettings

log = logging.getLogger("blepos.classifier")

MODEL_POLL_S = 2.0
"""How often a classifier with ``--wait-for-model`` looks for its model file."""


class _StoppedWaiting(Exception):
    """SIGTERM/SIGINT came while the classifier waited for its model: a clean stop."""


def _wait_for_file(path: Path) -> None:
    """Return once ``path`` exists and kept its size and mtime over one poll (not half copied); raise
    :class:`_StoppedWaiting` when a stop signal comes first."""
    stop = threading.Event()
    on_signals(stop.set)  # the runtime installs its own callback once the service runs
    log.warning(f"no model file {path}: waiting for it (the classifier starts once it is there; write it "
                f"with `blepos train`). Until then the localizer filters without the classifier",
                extra={"event": "waiting_for_model", "model": str(path)})
    seen = None
    while not stop.wait(MODEL_POLL_S):
        try:
            st = path.stat()
        except OSError:
            seen = None
            continue
        if seen == (st.st_size, st.st_mtime_ns):
            log.info(f"model file {path} found", extra={"event": "model_found", "model": str(path)})
            return
        seen = (st.st_size, st.st_mtime_ns)
    raise _StoppedWaiting


def _build(settings: ClassifierSettings, site, keys):
    if settings.model is None:
        raise ConfigError("no model file: give --model FILE (or BLEPOS_MODEL); write one with `blepos train`")
    if settings.wait_for_model and not settings.model.exists():
        _wait_for_file(settings.model)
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
    try:
        return run_service(SERVICE, ClassifierSettings, argv, _build)
    except _StoppedWaiting:
        log.info("classifier stopped while waiting for its model", extra={"event": "stopped"})
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
