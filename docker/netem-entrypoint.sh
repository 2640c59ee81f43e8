#!/bin/sh
# netem-entrypoint.sh CMD [ARG...]: add a tc netem qdisc to this container's
# interface (egress), then exec CMD. Needs the image target `netem` (tc with
# the cap_net_admin file capability) and `cap_add: [NET_ADMIN]`; see
# docker/compose.netem.yaml. NETEM_DEV, NETEM_DELAY, NETEM_JITTER, NETEM_LOSS.
set -eu

if [ $# -eq 0 ]; then
    echo "usage: netem-entrypoint.sh CMD [ARG...]" >&2
    exit 2
fi
dev=${NETEM_DEV:-eth0}
if ! tc qdisc add dev "$dev" root netem delay "${NETEM_DELAY:-50ms}" "${NETEM_JITTER:-10ms}" loss "${NETEM_LOSS:-0%}"; then
    echo "netem-entrypoint: tc failed; the container needs cap_add NET_ADMIN" \
        "and the image built with --target netem" >&2
    exit 1
fi
echo "netem-entrypoint: $dev: $(tc qdisc show dev "$dev" 2>&1 || true)" >&2
exec "$@"
