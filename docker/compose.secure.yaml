# The compose demo secured: TLS with mutual authentication, a password per
# process and the router's access control (agent i may publish only robot i's
# keys), all from `zenform secure init` (zenform.transport.security):
#
#   docker compose -f docker/compose.secure.yaml up
#
# secure-init (the one container that runs as root, and exits) makes the keys
# once, for the namespace ${ZENFORM_NAMESPACE:-zenform/demo}, 15 robots and the
# router's name `router`, in the named volume `secure` (kept across runs; or
# ZENFORM_SECURE_SRC, an absolute host folder made by `zenform secure init
# --host router`, read there). It then copies each identity's files (its key,
# certificate and password, the CA certificate, the manifest; the router also
# the credentials and the ACL; never the CA key) into that identity's own volume
# `secure-<identity>`, owned by the image's user (uid 10001) and chmod 600/700:
# the container of that identity, running as that user, mounts only its own
# volume, read-only, at /secure, and can read its key there; no container sees
# another's key.
#
# The certificates are per robot, so the agents are one service per robot
# (agent-0 .. agent-14, ZENFORM_ROBOT) with --robot: slot claiming, which
# docker/compose.yaml uses, cannot pick a certificate (docs/multi-host.md).
# The other variables are docker/compose.yaml's; the results go to the `runs`
# volume of this project (zenform-secure_runs) or to ZENFORM_RESULTS, a host
# folder writable by uid 10001 (worldsim must run as the owner of its key).
name: zenform-secure

x-runtime: &runtime
  image: zenform:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile
    target: runtime

x-agent: &agent
  image: zenform:agent
  build:
    context: ..
    dockerfile: docker/Dockerfile
    target: agent
  # `zenform agent <command> --robot $ZENFORM_ROBOT --secure /secure` (exec: one process)
  entrypoint:
    - sh
    - -c
    - exec zenform agent "$$@" --robot "$$ZENFORM_ROBOT" --secure /secure
    - agent
  command: >-
    ${ZENFORM_SCENARIO:-/opt/zenform/scenarios/paper.toml}
    --set ${ZENFORM_SET:-control.v_max=2.0}
    --namespace ${ZENFORM_NAMESPACE:-zenform/demo}
    --mode client --connect tls/router:7447 --congestion drop --batch --no-multicast-scouting
    --ready-timeout 120
  depends_on:
    secure-init:
      condition: service_completed_successfully
    router:
      condition: service_healthy
    worldsim:
      condition: service_started

