# One image for every blepos service in docker-compose.yml (ingest, classifier, localizer,
# dashboard, the demo's replay). Debian slim, not Alpine: zenoh has no musl wheel.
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
RUN pip install ".[mqtt]" \
 && cd / && rm -rf /src \
 && python -c "import blepos.services.dashboard.app, blepos.services.ingest.mqtt"

# The site, the model and a demo recording. A named volume mounted on /data starts as a copy of
# this directory; replace site.json and model.npz there with your own (docs/deploy.md).
RUN mkdir -p /data \
 && python -c "import shutil; from blepos.demo import bundled; [shutil.copy(bundled(k), '/data/' + n) for k, n in (('site', 'site.json'), ('model', 'model.npz'), ('robot', 'demo.jsonl.gz'))]" \
 && useradd --system --uid 10001 --home-dir /data blepos \
 && chown -R blepos /data

USER blepos
WORKDIR /data
VOLUME ["/data"]
EXPOSE 8080
CMD ["blepos", "--help"]
