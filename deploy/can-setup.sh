#!/usr/bin/env bash
# Bring up the CAN interface the daemon uses (run as root).
#
#   deploy/can-setup.sh classic [IFACE] [BITRATE]            # CAN 2.0, default can0 1 Mbit/s
#   deploy/can-setup.sh fd [IFACE] [BITRATE] [DATA_BITRATE]  # CAN FD, default 1 / 5 Mbit/s
#   deploy/can-setup.sh vcan [IFACE]                         # virtual vcan0 (FD-capable)
#   deploy/can-setup.sh down IFACE                           # the interface is required
#
# The bit rates must match the board's; the [actuators.bus] table of the daemon
# configuration then names the interface: interface = "socketcan", channel = "can0",
# fd = true for CAN FD (SocketCAN takes its bit rates from here, not from the TOML).
# At boot, systemd-networkd does the same from deploy/systemd-networkd/ (docs/deploy.md).
set -euo pipefail

usage() {
    # The comment block at the top of this file, up to its first non-comment line.
    awk 'NR > 1 && /^#/ { print; next } NR > 1 { exit }' "$0"
    exit 2
}

mode=${1:-}
iface=${2:-}

case "$mode" in
classic)
    iface=${iface:-can0}
    ip link set "$iface" down 2>/dev/null || true
    ip link set "$iface" type can bitrate "${3:-1000000}" restart-ms 100
    ip link set "$iface" txqueuelen 1000
    ip link set "$iface" up
    ;;
fd)
    iface=${iface:-can0}
    ip link set "$iface" down 2>/dev/null || true
    ip link set "$iface" type can bitrate "${3:-1000000}" dbitrate "${4:-5000000}" fd on \
        restart-ms 100
    ip link set "$iface" txqueuelen 1000
    ip link set "$iface" up
    ;;
vcan)
    iface=${iface:-vcan0}
    modprobe vcan
    ip link show "$iface" >/dev/null 2>&1 || ip link add dev "$iface" type vcan
    ip link set "$iface" mtu 72   # 72 = CAN FD frames; 16 would allow classic frames only
    ip link set "$iface" up
    ;;
down)
    # No default here: taking down the wrong bus stops a board mid-walk.
    [ -n "$iface" ] || usage
    ip link set "$iface" down
    ;;
*)
    usage
    ;;
esac
ip -details link show "$iface"
