# syntax=docker/dockerfile:1
# The zenform image: every program (router, worldsim, leader, agent) is `zenform <subcommand>`.
#
#   docker build -f docker/Dockerfile -t zenform .                          # default target
#   docker build -f docker/Dockerfile --target netem -t zenform:netem .     # + tc netem
#
# Stages: builder (wheels of the project and its dependencies) → base (the
# runtime, no compilers) → netem (base + iproute2) and runtime (base, the
# default because it is the last stage).

FROM python:3.11.11-slim-bookworm AS builder
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY zenform/ zenform/
COPY agent/ agent/
COPY leader/ leader/
COPY worldsim/ worldsim/
COPY launch/ launch/
# the project and every dependency as wheels (the dependencies ship binary wheels)
RUN pip wheel . -w /wheels


FROM python:3.11.11-slim-bookworm AS base
ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg
RUN groupadd --gid 10001 zenform \
    && useradd --uid 10001 --gid 10001 --create-home --home-dir /home/zenform \
        --shell /usr/sbin/nologin zenform \
    && install -d -o zenform -g zenform /data
# /wheels is bind-mounted from the builder for this one step: it never becomes a
# layer of the image, so there is nothing left to remove afterwards.
RUN --mount=type=bind,from=builder,source=/wheels,target=/wheels \
    pip install --no-cache-dir --no-index --find-links=/wheels /wheels/*.whl
COPY --chmod=0755 docker/agent-entrypoint.sh docker/netem-entrypoint.sh /usr/local/bin/
COPY scenarios/ /opt/zenform/scenarios/
WORKDIR /home/zenform
USER zenform
ENTRYPOINT ["zenform"]
CMD ["--help"]


# tc for netem. tc gets the cap_net_admin file capability, so the non-root user
# can shape its own interface when the container has `cap_add: [NET_ADMIN]`
# (docker/compose.netem.yaml); nothing runs as root at run time.
FROM base AS netem
USER root
RUN apt-get update \
    && apt-get install -y --no-install-recommends iproute2 \
    && setcap cap_net_admin+ep "$(readlink -f "$(command -v tc)")" \
    && rm -rf /var/lib/apt/lists/*
USER zenform


FROM base AS runtime
