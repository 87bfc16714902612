# cardiopace with Docker Compose.
#
# Default (one container, SQLite in a volume):
#
#   docker compose up -d --build            # then open http://localhost:8000
#
# Scale-out (profile "scale"): two cardiopace processes on one PostgreSQL and one Redis.
# A session runs in one process (a lease in Redis), a clinician on either process sees every
# session live, and when a process dies the other takes its sessions over within ~11 s.
#
#   export CARDIOPACE_PG_PASSWORD=$(python3 -c 'import secrets; print(secrets.token_urlsafe(24))')
#   docker compose --profile scale up -d --build postgres redis cardiopace-a cardiopace-b
#   # then http://localhost:8001 or http://localhost:8002 (put a load balancer in front)
#
# Name the scale-out services as above: `--profile scale up` alone would also start the
# SQLite service, which is the default profile.
#
# Secrets: none is set here. The service generates its signing key into its volume on first
# start (/data/secret_key, mode 0600); the scale-out pair shares one volume, so both sign and
# check tokens with the same key. The PostgreSQL password comes from the host environment (or
# an env file outside version control: .dockerignore keeps *.env files out of the image); the
# compose file refuses to start the scale-out set without it. To supply your own signing key:
#
#   python3 -c 'import secrets; print("CARDIOPACE_SECRET_KEY=" + secrets.token_urlsafe(48))' \
#     > cardiopace.env && chmod 600 cardiopace.env
#
# and give the services the line `env_file: cardiopace.env`.

services:
  cardiopace:
    build:
      context: .
    image: cardiopace:latest
    ports:
      # Publish on 127.0.0.1:8000:8000 instead to reach the service from this host only.
      - "8000:8000"
    volumes:
      - cardiopace-data:/data
    environment:
      # Browser origins allowed on the API and the WebSocket; set a comma-separated list in
      # the shell (or in .env next to this file) when the service is reached under another name.
      CARDIOPACE_ALLOWED_ORIGINS: ${CARDIOPACE_ALLOWED_ORIGINS:-http://localhost:8000}
    restart: unless-stopped

  postgres:
    profiles: ["scale"]
    image: postgres:15
    environment:
      POSTGRES_USER: cardiopace
      POSTGRES_DB: cardiopace
      POSTGRES_PASSWORD: ${CARDIOPACE_PG_PASSWORD:?set CARDIOPACE_PG_PASSWORD for the scale profile}
    volumes:
      - cardiopace-pg:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U cardiopace -d cardiopace"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  redis:
    profiles: ["scale"]
    image: redis:7
    # live state only (the bus and the leases): no persistence
    command: ["redis-server", "--save", "", "--appendonly", "no"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  cardiopace-a: &scaled
    profiles: ["scale"]
    image: cardiopace:latest
    build:
      context: .
    depends_on:
      postgres:
        condition: service_healthy
      redis:
        condition: service_healthy
    ports:
      - "8001:8000"
    volumes:
      - cardiopace-scale-data:/data
    environment:
      CARDIOPACE_DATABASE_URL: postgresql+psycopg://cardiopace:${CARDIOPACE_PG_PASSWORD:?set CARDIOPACE_PG_PASSWORD for the scale profile}@postgres:5432/cardiopace
      CARDIOPACE_REDIS_URL: ${CARDIOPACE_REDIS_URL:-redis://redis:6379/0}
      CARDIOPACE_ALLOWED_ORIGINS: ${CARDIOPACE_ALLOWED_ORIGINS:-http://localhost:8001,http://localhost:8002}
    restart: unless-stopped

  cardiopace-b:
    <<: *scaled
    ports:
      - "8002:8000"

volumes:
  cardiopace-data:
  cardiopace-pg:
  cardiopace-scale-data:
