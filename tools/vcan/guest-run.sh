#!/usr/bin/env bash
# Runs INSIDE the microVM started by tools/vcan/run.sh (not meant for humans): sets up the vcan
# interfaces, then runs the command read NUL-separated from OUT/run-args in the caller's
# directory with the caller's venv first on PATH (both from OUT/run-env); its exit status goes
# to OUT/run.rc.
set -uo pipefail

OUT="$1"
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
{ read -r VENV; read -r WORKDIR; } < "$OUT/run-env"

echo "guest: $(uname -r) booted after $(cut -d' ' -f1 /proc/uptime)s" > "$OUT/booted"
if ! bash "$ROOT/tools/vcan/setup-ifaces.sh" > "$OUT/setup.log" 2>&1; then
    cat "$OUT/setup.log" >&2
    echo "guest: ERROR: could not set up the vcan interfaces" >&2
    echo 3 > "$OUT/run.rc"
    exit 3
fi

# read-only root: caches in the writable OUT (kept between runs), as tools/vcan/guest.sh does
export HOME="$OUT/cache/home"
export XDG_CACHE_HOME="$OUT/cache/home/.cache"
export NUMBA_CACHE_DIR="$OUT/cache/numba"
export MPLCONFIGDIR="$OUT/cache/home/.matplotlib"
export PYTHONDONTWRITEBYTECODE=1
export NUMBA_DISABLE_JIT="${NUMBA_DISABLE_JIT:-1}"  # compiling under emulation: over a minute
export PATH="$VENV/bin:$PATH"
mkdir -p "$HOME" "$XDG_CACHE_HOME" "$NUMBA_CACHE_DIR" "$MPLCONFIGDIR"

mapfile -d '' -t cmd < "$OUT/run-args"
cd "$WORKDIR" || { echo 2 > "$OUT/run.rc"; exit 2; }
"${cmd[@]}"
rc=$?
echo "$rc" > "$OUT/run.rc"
exit "$rc"
