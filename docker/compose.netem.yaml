# Override: every agent's egress through tc netem (delay, jitter, loss; over Zenoh's TCP
# a lost segment is retransmitted: loss shows as delay, not as lost messages).
#
#   docker compose -f docker/compose.yaml -f docker/compose.netem.yaml up --scale agent=15
#   NETEM_DELAY=100ms NETEM_JITTER=20ms NETEM_LOSS=1% docker compose -f ... up --scale agent=15
#
# The agents use the image target `netem` (iproute2; tc carries the
# cap_net_admin file capability, so the agent still runs as the non-root user)
# and need NET_ADMIN in their capability set. netem-entrypoint.sh adds
#   tc qdisc add dev eth0 root netem delay $NETEM_DELAY $NETEM_JITTER loss $NETEM_LOSS
# and then execs the usual agent entrypoint.
services:
  agent:
    image: zenform:netem
    build:
      target: netem
    cap_add:
      - NET_ADMIN
    entrypoint: ["netem-entrypoint.sh", "agent-entrypoint.sh"]
    environment:
      NETEM_DEV: ${NETEM_DEV:-eth0}
      NETEM_DELAY: ${NETEM_DELAY:-50ms}
      NETEM_JITTER: ${NETEM_JITTER:-10ms}
      NETEM_LOSS: ${NETEM_LOSS:-0%}
