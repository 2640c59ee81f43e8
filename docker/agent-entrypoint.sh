#!/bin/sh
# agent-entrypoint.sh [ARG...]: exec `zenform agent ARG... --robot ID`.
#
# ID is $ROBOT when set. Otherwise it comes from the compose replica number:
# `docker compose up --scale agent=15` names the replicas <project>-agent-1..15
# (compose v1: <project>_agent_1..) and replica n runs robot n-1. Inside the
# container the hostname is the container id, so the name is looked up by a
# reverse DNS query of the container's own address, which Docker's embedded DNS
# answers with "<container-name>.<network>"; $ZENFORM_AGENT_NAME overrides it.
set -eu

# robot_from_name NAME: print n-1 for a NAME "<prefix>-<n>" or "<prefix>_<n>"
# (a ".<domain>" suffix is dropped); fail for anything else.
robot_from_name() {
    name=${1%%.*}
    n=${name##*[-_]}
    prefix=${name%[-_]*}
    [ "$n" != "$name" ] && [ -n "$prefix" ] || return 1
    case $n in
        '' | 0* | *[!0-9]*) return 1 ;;
    esac
    [ ${#n} -le 6 ] || return 1
    echo $((n - 1))
}

# own_name: this container's name from the reverse lookup of its addresses
# (DNS only: /etc/hosts maps them to the container id), else the hostname.
own_name() {
    for ip in $(hostname -i 2>/dev/null || true); do
        set -- $(getent -s dns hosts "$ip" 2>/dev/null || true)
        if [ $# -ge 2 ]; then
            echo "$2"
            return 0
        fi
    done
    hostname
}

main() {
    if [ -z "${ROBOT:-}" ]; then
        name=${ZENFORM_AGENT_NAME:-$(own_name)}
        if ! ROBOT=$(robot_from_name "$name"); then
            echo "agent-entrypoint: cannot derive a robot id from the name '$name'" \
                "(expected <project>-agent-<n>, as docker compose --scale names replicas);" \
                "set ROBOT=<id>" >&2
            exit 2
        fi
        echo "agent-entrypoint: $name runs robot $ROBOT" >&2
    fi
    exec zenform agent "$@" --robot "$ROBOT"
}

# sourced with AGENT_ENTRYPOINT_SOURCED=1 (the tests), only the functions are defined
[ "${AGENT_ENTRYPOINT_SOURCED:-}" = 1 ] || main "$@"
