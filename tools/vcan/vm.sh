# Sourced by tools/vcan/run-tier.sh and tools/vcan/run.sh: is there vcan here, which kernel to
# boot, and booting it in a QEMU microVM (virtme-ng, TCG) that runs a guest script.
#
# The caller sets ROOT, VENV, OUT (the VM's writable folder, a --rwdir), BOOT_TIMEOUT,
# TOTAL_TIMEOUT, MEMORY and SUDO, and defines log MESSAGE and verdict_fail MESSAGE [STATUS].
# The guest script must write $OUT/booted when it starts and RESULT_FILE when it is done.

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

run_vm() {  # run_vm GUEST_EXEC RESULT_FILE: boot, run GUEST_EXEC in the guest, wait for it
    local guest_exec="$1" result="$2"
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
        --exec "$guest_exec" &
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
    if [[ ! -e "$OUT/$result" ]]; then
        verdict_fail "the VM booted but the guest never finished (no $result; vng exit status $vng_rc; see $OUT/vm.log)" 3
    fi
}
