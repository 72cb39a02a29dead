# One image for every blepos service in docker-compose.yml and docker-compose.demo.yml (ingest,
# classifier, localizer, dashboard, homeassistant, the demo's replay). Debian slim, not Alpine:
# zenoh has no musl wheel.
# Build from the repository root: docker compose build (or docker build -f deploy/Dockerfile .)
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /src
COPY pyproject.toml README.md LICENSE ./
COPY shared/blepos ./shared/blepos
COPY services ./services
RUN pip install . \
 && cd / && rm -rf /src \
 && python -c "import blepos.services.dashboard.app, blepos.services.ingest.mqtt"

# The bundled demo (the Kolakowski flat's site and model, its robot recording) in /opt/blepos/demo,
# read only by docker-compose.demo.yml. /data, the volume, starts empty: your site.json and, once
# `blepos train` made one for your site, model.npz (docs/deploy.md).
RUN mkdir -p /opt/blepos/demo /data \
 && python -c "import shutil; from blepos.tools.demo import bundled; [shutil.copy(bundled(k), '/opt/blepos/demo/' + n) for k, n in (('site', 'site.json'), ('model', 'model.npz'), ('robot', 'demo.jsonl.gz'))]" \
 && useradd --system --uid 10001 --home-dir /data blepos \
 && chown -R blepos /data

USER blepos
WORKDIR /data
VOLUME ["/data"]
EXPOSE 8080
CMD ["blepos", "--help"]
