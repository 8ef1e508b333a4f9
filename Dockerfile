# The study server (rdyn) for docker-compose.yml: the package installed from this checkout.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app
# Migrations, templates and static files are read from the source tree: install it editable.
COPY pyproject.toml README.md alembic.ini ./
COPY app ./app
COPY migrations ./migrations
COPY templates ./templates
COPY static ./static
RUN pip install -e . \
    && useradd --system --home-dir /app --shell /usr/sbin/nologin rdyn \
    && mkdir -p /app/data \
    && rdyn build-queries --n 10000 --subqueries 2 --seed 0 --out /app/data/queries-s2-n10000-seed0.npz \
    && chown -R rdyn /app/data

USER rdyn
EXPOSE 8000
# Without a DATABASE_URL this serves SQLite in /app/data; docker-compose.yml sets PostgreSQL.
CMD ["sh", "-c", "rdyn db upgrade && rdyn demo && exec rdyn serve --host 0.0.0.0 --port 8000 --workers 2"]
