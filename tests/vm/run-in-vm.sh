#!/usr/bin/env bash
# Run a shell command inside a qemu VM that has a real SocketCAN vcan0, and return its exit code.
#
#   tests/vm/run-in-vm.sh 'candump -L vcan0 > out/cap.log & pid=$!; ...; kill $pid'
#
# The guest sees this host's whole filesystem read-only (so .venv, python and can-utils are used
# as they are), with the current directory (and VM_RW dirs) read-write at the same paths; the
# command runs there, as root, under bash. Exit code: the command's, or 125 when the VM itself
# failed or could not be set up (no qemu, no kernel, unshareable path, no boot, vcan0 missing,
# timed out) and so there is no result.
#
# Environment:
#   VM_TIMEOUT=900     seconds before the VM is killed (-> 125)
#   VM_ACCEL=auto      kvm | tcg | auto (kvm only with /dev/kvm read-write AND vmx/svm in cpuinfo)
#   VM_MEM=1536        guest memory, MiB
#   VM_SMP=1           virtual CPUs (see the qemu line for why 1)
#   VM_RW=DIR,...      extra host directories shared read-write
#   VM_PASSENV="A B"   host environment variables copied into the guest (nothing else is)
#   VM_CACHE, VM_KERNEL_PKG: see prepare-kernel.sh
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
VM_FAILED=125
say() { echo "run-in-vm: $*" >&2; }

[ $# -ge 1 ] || { say "usage: $0 'shell command'"; exit 2; }
command -v qemu-system-x86_64 >/dev/null || {
    say "qemu-system-x86_64 not found (apt-get install --no-install-recommends qemu-system-x86)"
    exit $VM_FAILED
}
cache=$("$here/prepare-kernel.sh") || { say "could not prepare the kernel"; exit $VM_FAILED; }

timeout_s=${VM_TIMEOUT:-900}
mem=${VM_MEM:-1536}
smp=${VM_SMP:-1}

# Pitfall 1: /dev/kvm here is PVM-backed (kvm_pvm, no vmx/svm), opens fine and hangs every stock
# kernel. Use KVM only when the CPU really has hardware virtualisation.
accel=${VM_ACCEL:-auto}
if [ "$accel" = auto ]; then
    accel=tcg
    if [ -r /dev/kvm ] && [ -w /dev/kvm ] && grep -qwE 'vmx|svm' /proc/cpuinfo; then
        accel=kvm
    fi
fi
case "$accel" in
kvm) accel_args=(-accel kvm -cpu host) ;;
# -cpu max, not qemu64: numpy 2.x wheels need x86-64-v2, which qemu64 lacks.
tcg) accel_args=(-accel tcg -cpu max) ;;
*) say "VM_ACCEL must be kvm, tcg or auto, not '$accel'"; exit $VM_FAILED ;;
esac

# Per-run control directory, shared read-write: the command in, the exit code out.
ctl=$(mktemp -d "${TMPDIR:-/tmp}/vcanvm.XXXXXX")
cleanup() {
    # qemu writes its pid here and removes the file when it exits: kill it if it still runs.
    if [ -s "$ctl/qemu.pid" ]; then kill "$(cat "$ctl/qemu.pid")" 2>/dev/null || true; fi
    wait 2>/dev/null
    rm -rf "$ctl"
}
trap cleanup EXIT
trap 'say "interrupted"; exit $VM_FAILED' INT TERM

printf '%s\n' "$1" >"$ctl/cmd.sh"
pwd >"$ctl/cwd"
: >"$ctl/env.sh"
for name in ${VM_PASSENV:-}; do
    [ -n "${!name+set}" ] && printf 'export %s=%q\n' "$name" "${!name}" >>"$ctl/env.sh"
done

# Read-write shares, each mounted at its host path by the initramfs. The kernel command line is
# split on spaces and our list on commas, so paths with either cannot be shared.
rw_dirs=("$PWD")
IFS=, read -r -a extra <<<"${VM_RW:-}"
for d in "${extra[@]}"; do [ -n "$d" ] && rw_dirs+=("$(cd "$d" && pwd)"); done
rw_dirs+=("$ctl")
virtfs=(-virtfs "local,path=/,mount_tag=hostroot,security_model=none,readonly=on,multidevs=remap")
i=0
for d in "${rw_dirs[@]}"; do
    case "$d" in *[,\ ]*) say "cannot share a path with a comma or space: '$d'"; exit $VM_FAILED ;; esac
    virtfs+=(-virtfs "local,path=$d,mount_tag=rw$i,security_model=none,multidevs=remap")
    i=$((i + 1))
done
rw_list=$(IFS=,; echo "${rw_dirs[*]}")

# The uncompressed vmlinux boots through PVH and skips the bzImage's xz decompression, which
# under TCG takes ~7 s. -smp 1: on a 2-core host a second vCPU thread competes with the first
# (reference: 23 s vs 43 s for the same single-process job). tsc=reliable and no_timer_check
# spare the emulated clock the kernel's sanity checks; quiet/loglevel=3 keep the log to ours.
append="console=ttyS0 quiet loglevel=3 panic=-1 tsc=reliable no_timer_check mitigations=off"
append+=" i8042.noaux i8042.nokbd"
append+=" vcanvm.rw=$rw_list vcanvm.ctl=$ctl vcanvm.init=$here/guest-init.sh"

start_us=${EPOCHREALTIME/./}
# Guest console output comes on the serial port with \r\n line ends (pitfall 9): strip the \r.
# In the background, so that the INT/TERM trap runs (and kills qemu by its pidfile) at once;
# waiting for tr, the pipeline's end, means all output is out before we report.
{
    qrc=0 # (set -e holds in this group too: catch the status rather than die on it)
    timeout --kill-after=10 "$timeout_s" qemu-system-x86_64 "${accel_args[@]}" \
        -smp "$smp" -m "$mem" -nodefaults -no-user-config -display none -serial stdio \
        -no-reboot -pidfile "$ctl/qemu.pid" \
        -kernel "$cache/vmlinux" -initrd "$cache/initrd.cpio" -append "$append" \
        "${virtfs[@]}" </dev/null || qrc=$?
    echo "$qrc" >"$ctl/qemu.rc"
} | tr -d '\r' &
wait $! || true
qemu_rc=$(cat "$ctl/qemu.rc" 2>/dev/null || echo '?')
elapsed_ms=$(((${EPOCHREALTIME/./} - start_us) / 1000))
elapsed=$((elapsed_ms / 1000)).$(printf %03d $((elapsed_ms % 1000)))

if [ -s "$ctl/rc" ]; then
    rc=$(cat "$ctl/rc")
    if [ "$rc" = $VM_FAILED ]; then
        say "the guest reported a VM problem, see above (exit 125, ${elapsed} s)"
    else
        say "command exited $rc (VM wall time ${elapsed} s, accel $accel)"
    fi
    exit "$rc"
fi
if [ "$qemu_rc" = 124 ] || [ "$qemu_rc" = 137 ]; then
    say "VM timed out after ${timeout_s} s (VM_TIMEOUT), no result"
else
    say "VM ended without a result (qemu exit $qemu_rc, ${elapsed} s, accel $accel)"
fi
exit $VM_FAILED
