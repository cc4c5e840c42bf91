#!/usr/bin/env bash
# Runs INSIDE the virtme-ng microVM started by tools/vcan/run-tier.sh (not meant for humans).
# The guest sees the host's filesystem read-only at the same paths, plus OUT (the --rwdir).
#   guest.sh OUT      pytest arguments are read NUL-separated from OUT/pytest-args
set -uo pipefail

OUT="$1"
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
VENV="$(cat "$OUT/venv-path" 2>/dev/null || echo "$ROOT/.venv")"

echo "guest: $(uname -r) booted after $(cut -d' ' -f1 /proc/uptime)s" | tee "$OUT/booted"

if ! bash "$ROOT/tools/vcan/setup-ifaces.sh"; then
    echo "guest: ERROR: could not set up the vcan interfaces" >&2
    echo 90 > "$OUT/pytest.rc"
    exit 90
fi

# The root filesystem is read-only here: point every cache at the writable OUT folder.
# $OUT/cache survives between runs, so numba's compiled kernels are reused next time.
export HOME="$OUT/cache/home"
export XDG_CACHE_HOME="$OUT/cache/home/.cache"
export NUMBA_CACHE_DIR="$OUT/cache/numba"
export MPLCONFIGDIR="$OUT/cache/home/.matplotlib"
export PYTHONDONTWRITEBYTECODE=1
# The plant's kernel runs as plain Python here: compiling it with numba under emulation takes
# over a minute per cold cache (CI starts cold); the results are bit-identical either way
# (checked on the host), so frames compared with the host's stay the same.
export NUMBA_DISABLE_JIT=1
export STEWART_SOCKETCAN_TIER=1
export STEWART_SOCKETCAN_IN_VM=1
mkdir -p "$HOME" "$XDG_CACHE_HOME" "$NUMBA_CACHE_DIR" "$MPLCONFIGDIR"

args=()
if [[ -s "$OUT/pytest-args" ]]; then
    mapfile -d '' -t args < "$OUT/pytest-args"
fi

cd "$ROOT"
echo "guest: running pytest tests/socketcan ${args[*]} (uptime $(cut -d' ' -f1 /proc/uptime)s)"
"$VENV/bin/python" -m pytest tests/socketcan -p no:cacheprovider \
    --junitxml="$OUT/junit.xml" "${args[@]}"
rc=$?
echo "$rc" > "$OUT/pytest.rc"
echo "guest: pytest exit status $rc at uptime $(cut -d' ' -f1 /proc/uptime)s"
exit "$rc"
