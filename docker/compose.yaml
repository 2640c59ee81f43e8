# The paper's scenario distributed over containers, one process per container:
#
#   docker compose -f docker/compose.yaml up
#
# router: a standalone Zenoh router; worldsim, leader and every agent are Zenoh
# clients of it, with the flags `zenform run` gives its nodes in realtime
# (--congestion drop --batch), so latencies compare with the README's tables.
# `agent` runs 15 identical replicas (paper.toml's 15 robots): each starts
# without --robot and claims a free robot slot from worldsim (the project's
# slot claiming, docs/multi-host.md); a replica that finds every slot taken
# exits 0 (`--scale agent=20` runs 15 robots and 5 agents that leave at once).
# worldsim waits up to --start-timeout for all 15 agents and the leader to be
# alive, then starts the clock; it writes the results into /data/${ZENFORM_RUN:-run}
# of the named volume `runs` (or of a host folder: ZENFORM_RESULTS, see below).
#
# Optional variables: ZENFORM_SCENARIO (a path inside the image; scale `agent`
# to its robot count), ZENFORM_NAMESPACE, ZENFORM_RUN (result folder name),
# ZENFORM_SPEED, ZENFORM_SET (one scenario override for every process; default:
# the bases limited to 2 m/s, as `make demo` has them; control.v_max=inf for the
# paper's unlimited law), ZENFORM_START_TIMEOUT, ZENFORM_RESULTS (an absolute
# host folder instead of the `runs` volume) with ZENFORM_UID/ZENFORM_GID (the
# user worldsim runs as, default the image's 10001:10001: the folder must be
# writable by it).
name: zenform

x-runtime: &runtime
  image: zenform:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile
    target: runtime

services:
  router:
    <<: *runtime
    command: router -l tcp/0.0.0.0:7447 --allow-open  # the compose network only
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - import socket; socket.create_connection(('127.0.0.1', 7447), 2).close()
      interval: 2s
      timeout: 3s
      retries: 30

  worldsim:
    <<: *runtime
    command: >-
      worldsim ${ZENFORM_SCENARIO:-/opt/zenform/scenarios/paper.toml}
      --set ${ZENFORM_SET:-control.v_max=2.0}
      --namespace ${ZENFORM_NAMESPACE:-zenform/demo}
      --mode client --connect tcp/router:7447 --congestion drop --batch --no-multicast-scouting
      --out /data/${ZENFORM_RUN:-run} --force
      --run-mode realtime --speed ${ZENFORM_SPEED:-1}
      --start-timeout ${ZENFORM_START_TIMEOUT:-120}
    # the image's user owns the `runs` volume (it takes /data's owner when first
    # mounted); a host folder (ZENFORM_RESULTS) must be writable by this uid
    user: "${ZENFORM_UID:-10001}:${ZENFORM_GID:-10001}"
    environment:
      MPLCONFIGDIR: /tmp/matplotlib  # another uid cannot write the image user's home
    volumes:
      - ${ZENFORM_RESULTS:-runs}:/data
    depends_on:
      router:
        condition: service_healthy
    # on SIGTERM worldsim stops the run and writes what it has recorded
    stop_grace_period: 60s

  leader:
    <<: *runtime
    command: >-
      leader ${ZENFORM_SCENARIO:-/opt/zenform/scenarios/paper.toml}
      --set ${ZENFORM_SET:-control.v_max=2.0}
      --namespace ${ZENFORM_NAMESPACE:-zenform/demo}
      --mode client --connect tcp/router:7447 --congestion drop --batch --no-multicast-scouting
    depends_on:
      router:
        condition: service_healthy

  agent:
    # the slim image: zenform without rerun, pyarrow, matplotlib, scipy
    image: zenform:agent
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: agent
    # no --robot: the agent claims a free slot from worldsim (and retries until
    # worldsim answers, up to --ready-timeout)
    command: >-
      agent ${ZENFORM_SCENARIO:-/opt/zenform/scenarios/paper.toml}
      --set ${ZENFORM_SET:-control.v_max=2.0}
      --namespace ${ZENFORM_NAMESPACE:-zenform/demo}
      --mode client --connect tcp/router:7447 --congestion drop --batch --no-multicast-scouting
      --ready-timeout 120
    deploy:
      replicas: 15
    depends_on:
      router:
        condition: service_healthy
      worldsim:
        condition: service_started

volumes:
  runs: {}
