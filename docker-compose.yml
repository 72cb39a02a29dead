# blepos with Docker Compose (docs/deploy.md):
#   docker compose up -d      your site: router, mosquitto, ingest, classifier, localizer, dashboard,
#                             homeassistant
#   docker compose -f docker-compose.yml -f docker-compose.demo.yml up -d
#                             the bundled demo instead (the Kolakowski flat, its model, a looped replay)
# Ports: 7447 Zenoh, 8000 Zenoh REST, 8080 dashboard, 1883 MQTT (ESPresense).
# Configuration is by BLEPOS_* environment variables (every service flag has one: `blepos ingest --help`).
# Your site and model live in the volume blepos-data (/data), which starts empty: site.json is needed;
# model.npz (`blepos train` on your site) is optional. Without it the localizer runs its default filter
# and the classifier waits for the file. The bundled model is never used for your site.
# No Docker engine runs in CI: tests/test_deploy.py checks this file, alone and with docker-compose.demo.yml,
# with `docker-compose config` and runs every blepos service's command natively with the environment set here.

x-blepos: &blepos
  image: blepos:latest
  build:
    context: .
    dockerfile: deploy/Dockerfile
  init: true
  restart: unless-stopped
  volumes:
    - blepos-data:/data

x-env: &env
  BLEPOS_CONNECT: '["tcp/router:7447"]'
  BLEPOS_SITE: /data/site.json
  BLEPOS_LOG_FORMAT: json
  BLEPOS_LOG_LEVEL: INFO
  BLEPOS_STATS_INTERVAL_S: "60"

x-healthcheck: &healthcheck
  interval: 15s
  timeout: 10s
  retries: 4
  start_period: 20s

services:
  router:
    image: eclipse/zenoh:${ZENOH_VERSION:-1.10.1}
    init: true
    restart: unless-stopped
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "7447:7447"
      - "8000:8000"
    healthcheck:
      <<: *healthcheck
      # the REST plugin answers a query once the router is up (busybox wget of the Alpine image).
      # Services only wait for the router to start: they connect as clients and retry until it listens.
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/blepos/**"]

  mosquitto:
    image: eclipse-mosquitto:2
    init: true
    restart: unless-stopped
    command: ["mosquitto", "-c", "/mosquitto/config/mosquitto.conf"]
    volumes:
      - ./deploy/mosquitto/mosquitto.conf:/mosquitto/config/mosquitto.conf:ro
    ports:
      - "1883:1883"
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "mosquitto_sub", "-h", "127.0.0.1", "-t", "$$SYS/broker/version", "-C", "1", "-W", "5"]

  ingest:
    <<: *blepos
    command: ["blepos", "ingest"]
    environment:
      <<: *env
      # ESPresense nodes publish to this broker (docs/espresense.md); needs a gateway-mode site
      BLEPOS_MQTT_URL: mqtt://mosquitto:1883
    depends_on:
      router:
        condition: service_started
      mosquitto:
        condition: service_healthy
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "python", "-m", "blepos.services.healthcheck", "ingest"]

  classifier:
    <<: *blepos
    command: ["blepos", "classifier"]
    environment:
      <<: *env
      # your site's model; while the file is missing the classifier waits for it (logged, unhealthy)
      BLEPOS_MODEL: /data/model.npz
      BLEPOS_WAIT_FOR_MODEL: "true"
    depends_on:
      router:
        condition: service_started
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "python", "-m", "blepos.services.healthcheck", "classifier"]

  # Scale out: `docker compose up -d --scale localizer=3`. The replicas share the targets by
  # rendezvous hashing over their liveliness tokens (each replica's instance id is its own hostname
  # and pid) and take over a dead replica's targets (docs/scaling.md). Or set `deploy.replicas`.
  localizer:
    <<: *blepos
    command: ["blepos", "localizer"]
    environment:
      <<: *env
      # the learned filter parameters and the spec `blepos train` chose (BLEPOS_SPEC overrides it);
      # without the file: the default spec and the site's path loss, logged (restart once it is there)
      BLEPOS_MODEL: /data/model.npz
      BLEPOS_MODEL_OPTIONAL: "true"
      # what self-calibration (the default spec) learned of the building's radio survives a restart
      BLEPOS_SELFCAL_STATE: /data/selfcal.json
    depends_on:
      router:
        condition: service_started
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "python", "-m", "blepos.services.healthcheck", "localizer"]

  dashboard:
    <<: *blepos
    command: ["blepos", "dashboard"]
    environment:
      <<: *env
      BLEPOS_HTTP_HOST: 0.0.0.0
      BLEPOS_HTTP_PORT: "8080"
    ports:
      - "8080:8080"
    depends_on:
      router:
        condition: service_started
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "python", "-m", "blepos.services.healthcheck", "dashboard", "--http"]

  # each target's room and x/y/z to Home Assistant: point BLEPOS_MQTT_URL at the broker HA listens to
  homeassistant:
    <<: *blepos
    command: ["blepos", "homeassistant"]
    environment:
      <<: *env
      BLEPOS_MQTT_URL: mqtt://mosquitto:1883
    depends_on:
      router:
        condition: service_started
      mosquitto:
        condition: service_healthy
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "python", "-m", "blepos.services.healthcheck", "homeassistant"]

volumes:
  blepos-data:
