#!/usr/bin/env bash
# Run the SocketCAN test tier (tests/socketcan) on a kernel that really has vcan.
#
#   tools/vcan/run-tier.sh [pytest args...]
#
# - If this machine's kernel has vcan (an existing vcan0, a working `modprobe vcan`, or a
#   working `ip link add ... type vcan`), the interfaces are set up here and pytest runs natively.
# - Otherwise Debian's stock kernel (tools/vcan/install.sh installs it) is booted in a QEMU
#   microVM with virtme-ng, which mounts this machine's filesystem read-only as its root, and
#   the tier runs in there. Reports go to $STEWART_SOCKETCAN_OUT (default out/socketcan/).
#
# Exits non-zero if the VM does not boot, pytest fails, no test ran, or ANY test was skipped:
# tests in this tier must run. The last line printed is always the "SocketCAN tier:" verdict.
#
# Environment:
#   STEWART_VCAN_MODE          auto (default) | native | vm
#   STEWART_VCAN_TIMEOUT       cap on the whole VM run, seconds (default 900)
#   STEWART_VCAN_BOOT_TIMEOUT  cap on the VM reaching the guest script, seconds (default 240)
#   STEWART_VCAN_KERNEL        kernel image to boot (default: newest /boot/vmlinuz-* with vcan.ko)
#   STEWART_VCAN_MEMORY        guest memory (default 2G)
#   STEWART_SOCKETCAN_OUT      reports folder (default <checkout>/out/socketcan)
#   VENV                       project venv (default <checkout>/.venv)
set -uo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
VENV="${VENV:-$ROOT/.venv}"
OUT="${STEWART_SOCKETCAN_OUT:-$ROOT/out/socketcan}"
MODE="${STEWART_VCAN_MODE:-auto}"
TOTAL_TIMEOUT="${STEWART_VCAN_TIMEOUT:-900}"
BOOT_TIMEOUT="${STEWART_VCAN_BOOT_TIMEOUT:-240}"
MEMORY="${STEWART_VCAN_MEMORY:-2G}"

log() { echo "[socketcan-tier] $*"; }
verdict_fail() {  # verdict_fail MESSAGE [EXIT_STATUS]: one clear last line, then exit
    echo "[socketcan-tier] ERROR: $1" >&2
    echo "SocketCAN tier: FAILED: $1"
    exit "${2:-1}"
}

[[ -x "$VENV/bin/python" ]] || verdict_fail "no project venv at $VENV (run 'make' or create it first)"

