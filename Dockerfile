# bldgctl daemon image: CPU-only torch, SQLite in the /var/lib/bldgctl volume by default
# (set BLDGCTL_DATABASE_URL to a postgresql+psycopg:// URL for PostgreSQL, as
# deploy/compose.yaml does).
#
#   docker build -t bldgctl .
#   docker run -d --name bldgctl -p 8080:8080 -v bldgctl:/var/lib/bldgctl bldgctl
#   docker exec bldgctl bldgctl keys create --role operator   # the first operator key
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /src
# The Makefile's install steps: torch first, pinned to its CPU build so that no resolver
# pulls a CUDA build, then the package with the PostgreSQL driver.
RUN python -m pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
COPY pyproject.toml README.md constraints.txt ./
COPY controller ./controller
COPY service ./service
COPY migrations ./migrations
# constraints.txt: the exact versions tested (tools/refresh_constraints.py writes it).
RUN python -m pip install '.[postgres]' -c constraints.txt \
    && cd / && rm -rf /src

RUN useradd --system --uid 10001 --user-group --home-dir /var/lib/bldgctl \
        --shell /usr/sbin/nologin bldgctl \
    && mkdir -p /var/lib/bldgctl \
    && chown bldgctl:bldgctl /var/lib/bldgctl

ENV BLDGCTL_DATABASE_URL=sqlite:////var/lib/bldgctl/bldgctl.db \
    BLDGCTL_HOST=0.0.0.0 \
    BLDGCTL_PORT=8080
VOLUME ["/var/lib/bldgctl"]
WORKDIR /var/lib/bldgctl
USER bldgctl
EXPOSE 8080

# The slim image has no curl: ask /healthz with the standard library.
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD python -c "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('BLDGCTL_PORT', '8080'), timeout=4)" || exit 1

ENTRYPOINT ["bldgctl"]
CMD ["serve"]
