"""The ingest service: scan/** in, validated, de-duplicated, re-ordered and aggregated obs/{target} out.

Run it with ``python -m blepos.services.ingest --site site.yaml`` (``--help``
lists the settings). The logic is :class:`IngestHandler` (no Zenoh inside).
"""

from blepos.runtime.ingest import GATEWAY_WINDOW_S, SERVICE, IngestHandler, IngestSettings

__all__ = ["GATEWAY_WINDOW_S", "SERVICE", "IngestHandler", "IngestSettings"]
