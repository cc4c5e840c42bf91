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
#   STEWART_VCAN_TIMEOUT       cap on the whole VM run, seconds (default 1200)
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
TOTAL_TIMEOUT="${STEWART_VCAN_TIMEOUT:-1200}"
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

# shellcheck source=tools/vcan/vm.sh
source "$ROOT/tools/vcan/vm.sh"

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

case "$MODE" in
    native) run_native "$@" ;;
    vm) run_vm "bash '$ROOT/tools/vcan/guest.sh' '$OUT'" pytest.rc ;;
    auto)
        if native_vcan_available; then
            run_native "$@"
        else
            run_vm "bash '$ROOT/tools/vcan/guest.sh' '$OUT'" pytest.rc
        fi
        ;;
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