services:
  secure-init:
    <<: *runtime
    user: "0:0"  # reads keys of any owner, chowns the copies to the image's user
    entrypoint: ["secure-init.py"]
    command: >-
      --full /secure/full --out /secure/out
      --namespace ${ZENFORM_NAMESPACE:-zenform/demo} --robots 15 --host router
      --owner 10001:10001
    volumes:
      - ${ZENFORM_SECURE_SRC:-secure}:/secure/full
      - secure-router:/secure/out/router
      - secure-worldsim:/secure/out/worldsim
      - secure-leader:/secure/out/leader
      - secure-agent-0:/secure/out/agent-0
      - secure-agent-1:/secure/out/agent-1
      - secure-agent-2:/secure/out/agent-2
      - secure-agent-3:/secure/out/agent-3
      - secure-agent-4:/secure/out/agent-4
      - secure-agent-5:/secure/out/agent-5
      - secure-agent-6:/secure/out/agent-6
      - secure-agent-7:/secure/out/agent-7
      - secure-agent-8:/secure/out/agent-8
      - secure-agent-9:/secure/out/agent-9
      - secure-agent-10:/secure/out/agent-10
      - secure-agent-11:/secure/out/agent-11
      - secure-agent-12:/secure/out/agent-12
      - secure-agent-13:/secure/out/agent-13
      - secure-agent-14:/secure/out/agent-14

  router:
    <<: *runtime
    command: router -l tls/0.0.0.0:7447 --secure /secure
    volumes:
      - secure-router:/secure:ro
    depends_on:
      secure-init:
        condition: service_completed_successfully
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
      --mode client --connect tls/router:7447 --congestion drop --batch --no-multicast-scouting
      --secure /secure
      --out /data/${ZENFORM_RUN:-run} --force
      --run-mode realtime --speed ${ZENFORM_SPEED:-1}
      --start-timeout ${ZENFORM_START_TIMEOUT:-120}
    volumes:
      - secure-worldsim:/secure:ro
      - ${ZENFORM_RESULTS:-runs}:/data
    depends_on:
      secure-init:
        condition: service_completed_successfully
      router:
        condition: service_healthy
    stop_grace_period: 60s

  leader:
    <<: *runtime
    command: >-
      leader ${ZENFORM_SCENARIO:-/opt/zenform/scenarios/paper.toml}
      --set ${ZENFORM_SET:-control.v_max=2.0}
      --namespace ${ZENFORM_NAMESPACE:-zenform/demo}
      --mode client --connect tls/router:7447 --congestion drop --batch --no-multicast-scouting
      --secure /secure
    volumes:
      - secure-leader:/secure:ro
    depends_on:
      secure-init:
        condition: service_completed_successfully
      router:
        condition: service_healthy

  agent-0:
    <<: *agent
    environment: {ZENFORM_ROBOT: "0"}
    volumes: [secure-agent-0:/secure:ro]

  agent-1:
    <<: *agent
    environment: {ZENFORM_ROBOT: "1"}
    volumes: [secure-agent-1:/secure:ro]

  agent-2:
    <<: *agent
    environment: {ZENFORM_ROBOT: "2"}
    volumes: [secure-agent-2:/secure:ro]

  agent-3:
    <<: *agent
    environment: {ZENFORM_ROBOT: "3"}
    volumes: [secure-agent-3:/secure:ro]

  agent-4:
    <<: *agent
    environment: {ZENFORM_ROBOT: "4"}
    volumes: [secure-agent-4:/secure:ro]

  agent-5:
    <<: *agent
    environment: {ZENFORM_ROBOT: "5"}
    volumes: [secure-agent-5:/secure:ro]

  agent-6:
    <<: *agent
    environment: {ZENFORM_ROBOT: "6"}
    volumes: [secure-agent-6:/secure:ro]

  agent-7:
    <<: *agent
    environment: {ZENFORM_ROBOT: "7"}
    volumes: [secure-agent-7:/secure:ro]

  agent-8:
    <<: *agent
    environment: {ZENFORM_ROBOT: "8"}
    volumes: [secure-agent-8:/secure:ro]

  agent-9:
    <<: *agent
    environment: {ZENFORM_ROBOT: "9"}
    volumes: [secure-agent-9:/secure:ro]

  agent-10:
    <<: *agent
    environment: {ZENFORM_ROBOT: "10"}
    volumes: [secure-agent-10:/secure:ro]

  agent-11:
    <<: *agent
    environment: {ZENFORM_ROBOT: "11"}
    volumes: [secure-agent-11:/secure:ro]

  agent-12:
    <<: *agent
    environment: {ZENFORM_ROBOT: "12"}
    volumes: [secure-agent-12:/secure:ro]

  agent-13:
    <<: *agent
    environment: {ZENFORM_ROBOT: "13"}
    volumes: [secure-agent-13:/secure:ro]

  agent-14:
    <<: *agent
    environment: {ZENFORM_ROBOT: "14"}
    volumes: [secure-agent-14:/secure:ro]

volumes:
  runs: {}
  secure: {}
  secure-router: {}
  secure-worldsim: {}
  secure-leader: {}
  secure-agent-0: {}
  secure-agent-1: {}
  secure-agent-2: {}
  secure-agent-3: {}
  secure-agent-4: {}
  secure-agent-5: {}
  secure-agent-6: {}
  secure-agent-7: {}
  secure-agent-8: {}
  secure-agent-9: {}
  secure-agent-10: {}
  secure-agent-11: {}
  secure-agent-12: {}
  secure-agent-13: {}
  secure-agent-14: {}
