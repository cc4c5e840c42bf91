#!/usr/bin/env bash
# Run any command where vcan0..vcan4 are up (tools/vcan/setup-ifaces.sh): natively when this
# kernel has vcan, else in the SocketCAN tier's QEMU microVM (tools/vcan/vm.sh), e.g. the
# controller and the emulator as two processes on vcan0:
#
#   tools/vcan/run.sh 'hil emulate -i socketcan -c vcan0 & hil run -i socketcan -c vcan0; wait'
#   tools/vcan/run.sh python -m hil demo -i socketcan -c vcan0 --out out/vcan-run/demo --no-plots
#   tools/vcan/run.sh            # an interactive shell in there (make vcan-shell)
#
# One argument is a shell command line (bash -c); several are the command and its arguments.
# The command runs in the current directory with the project venv first on PATH; in the VM the
# filesystem is read-only except <checkout>/out/vcan-run/ (write outputs there) and /tmp. The
# exit status is the command's; 3 if the VM did not boot or the run overran its cap.
#
# Environment: STEWART_VCAN_MODE auto|native|vm, STEWART_VCAN_TIMEOUT (default 900 s),
# STEWART_VCAN_BOOT_TIMEOUT (240 s), STEWART_VCAN_KERNEL, STEWART_VCAN_MEMORY (2G), VENV.
set -uo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
VENV="${VENV:-$ROOT/.venv}"
MODE="${STEWART_VCAN_MODE:-auto}"
TOTAL_TIMEOUT="${STEWART_VCAN_TIMEOUT:-900}"
BOOT_TIMEOUT="${STEWART_VCAN_BOOT_TIMEOUT:-240}"
MEMORY="${STEWART_VCAN_MEMORY:-2G}"
OUT="$ROOT/out/vcan-run"

log() { echo "[vcan-run] $*" >&2; }
verdict_fail() {  # verdict_fail MESSAGE [EXIT_STATUS]
    echo "[vcan-run] ERROR: $1" >&2
    exit "${2:-1}"
}

[[ -x "$VENV/bin/python" ]] || verdict_fail "no project venv at $VENV (run 'make' or set VENV)" 2
mkdir -p "$OUT/cache"
OUT="$(cd "$OUT" && pwd)"
rm -f "$OUT"/{vm.log,booted,run.rc,vng.rc,run-args,run-env}
if [[ $# -eq 0 ]]; then
    INTERACTIVE=1
    set -- bash -i
else
    INTERACTIVE=0
    [[ $# -eq 1 ]] && set -- bash -c "$1"
fi
printf '%s\0' "$@" > "$OUT/run-args"
printf '%s\n' "$VENV" "$PWD" > "$OUT/run-env"

SUDO=()
[[ $EUID -eq 0 ]] || SUDO=(sudo -n)
# shellcheck source=tools/vcan/vm.sh
source "$ROOT/tools/vcan/vm.sh"

run_native() {
    log "this kernel ($(uname -r)) has vcan: running natively"
    "${SUDO[@]}" bash "$ROOT/tools/vcan/setup-ifaces.sh" >&2 \
        || verdict_fail "could not set up vcan interfaces (needs root or passwordless sudo)" 2
    PATH="$VENV/bin:$PATH" "$@"
    exit $?
}

run_vm_interactive() {  # the shell on the VM's console: no time caps, no log
    local kernel vng="$VENV/bin/vng"
    kernel="$(find_kernel)" \
        || verdict_fail "no /boot/vmlinuz-* with vcan.ko under /lib/modules; run tools/vcan/install.sh" 3
    [[ -x "$vng" ]] || verdict_fail "virtme-ng not installed in $VENV; run tools/vcan/install.sh" 3
    log "booting $kernel in a QEMU microVM (TCG, no KVM; about 30 s); exit the shell to stop it"
    PATH="$VENV/bin:$PATH" "$vng" --disable-kvm --run "$kernel" --user root --memory "$MEMORY" \
        --cpus 2 --rwdir "$OUT" \
        --exec "bash '$ROOT/tools/vcan/guest-run.sh' '$OUT'"
    [[ -e "$OUT/run.rc" ]] || exit 3
    exit "$(cat "$OUT/run.rc")"
}

case "$MODE" in
    native) run_native "$@" ;;
    vm|auto)
        if [[ $MODE == auto ]] && native_vcan_available; then
            run_native "$@"
        fi
        if (( INTERACTIVE )); then
            run_vm_interactive
        fi
        run_vm "bash '$ROOT/tools/vcan/guest-run.sh' '$OUT'" run.rc
        ;;
    *) verdict_fail "STEWART_VCAN_MODE must be auto, native or vm (got '$MODE')" 2 ;;
esac
exit "$(cat "$OUT/run.rc")"
