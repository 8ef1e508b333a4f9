# The study server with PostgreSQL: `docker compose up --build` (see docs/deployment.md).
# Secrets come from the environment (or an .env file next to this one), never from this file:
#   POSTGRES_PASSWORD  password of the database user rdyn (URL-safe characters only)
#   RDYN_ADMIN_TOKEN   the admin API / dashboard token
#   RDYN_SECRET_KEY    the secret that signs admin sessions
services:
  postgres:
    image: postgres:15
    restart: unless-stopped
    environment:
      POSTGRES_USER: rdyn
      POSTGRES_DB: rdyn
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U rdyn -d rdyn"]
      interval: 5s
      timeout: 5s
      retries: 10
      start_period: 10s

  app:
    build:
      context: .
      dockerfile: Dockerfile
    restart: unless-stopped
    depends_on:
      postgres:
        condition: service_healthy
    environment:
      DATABASE_URL: postgresql+psycopg://rdyn:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@postgres:5432/rdyn
      RDYN_ENVIRONMENT: production
      RDYN_ADMIN_TOKEN: ${RDYN_ADMIN_TOKEN:?set RDYN_ADMIN_TOKEN}
      RDYN_SECRET_KEY: ${RDYN_SECRET_KEY:?set RDYN_SECRET_KEY}
      RDYN_COOKIE_SECURE: ${RDYN_COOKIE_SECURE:-false}
    command:
      - sh
      - -c
      - rdyn db upgrade && rdyn demo && exec rdyn serve --host 0.0.0.0 --port 8000 --workers 2
    ports:
      # Loopback of the host only: put a TLS-terminating reverse proxy in front for participants.
      - "127.0.0.1:8000:8000"
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=5)"
      interval: 10s
      timeout: 6s
      retries: 5
      start_period: 60s

volumes:
  pgdata:
