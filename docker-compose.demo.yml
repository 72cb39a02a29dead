# The bundled demo instead of your site (docs/deploy.md), on top of docker-compose.yml:
#   docker compose -f docker-compose.yml -f docker-compose.demo.yml up -d
#   docker compose -f docker-compose.yml -f docker-compose.demo.yml down
# Every blepos service reads the Kolakowski flat's site and model from the image (/opt/blepos/demo),
# not from /data, and `replay` loops the flat's robot recording in real time with live timestamps:
# the live map on :8080 shows a moving tag a few seconds after start.
# tests/test_deploy.py checks the merged file with `docker-compose config` and runs it natively.

x-demo-site: &demo-site
  BLEPOS_SITE: /opt/blepos/demo/site.json

x-demo-model: &demo-model
  BLEPOS_SITE: /opt/blepos/demo/site.json
  BLEPOS_MODEL: /opt/blepos/demo/model.npz

services:
  ingest:
    environment:
      <<: *demo-site

  classifier:
    environment:
      <<: *demo-model
      BLEPOS_WAIT_FOR_MODEL: "false"  # the demo's model is in the image: a missing one is an error

  localizer:
    environment:
      <<: *demo-model
      BLEPOS_MODEL_OPTIONAL: "false"
      BLEPOS_SELFCAL_STATE: /opt/blepos/demo/selfcal.json

  dashboard:
    environment:
      <<: *demo-site

  homeassistant:
    environment:
      <<: *demo-site

  replay:
    image: blepos:latest
    build:
      context: .
      dockerfile: deploy/Dockerfile
    init: true
    restart: unless-stopped
    command: ["blepos", "replay", "/opt/blepos/demo/demo.jsonl.gz", "--loop", "--restamp", "--speed", "1",
              "--connect", "tcp/router:7447"]
    depends_on:
      ingest:
        condition: service_healthy
      classifier:
        condition: service_healthy
      localizer:
        condition: service_healthy
