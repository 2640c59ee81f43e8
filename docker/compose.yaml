# The paper's scenario distributed over containers, one process per container:
#
#   docker compose -f docker/compose.yaml up --scale agent=15
#
# router: a standalone Zenoh router; worldsim, leader and every agent are Zenoh
# clients of it. Replica n of `agent` runs robot n-1 (docker/agent-entrypoint.sh),
# so scale it to the scenario's robot count (15 in paper.toml). worldsim writes
# the results into the named volume `runs` (/data/${ZENFORM_RUN:-run}).
#
# Optional variables: ZENFORM_SCENARIO (a path inside the image),
# ZENFORM_NAMESPACE, ZENFORM_RUN (result folder name), ZENFORM_SPEED, and
# ZENFORM_SET, one scenario override for every process (default: the bases
# limited to 2 m/s, as `make demo` has them; control.v_max=inf for the paper's
# unlimited law).
name: zenform

x-zenform: &zenform
  image: zenform:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile
    target: runtime

services:
  router:
    <<: *zenform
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
    <<: *zenform
    command: >-
      worldsim ${ZENFORM_SCENARIO:-/opt/zenform/scenarios/paper.toml}
      --set ${ZENFORM_SET:-control.v_max=2.0}
      --namespace ${ZENFORM_NAMESPACE:-zenform/demo}
      --mode client --connect tcp/router:7447 --congestion drop --batch
      --out /data/${ZENFORM_RUN:-run}
      --run-mode realtime --speed ${ZENFORM_SPEED:-1}
      --start-timeout 180
    volumes:
      - runs:/data
    depends_on:
      router:
        condition: service_healthy
    # on SIGTERM worldsim stops the run and writes what it has recorded
    stop_grace_period: 60s

  leader:
    <<: *zenform
    command: >-
      leader ${ZENFORM_SCENARIO:-/opt/zenform/scenarios/paper.toml}
      --set ${ZENFORM_SET:-control.v_max=2.0}
      --namespace ${ZENFORM_NAMESPACE:-zenform/demo}
      --mode client --connect tcp/router:7447 --congestion drop --batch
    depends_on:
      router:
        condition: service_healthy

  agent:
    <<: *zenform
    # execs `zenform agent <command> --robot <replica number - 1>`
    entrypoint: ["agent-entrypoint.sh"]
    command: >-
      ${ZENFORM_SCENARIO:-/opt/zenform/scenarios/paper.toml}
      --set ${ZENFORM_SET:-control.v_max=2.0}
      --namespace ${ZENFORM_NAMESPACE:-zenform/demo}
      --mode client --connect tcp/router:7447 --congestion drop --batch
      --ready-timeout 180
    depends_on:
      router:
        condition: service_healthy
      worldsim:
        condition: service_started

volumes:
  runs: {}
