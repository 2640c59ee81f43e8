# Override: every agent's egress through tc netem (delay, jitter, loss).
#
#   docker compose -f docker/compose.yaml -f docker/compose.netem.yaml up
#   NETEM_DELAY=100ms NETEM_JITTER=20ms NETEM_LOSS=1% docker compose -f ... up
#
# The agents use the image target `netem` (the agent image + iproute2; tc
# carries the cap_net_admin file capability, so the agent still runs as the
# non-root user) and need NET_ADMIN in their capability set.
# netem-entrypoint.sh adds
#   tc qdisc add dev eth0 root netem delay $NETEM_DELAY $NETEM_JITTER loss $NETEM_LOSS
# and then execs `zenform <the agent's command>` (slot claiming as without netem).
#
# Zenoh runs over TCP here: a segment netem drops is retransmitted by TCP, so
# NETEM_LOSS shows up as extra delay (a retransmission timeout, and head-of-line
# blocking of everything sent after it), never as a lost message. To lose
# messages, use the scenario's [network] impairment instead.
services:
  agent:
    image: zenform:netem
    build:
      target: netem
    cap_add:
      - NET_ADMIN
    entrypoint: ["netem-entrypoint.sh", "zenform"]
    environment:
      NETEM_DEV: ${NETEM_DEV:-eth0}
      NETEM_DELAY: ${NETEM_DELAY:-50ms}
      NETEM_JITTER: ${NETEM_JITTER:-10ms}
      NETEM_LOSS: ${NETEM_LOSS:-0%}
