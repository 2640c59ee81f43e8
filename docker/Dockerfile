# syntax=docker/dockerfile:1
# The zenform images: every program (router, worldsim, leader, agent) is `zenform <subcommand>`.
#
#   docker build -f docker/Dockerfile -t zenform .                          # runtime (default)
#   docker build -f docker/Dockerfile --target agent -t zenform:agent .     # agents only
#   docker build -f docker/Dockerfile --target netem -t zenform:netem .     # agent + tc netem
#
# Stages: builder (wheels of the project and its dependencies) → base (user,
# folders, scripts, scenarios; no Python packages yet) → agent (zenform without
# the dependencies agents never import) → netem (agent + iproute2), and
# runtime (base + zenform with every dependency; the default, being last).
#
# The base image is an exact tag, python:3.11.11-slim-bookworm (Python 3.11.11,
# Debian 12), not a digest: a rebuild gets the same Python and Debian release,
# but the tag's Debian patch level may move. For a bit-for-bit base, append the
# digest you verified (`docker buildx imagetools inspect python:3.11.11-slim-bookworm`)
# to both FROM lines: python:3.11.11-slim-bookworm@sha256:<digest>.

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
    PIP_ROOT_USER_ACTION=ignore \
    MPLBACKEND=Agg
# /data: the results (compose mounts the `runs` volume there); /secure: one
# identity's keys (compose.secure.yaml). A named volume mounted on them for the
# first time takes their owner, the image's user: it can write /data.
RUN groupadd --gid 10001 zenform \
    && useradd --uid 10001 --gid 10001 --create-home --home-dir /home/zenform \
        --shell /usr/sbin/nologin zenform \
    && install -d -o zenform -g zenform /data \
    && install -d -m 0700 -o zenform -g zenform /secure
COPY --chmod=0755 docker/netem-entrypoint.sh docker/secure-init.py /usr/local/bin/
COPY scenarios/ /opt/zenform/scenarios/
WORKDIR /home/zenform
ENTRYPOINT ["zenform"]
CMD ["--help"]


# An agent imports eclipse-zenoh, numpy, msgpack and tomli-w (the scenario
# loader) and nothing else (tests/test_docker.py runs one with everything else
# blocked): zenform goes in without its dependencies, then those four (and what
# they need) from the same wheels. No rerun, pyarrow, matplotlib, scipy, mcap,
# cryptography or rich.
FROM base AS agent
# /wheels is bind-mounted from the builder for this one step: it never becomes a
# layer of the image, so there is nothing left to remove afterwards.
RUN --mount=type=bind,from=builder,source=/wheels,target=/wheels \
    pip install --no-cache-dir --no-index --find-links=/wheels --no-deps /wheels/zenform-*.whl \
    && pip install --no-cache-dir --no-index --find-links=/wheels \
        eclipse-zenoh numpy msgpack tomli-w
USER zenform


# The agent with tc for netem. tc gets the cap_net_admin file capability, so the
# non-root user can shape its own interface when the container has
# `cap_add: [NET_ADMIN]` (docker/compose.netem.yaml); nothing runs as root at run time.
FROM agent AS netem
USER root
RUN apt-get update \
    && apt-get install -y --no-install-recommends iproute2 libcap2-bin \
    && setcap cap_net_admin+ep "$(readlink -f "$(command -v tc)")" \
    && rm -rf /var/lib/apt/lists/*
USER zenform


# Everything: router, worldsim (report.png: matplotlib), leader, simulate, report,
# sweep, secure (cryptography), run (rerun).
FROM base AS runtime
RUN --mount=type=bind,from=builder,source=/wheels,target=/wheels \
    pip install --no-cache-dir --no-index --find-links=/wheels /wheels/*.whl
USER zenform
