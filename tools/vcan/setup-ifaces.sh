#!/usr/bin/env bash
# Create (or reset) the virtual CAN interfaces the SocketCAN test tier expects. Needs
# CAP_NET_ADMIN (root). Idempotent: an interface that exists is reconfigured, not duplicated.
#
#   $STEWART_VCAN            (vcan0)  FD-capable (MTU 72), no qdisc: the everyday bus
#   $STEWART_VCAN_CLASSICAL  (vcan1)  classical CAN only (MTU 16): FD frames are refused
#   $STEWART_VCAN_TXFULL     (vcan2)  FD-capable, egress shaped by a tbf qdisc with a
#                                     160-byte queue: after ~15 frames sends fail with ENOBUFS,
#                                     like a real controller whose TX queue is full (no ACK)
#   $STEWART_VCAN_STALLED    (vcan3)  FD-capable, tbf with a huge queue: frames pile up in the
#                                     qdisc until the *socket's* send buffer is full
#   $STEWART_VCAN_DOWN       (vcan4)  exists but administratively down: sends give ENETDOWN
#
# Note: vcan's default MTU is 72 (CAN FD); a classical-only vcan needs `mtu 16` explicitly.
set -euo pipefail

VCAN="${STEWART_VCAN:-vcan0}"
CLASSICAL="${STEWART_VCAN_CLASSICAL:-vcan1}"
TXFULL="${STEWART_VCAN_TXFULL:-vcan2}"
STALLED="${STEWART_VCAN_STALLED:-vcan3}"
DOWN="${STEWART_VCAN_DOWN:-vcan4}"

say() { echo "[vcan-setup] $*"; }

modprobe vcan 2>/dev/null || true      # may be built in, or already loaded
modprobe can_raw 2>/dev/null || true
modprobe sch_tbf 2>/dev/null || true

# make_if NAME MTU UP(yes/no)
make_if() {
    local name=$1 mtu=$2 up=$3
    if [[ ! -e /sys/class/net/$name ]]; then
        ip link add dev "$name" type vcan
    fi
    ip link set dev "$name" down          # vcan refuses MTU changes while up (EBUSY)
    ip link set dev "$name" mtu "$mtu"
    tc qdisc del dev "$name" root 2>/dev/null || true
    if [[ $up == yes ]]; then
        ip link set dev "$name" up
    fi
}

make_if "$VCAN" 72 yes
make_if "$CLASSICAL" 16 yes
make_if "$TXFULL" 72 yes
make_if "$STALLED" 72 yes
make_if "$DOWN" 72 no

# 8 bit/s = 1 byte/s: effectively a bus nobody acknowledges. burst 80 lets the first 5
# classical frames (16 bytes each in the kernel's accounting) out at once.
tc qdisc add dev "$TXFULL" root tbf rate 8bit burst 80 limit 160
tc qdisc add dev "$STALLED" root tbf rate 8bit burst 80 limit 1000000

say "interfaces ready:"
ip -brief link show type vcan | sed 's/^/[vcan-setup]   /'
tc qdisc show dev "$TXFULL" | sed "s/^/[vcan-setup]   $TXFULL: /"
tc qdisc show dev "$STALLED" | sed "s/^/[vcan-setup]   $STALLED: /"
