#!/bin/sh
# Virtual SocketCAN channels on this host for the compose profile "socketcan":
# one vcan<N> per robot (protocol/bus.py channel_name: robot N -> vcan<N>).
#
#   sudo docker/vcan-setup.sh up 1 2 3      load the vcan module, create and bring up vcan1..3
#   sudo docker/vcan-setup.sh down 1 2 3    delete them
#   docker/vcan-setup.sh check 1 2 3        exit 0 if all exist and are up
#
# Touches only vcan<N> interfaces (virtual, host-local: nothing is ever transmitted).
set -eu

usage() {
    echo "usage: $0 up|down|check ROBOT_ID..." >&2
    exit 2
}

[ $# -ge 2 ] || usage
action=$1
shift
for id in "$@"; do
    case $id in
        ''|*[!0-9]*) echo "$0: robot id must be a number, got '$id'" >&2; exit 2 ;;
    esac
done

case $action in
    up)
        if ! ip link add dev "vcanp$$" type vcan 2>/dev/null; then
            modprobe vcan 2>/dev/null || {
                echo "$0: no vcan support on this kernel (modprobe vcan failed):" \
                     "use the compose profile udp instead" >&2
                exit 1
            }
        else
            ip link del dev "vcanp$$"
        fi
        for id in "$@"; do
            if ! ip link show dev "vcan$id" >/dev/null 2>&1; then
                ip link add dev "vcan$id" type vcan
            fi
            ip link set up "vcan$id"
            echo "vcan$id up"
        done
        ;;
    down)
        for id in "$@"; do
            if ip link show dev "vcan$id" >/dev/null 2>&1; then
                ip link del dev "vcan$id"
                echo "vcan$id deleted"
            fi
        done
        ;;
    check)
        for id in "$@"; do
            [ -n "$(ip link show up dev "vcan$id" 2>/dev/null)" ] || {
                echo "vcan$id missing or down" >&2
                exit 1
            }
        done
        echo "ok"
        ;;
    *) usage ;;
esac
