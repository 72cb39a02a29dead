"""The dashboard service: a live map page (Starlette + uvicorn, Server-Sent Events) over Zenoh.

Run it with ``blepos dashboard --site site.yaml`` (``--help`` lists the
settings); needs the ``dashboard`` extra. :mod:`.state` is the pure part
(latest-wins inbox, per-target view, health), :mod:`.app` the HTTP routes,
``static/`` the page (plain JavaScript and SVG, no build step).
"""

SERVICE = "dashboard"

__all__ = ["SERVICE"]
