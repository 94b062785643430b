#!/bin/bash
# PID 1 of the VM after switch_root, running on the host's read-only root (see initramfs-init.sh).
# Brings vcan0 up, runs the command that run-in-vm.sh left in the control directory, writes its
# exit code back and powers off.
#
# Control directory (shared read-write with the host): cmd.sh (the command), cwd (where to run
# it), env.sh (variables passed with VM_PASSENV); we write rc (the exit code).
CTL=$1

finish() { # $1: exit code to hand back to the host
    echo "$1" >"$CTL/rc.tmp" && mv "$CTL/rc.tmp" "$CTL/rc"
    sync
    # busybox-static is on the host (the initramfs needs it), and systemd's poweroff would only
    # talk to a systemd that is not running here. sysrq is the fallback.
    /bin/busybox poweroff -f
    echo o >/proc/sysrq-trigger
    exit 1 # PID 1 exiting panics the kernel; panic=-1 and qemu's -no-reboot end the VM anyway
}

# The root filesystem is read-only: home, temp files and Python's bytecode must not go there
# (reference pitfall 4). PY_COLORS=0: no colour codes in the host's log (pitfall 9).
export HOME=/run/home TMPDIR=/tmp PYTHONDONTWRITEBYTECODE=1 PY_COLORS=0 TERM=dumb
export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
mkdir -p "$HOME" /run/shm
mkdir -p /dev/shm /dev/pts
mount -t tmpfs -o mode=1777 tmpfs /dev/shm # multiprocessing and some libraries want it
mount -t devpts devpts /dev/pts

ip link set lo up
# Emulation makes the guest stall for seconds whenever the host is busy. The default 208 KiB
# socket receive buffer holds only ~2 s of the ECU's 100 frames/s, so diagd lost frames in such
# a stall (seen here: paper scenario in real time, ~200 frames gone in one burst). 8 MiB holds
# over a minute; natively diagd is ~50x faster and never gets near it.
echo 8388608 >/proc/sys/net/core/rmem_default
echo 8388608 >/proc/sys/net/core/rmem_max
# The modules are already loaded by the initramfs; vcan0 is the point of the whole VM.
if ! { ip link add dev vcan0 type vcan && ip link set up vcan0; }; then
    echo "vcanvm: could not create vcan0" >&2
    finish 125 # a VM problem, not a test result
fi

cd "$(cat "$CTL/cwd")" || finish 125
# shellcheck disable=SC1091
. "$CTL/env.sh"
echo "vcanvm: vcan0 up after $(cut -d' ' -f1 /proc/uptime) s of guest uptime; running the command"
# Through a pipe, not the console: programs then see no tty and print plain lines (no progress
# redraws with \r, no colours) for the host's log.
bash "$CTL/cmd.sh" </dev/null 2>&1 | cat
finish "${PIPESTATUS[0]}"
