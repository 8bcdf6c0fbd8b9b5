# One image for every role of the formation stack; the command chooses the role:
#   formation plant SCENARIO ...            the plant (physics, ODrive-like axes, localisation)
#   formation robot SCENARIO --id N ...     one robot
#   python -m protocol.zenoh_config router --config docker/router.json5    the Zenoh router
# Build from the repository root:  docker build -f docker/Dockerfile -t formation .
FROM python:3.11.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg

# non-root user; /data is where records, timing files and logs go (a volume in compose)
RUN groupadd --system --gid 10001 formation \
    && useradd --system --uid 10001 --gid formation --home-dir /app --no-create-home \
       --shell /usr/sbin/nologin formation \
    && mkdir -p /data \
    && chown formation:formation /data

WORKDIR /app
# the build context is filtered by /.dockerignore (sources, scenarios, docker/ only)
COPY . /app
RUN pip install --no-cache-dir /app \
    && python -c "import formation, agents, plant, protocol, zenoh, can, cantools"

USER 10001:10001
VOLUME ["/data"]
# Zenoh router port (the other roles only connect out)
EXPOSE 7447
CMD ["formation", "--help"]
