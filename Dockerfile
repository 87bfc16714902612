# The cardiopace service image: the API and live view, the browser pages and the migrations.
#
#   docker build -t cardiopace .
#   docker run -p 8000:8000 -v cardiopace-data:/data cardiopace
#
# docker-compose.yml does the same. All state (the SQLite database and the generated secret
# key) lives in the /data volume, so the image can be rebuilt and replaced freely.

# ---------------------------------------------------------------- build stage
FROM python:3.11-slim AS build

# Every locked package ships a manylinux wheel for CPython 3.11 on x86_64, so by default no
# compiler is installed and pip takes wheels only (PIP_ONLY_BINARY=:all:): a missing wheel then
# fails the build at once, and no source build fetches its build dependencies (meson-python,
# Cython, ...), which pip neither pins nor hash-checks. Where no wheel exists (another CPU
# architecture, say), build with --build-arg BUILD_FROM_SOURCE=1: that adds the compilers and
# LAPACK here and the matching shared libraries in the runtime stage, and lets pip build from
# the locked, hash-checked source archives, with unpinned build dependencies.
ARG BUILD_FROM_SOURCE=0
# hadolint ignore=DL3008
RUN if [ "$BUILD_FROM_SOURCE" = "1" ]; then \
        apt-get update \
        && apt-get install -y --no-install-recommends \
            build-essential gfortran liblapack-dev libopenblas-dev \
        && rm -rf /var/lib/apt/lists/*; \
    fi

WORKDIR /src
COPY pyproject.toml README.md ./
COPY requirements/run.txt requirements/
COPY backend/ backend/
ENV PIP_DISABLE_PIP_VERSION_CHECK=1
# A virtual environment, so that the runtime stage takes the installed packages in one COPY
# and leaves pip's build trees behind. The packages are the lock's (requirements/run.txt: the
# service with its ble, pdf, postgres and redis extras), every file checked against its hash;
# then cardiopace itself, with no dependencies of its own and the lock's setuptools as its
# build backend, so that nothing unlocked is fetched.
RUN python -m venv /opt/venv \
    && if [ "$BUILD_FROM_SOURCE" != "1" ]; then export PIP_ONLY_BINARY=:all:; fi \
    && /opt/venv/bin/pip install --no-cache-dir --require-hashes -r requirements/run.txt \
    && /opt/venv/bin/pip install --no-cache-dir --no-deps --no-build-isolation .

# ---------------------------------------------------------------- runtime stage
FROM python:3.11-slim

ARG BUILD_FROM_SOURCE=0
# /data is created and owned by the service's user before VOLUME: a new named volume takes
# this ownership when first mounted, so the non-root service can write its database and
# secret key there. A bind-mounted host directory keeps its own owner: chown it to 10001.
# Debian's chromium renders the PDF reports (Playwright drives it; no browser download).
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends chromium fonts-dejavu-core \
    && if [ "$BUILD_FROM_SOURCE" = "1" ]; then \
        apt-get install -y --no-install-recommends libgfortran5 liblapack3 libopenblas0; \
    fi \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --user-group --uid 10001 --create-home --home-dir /home/cardiopace \
        --shell /usr/sbin/nologin cardiopace \
    && mkdir -p /data \
    && chown cardiopace:cardiopace /data \
    && chmod 0700 /data

COPY --from=build /opt/venv /opt/venv
WORKDIR /app
# cardiopace is installed as a regular (not editable) package, so the migrations and the
# pages, which live outside the package, are copied next to it and found through the
# environment below. Root owns them: the service only reads them.
COPY alembic/ /app/alembic/
COPY frontend/ /app/frontend/

# The origins are those of the published port on the Docker host; a deployment behind a
# reverse proxy or on another port overrides CARDIOPACE_ALLOWED_ORIGINS.
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    CARDIOPACE_DATA_DIR=/data \
    CARDIOPACE_HOST=0.0.0.0 \
    CARDIOPACE_ALEMBIC_DIR=/app/alembic \
    CARDIOPACE_CHROMIUM=/usr/bin/chromium \
    CARDIOPACE_ALLOWED_ORIGINS=http://localhost:8000,http://127.0.0.1:8000

VOLUME /data
USER cardiopace
EXPOSE 8000

# The image has no curl: the check uses the interpreter that is there anyway. urlopen raises on
# a refused connection, a timeout and any HTTP error status, and the exception exits 1.
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/health', timeout=4)"]

CMD ["cardiopace", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