# Reports are replaced on every run; $OUT/cache (HOME, numba's cache in the VM) is kept.
mkdir -p "$OUT/cache"
OUT="$(cd "$OUT" && pwd)"
rm -f "$OUT"/{junit.xml,vm.log,booted,pytest.rc,vng.rc,pytest-args,venv-path}
printf '%s\0' "$@" > "$OUT/pytest-args"
[[ $# -gt 0 ]] || : > "$OUT/pytest-args"
echo "$VENV" > "$OUT/venv-path"

SUDO=()
[[ $EUID -eq 0 ]] || SUDO=(sudo -n)

native_vcan_available() {
    # Setting the interfaces up needs root; without it (and without passwordless sudo) use the
    # VM, which needs no privileges.
    [[ $EUID -eq 0 ]] || sudo -n true 2>/dev/null || return 1
    [[ -e /sys/class/net/${STEWART_VCAN:-vcan0} ]] && return 0
    "${SUDO[@]}" modprobe vcan 2>/dev/null && return 0
    if "${SUDO[@]}" ip link add dev stewartprobe0 type vcan 2>/dev/null; then
        "${SUDO[@]}" ip link del dev stewartprobe0 2>/dev/null || true
        return 0
    fi
    return 1
}

find_kernel() {
    if [[ -n "${STEWART_VCAN_KERNEL:-}" ]]; then
        echo "$STEWART_VCAN_KERNEL"
        return 0
    fi
    local img ver best=""
    for img in $(ls -1 /boot/vmlinuz-* 2>/dev/null | sort -V); do
        ver="${img#/boot/vmlinuz-}"
        if compgen -G "/lib/modules/$ver/kernel/drivers/net/can/vcan.ko*" >/dev/null; then
            best="$img"
        fi
    done
    [[ -n "$best" ]] && echo "$best"
}

run_native() {
    log "this kernel ($(uname -r)) has vcan: running natively"
    "${SUDO[@]}" bash "$ROOT/tools/vcan/setup-ifaces.sh" \
        || verdict_fail "could not set up vcan interfaces (needs root or passwordless sudo)"
    (
        cd "$ROOT" || exit 1
        STEWART_SOCKETCAN_TIER=1 "$VENV/bin/python" -m pytest tests/socketcan \
            --junitxml="$OUT/junit.xml" "$@"
    )
    echo $? > "$OUT/pytest.rc"
}

VM_PID=""
stop_vm() {  # end the vng/qemu process group this script started, if it is still running
    if [[ -n "$VM_PID" ]] && kill -0 "$VM_PID" 2>/dev/null; then
        log "stopping the VM (process group $VM_PID)"
        kill -TERM -- "-$VM_PID" 2>/dev/null
        sleep 2
        kill -KILL -- "-$VM_PID" 2>/dev/null
        wait "$VM_PID" 2>/dev/null
    fi
    VM_PID=""
}

run_vm() {
    local kernel vng="$VENV/bin/vng"
    kernel="$(find_kernel)" \
        || verdict_fail "no /boot/vmlinuz-* with vcan.ko under /lib/modules; run tools/vcan/install.sh"
    [[ -r "$kernel" ]] || verdict_fail "kernel image $kernel not readable"
    [[ -x "$vng" ]] || verdict_fail "virtme-ng not installed in $VENV; run tools/vcan/install.sh"
    command -v qemu-system-x86_64 >/dev/null \
        || verdict_fail "qemu-system-x86_64 not found; run tools/vcan/install.sh"
    log "this kernel ($(uname -r)) has no vcan: booting $kernel in a QEMU microVM (TCG, no KVM)"
    log "caps: boot ${BOOT_TIMEOUT}s, whole run ${TOTAL_TIMEOUT}s; log: $OUT/vm.log"

    # vng needs its helpers (virtme-run, ...) on PATH. Its stdout must be a pipe (seen: output
    # lost when redirected straight into a file), hence `| tee`. KVM hangs on these machines
    # (re-checked for issue #11: the guest stops right after the kernel's real-mode setup,
    # "Probing EDD ... ok"; tools/vcan/README.md), so the VM runs under TCG.
    local start=$SECONDS
    export PATH="$VENV/bin:$PATH"
    # If this script is interrupted, take the VM (its own process group) down with it.
    trap 'stop_vm; exit 130' INT TERM
    trap 'stop_vm' EXIT
    setsid bash -c '
        out=$1; shift
        "$@" </dev/null 2>&1 | tee "$out/vm.log"
        echo "${PIPESTATUS[0]}" > "$out/vng.rc"
    ' _ "$OUT" "$vng" --disable-kvm --run "$kernel" --user root \
        --memory "$MEMORY" --cpus 2 --rwdir "$OUT" \
        --exec "bash '$ROOT/tools/vcan/guest.sh' '$OUT'" &
    VM_PID=$!

    local why=""
    while kill -0 "$VM_PID" 2>/dev/null; do
        if [[ ! -e "$OUT/booted" ]] && (( SECONDS - start > BOOT_TIMEOUT )); then
            why="the VM did not boot within ${BOOT_TIMEOUT}s (see $OUT/vm.log)"
            break
        fi
        if (( SECONDS - start > TOTAL_TIMEOUT )); then
            why="the VM run exceeded ${TOTAL_TIMEOUT}s and was killed (see $OUT/vm.log)"
            break
        fi
        sleep 1
    done
    if [[ -n "$why" ]]; then
        stop_vm
        verdict_fail "$why" 3
    fi
    wait "$VM_PID"
    VM_PID=""
    local vng_rc
    vng_rc="$(cat "$OUT/vng.rc" 2>/dev/null || echo '?')"
    log "VM finished after $((SECONDS - start))s (vng exit status $vng_rc)"
    if [[ ! -e "$OUT/booted" ]]; then
        verdict_fail "the VM did not boot (vng exit status $vng_rc; see $OUT/vm.log)" 3
    fi
    if [[ ! -e "$OUT/pytest.rc" ]]; then
        verdict_fail "the VM booted but pytest never finished (vng exit status $vng_rc; see $OUT/vm.log)" 3
    fi
}

case "$MODE" in
    native) run_native "$@" ;;
    vm) run_vm ;;
    auto) if native_vcan_available; then run_native "$@"; else run_vm; fi ;;
    *) verdict_fail "STEWART_VCAN_MODE must be auto, native or vm (got '$MODE')" ;;
esac

pytest_rc="$(cat "$OUT/pytest.rc" 2>/dev/null || echo 1)"
[[ -s "$OUT/junit.xml" ]] || verdict_fail "pytest wrote no junit report (pytest exit status $pytest_rc)"

"$VENV/bin/python" - "$OUT/junit.xml" "$pytest_rc" <<'PY'
import sys
import xml.etree.ElementTree as ET

path, rc = sys.argv[1], int(sys.argv[2])
passed = failed = skipped = 0
for case in ET.parse(path).getroot().iter("testcase"):
    kinds = {child.tag for child in case}
    if kinds & {"failure", "error"}:
        failed += 1
    elif "skipped" in kinds:
        skipped += 1
    else:
        passed += 1
total = passed + failed + skipped
problems = []
if rc != 0:
    problems.append(f"pytest exit status {rc}")
if total == 0:
    problems.append("no test ran")
if skipped:
    problems.append(f"{skipped} skipped (tests in this tier must run, not skip)")
if problems:
    print("[socketcan-tier] ERROR: " + "; ".join(problems), file=sys.stderr)
print(f"SocketCAN tier: {total} tests ran on SocketCAN "
      f"({passed} passed, {failed} failed, {skipped} skipped)")
sys.exit(1 if problems else 0)
PY
