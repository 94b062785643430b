#!/usr/bin/env bash
# CI's SocketCAN lane: the socketcan-marked tests on a real vcan0 inside a qemu VM.
# .ci/run calls this after the ordinary tests.
#
#   tests/vm/ci-lane.sh [pytest args...]
#
# Exit code: pytest's (0 passed, 1 tests failed, 5 none collected, ...), or 125 when the lane
# could not run at all (packages, kernel download, VM boot or timeout): then no test result
# exists, and a banner says so loudly, so that it is never mistaken for a pass or a test failure.
# Artifacts: out/vcan/junit.xml (machine-readable results; the console log has \r and colours
# stripped but is still a console log).
set -uo pipefail
cd "$(dirname "$0")/../.."
out=${VCAN_OUT:-out/vcan}
mkdir -p "$out"
export VM_TIMEOUT=${VM_TIMEOUT:-1200} # normally ~5 min under emulation; a hung VM costs 20 min

banner() { # $1: headline, rest: detail lines
    local line='=========================================================================='
    printf '\n%s\n!!! %s\n' "$line" "$1" >&2
    shift
    for l in "$@"; do printf '!!! %s\n' "$l" >&2; done
    printf '%s\n\n' "$line" >&2
}
no_vm() {
    banner "VCAN VM LANE DID NOT RUN (exit 125): $1" \
        "This is an infrastructure failure, NOT a test result: no socketcan test ran." \
        "The ordinary test lane's result stands on its own. To reproduce: tests/vm/ci-lane.sh" \
        "Details above; docs/socketcan.md lists the known pitfalls."
    exit 125
}

# 1. Packages: qemu (no KVM needed), can-utils (candump in the tests), a static busybox (the
# initramfs). --no-install-recommends keeps it at ~15 MB and pulls no systemd/udev. No kernel
# is installed: prepare-kernel.sh downloads Debian's and extracts what it needs.
as_root=()
[ "$(id -u)" = 0 ] || as_root=(sudo -n)
export DEBIAN_FRONTEND=noninteractive
t0=$SECONDS
"${as_root[@]}" apt-get update -q >"$out/apt.log" 2>&1 || { cat "$out/apt.log" >&2; no_vm "apt-get update failed"; }
"${as_root[@]}" apt-get install -y -q --no-install-recommends qemu-system-x86 can-utils busybox-static \
    >>"$out/apt.log" 2>&1 || { tail -n 30 "$out/apt.log" >&2; no_vm "apt-get install failed"; }
echo "vcan lane: packages ready in $((SECONDS - t0)) s" >&2

# 2. Kernel and initramfs (cached in ~/.cache/diagd-vcanvm, keyed on the kernel package).
t0=$SECONDS
tests/vm/prepare-kernel.sh >/dev/null || no_vm "could not prepare the guest kernel"
echo "vcan lane: kernel ready in $((SECONDS - t0)) s" >&2

# 3. The tests, inside the VM.
t0=$SECONDS
tests/vm/vcan-pytest.sh -rfEs --durations=10 --junitxml="$PWD/$out/junit.xml" "$@"
rc=$?
took=$((SECONDS - t0))
case $rc in
0) banner "VCAN VM LANE PASSED: socketcan tests on a real vcan0 (${took} s)" ;;
125) no_vm "the VM failed to start, lost vcan0 or timed out (VM_TIMEOUT=${VM_TIMEOUT} s)" ;;
5) banner "VCAN VM LANE FAILED: pytest collected no socketcan test (exit 5, ${took} s)" ;;
*) banner "VCAN VM LANE FAILED: socketcan tests failed (pytest exit $rc, ${took} s)" \
    "These are real test failures on a real vcan0; see above and $out/junit.xml." ;;
esac
exit $rc
