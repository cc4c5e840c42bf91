#!/usr/bin/env bash
# Idempotent installer for the SocketCAN test tier (tools/vcan/run-tier.sh).
#
# Installs, only when missing:
#   - Debian packages: linux-image-amd64 (a stock kernel with CONFIG_CAN_VCAN=m, booted in a
#     QEMU microVM when the host kernel has no SocketCAN), qemu-system-x86, busybox-static
#     (virtme-ng's guest init), iproute2 (`ip`), kmod (`modprobe`).
#   - PyPI: virtme-ng (the `vng` command) into the project venv (.venv inside this checkout,
#     or $VENV).
# A second run with everything present does nothing and takes well under a second.
# Needs root (or sudo) only when it actually has to install Debian packages.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
VENV="${VENV:-$ROOT/.venv}"
APT_PKGS=(linux-image-amd64 qemu-system-x86 busybox-static iproute2 kmod)

log() { echo "[vcan-install] $*"; }
die() { echo "[vcan-install] ERROR: $*" >&2; exit 1; }

pkg_installed() {
    [[ "$(dpkg-query -W -f='${Status}' "$1" 2>/dev/null || true)" == "install ok installed" ]]
}

# A kernel image under /boot whose module tree ships vcan.ko (any compression).
kernel_with_vcan() {
    local img ver
    for img in /boot/vmlinuz-*; do
        [[ -e "$img" ]] || continue
        ver="${img#/boot/vmlinuz-}"
        if compgen -G "/lib/modules/$ver/kernel/drivers/net/can/vcan.ko*" >/dev/null; then
            echo "$img"
            return 0
        fi
    done
    return 1
}

SUDO=()
if [[ $EUID -ne 0 ]]; then
    SUDO=(sudo)
fi

missing=()
for p in "${APT_PKGS[@]}"; do
    pkg_installed "$p" || missing+=("$p")
done

if ((${#missing[@]})); then
    command -v apt-get >/dev/null || die "apt-get not found; install by hand: ${missing[*]}"
    log "Debian packages missing: ${missing[*]}"
    log "running: apt-get update"
    "${SUDO[@]}" env DEBIAN_FRONTEND=noninteractive apt-get update -q
    log "running: apt-get install -y --no-install-recommends ${missing[*]}"
    "${SUDO[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -q \
        --no-install-recommends -o Dpkg::Options::=--force-confdef \
        -o Dpkg::Options::=--force-confold "${missing[@]}"
else
    log "Debian packages already installed: ${APT_PKGS[*]}"
fi

if img="$(kernel_with_vcan)"; then
    log "kernel with vcan.ko: $img"
else
    die "no /boot/vmlinuz-* with a vcan.ko under /lib/modules/<version>/ after installing linux-image-amd64"
fi
[[ -r "$img" ]] || die "$img is not readable (vng needs to read the kernel image)"

[[ -x "$VENV/bin/python" ]] || die "no project venv at $VENV (create it first, e.g. with 'make')"
if [[ -x "$VENV/bin/vng" ]]; then
    log "virtme-ng already in $VENV ($("$VENV/bin/vng" --version 2>/dev/null || echo '?'))"
else
    log "running: $VENV/bin/pip install virtme-ng"
    "$VENV/bin/pip" install --quiet --disable-pip-version-check virtme-ng
    [[ -x "$VENV/bin/vng" ]] || die "pip installed virtme-ng but $VENV/bin/vng is missing"
    log "installed virtme-ng ($("$VENV/bin/vng" --version 2>/dev/null || echo '?'))"
fi
log "done"
