# A fleet deployment: PostgreSQL, two API replicas behind a TLS reverse proxy (Caddy,
# deploy/Caddyfile) and one worker that runs the hourly control cycles, all but the proxy
# from the image of the repository's Dockerfile.
#
#   POSTGRES_PASSWORD=... SITE_ADDRESS=bldgctl.example.org \
#     docker compose -f deploy/compose.yaml up -d --build
#   docker compose -f deploy/compose.yaml exec api bldgctl keys create --role operator
#
# `bldgctl serve --no-scheduler` is an API replica that leaves the cycles to the worker;
# `bldgctl worker` runs them (add workers, and BLDGCTL_CYCLE_SHARDS, to spread an hour:
# advisory locks elect one leader per hour and shard). See docs/scaling.md.
name: bldgctl

x-bldgctl: &bldgctl
  image: bldgctl:latest
  build:
    context: ..
    dockerfile: Dockerfile
  restart: unless-stopped
  environment:
    BLDGCTL_DATABASE_URL: "postgresql+psycopg://bldgctl:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@postgres:5432/bldgctl"
    BLDGCTL_LOG_LEVEL: info
  depends_on:
    postgres:
      condition: service_healthy
    migrate:
      condition: service_completed_successfully

services:
  postgres:
    image: postgres:16
    restart: unless-stopped
    environment:
      POSTGRES_USER: bldgctl
      POSTGRES_DB: bldgctl
      POSTGRES_PASSWORD: "${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}"
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U bldgctl -d bldgctl"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 10s

  # Migrate once, before any replica starts, so replicas never race on a migration.
  migrate:
    <<: *bldgctl
    restart: "no"
    command: ["db", "upgrade"]
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      disable: true

  api:
    <<: *bldgctl
    command: ["serve", "--no-scheduler"]
    deploy:
      replicas: 2
    # Reached only through the proxy (https); no host port of its own.
    expose:
      - "8080"
    healthcheck:
      # /readyz: the process answers and its database does (503 otherwise).
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/readyz', timeout=4)"]
      interval: 30s
      timeout: 5s
      retries: 3
      start_period: 60s

  worker:
    <<: *bldgctl
    command: ["worker"]
    healthcheck:
      # The worker serves no HTTP: it writes a heartbeat file every 15 s while its
      # scheduler runs and its database answers; --check fails once it is 45 s old.
      test: ["CMD", "bldgctl", "worker", "--check"]
      interval: 30s
      timeout: 10s
      retries: 3
      start_period: 60s

  # TLS termination and load balancing over the api replicas: https on 443, and port 80
  # redirecting to it. A public site address gets a certificate by itself (ACME).
  proxy:
    image: caddy:2
    restart: unless-stopped
    environment:
      SITE_ADDRESS: "${SITE_ADDRESS:-localhost}"
    ports:
      - "80:80"
      - "443:443"
    volumes:
      - ./Caddyfile:/etc/caddy/Caddyfile:ro
      - caddy_data:/data
      - caddy_config:/config
    depends_on:
      - api

volumes:
  pgdata:
  caddy_data:
  caddy_config:
