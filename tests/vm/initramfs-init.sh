#!/bin/busybox sh
# PID 1 inside the initramfs (copied there as /init by prepare-kernel.sh): load the modules,
# mount this host's root filesystem over 9p and switch into it, where guest-init.sh takes over.
#
# Kernel command line (set by run-in-vm.sh):
#   vcanvm.rw=DIR1,DIR2,...   host directories shared read-write (9p tags rw0, rw1, ...),
#                             mounted at the same paths they have on the host
#   vcanvm.init=PATH          the script to run after switch_root (guest-init.sh)
#   vcanvm.ctl=DIR            the per-run control directory (one of the rw shares)
# Any failure here powers the VM off without writing a result, so the host reports 125.

/bin/busybox mkdir -p /bin /sbin /usr/bin /usr/sbin
/bin/busybox --install -s
export PATH=/bin:/sbin:/usr/bin:/usr/sbin

die() {
    echo "vcanvm initramfs: $*" >&2
    poweroff -f
}

mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev

# busybox insmod resolves no dependencies: lib/modules/order lists them dependencies first
# (reference pitfall 2; prepare-kernel.sh computes the order from each module's .modinfo).
for ko in $(cat /lib/modules/order); do
    insmod "/lib/modules/$ko" || die "insmod $ko failed"
done

# Read our parameters now: /proc moves into the new root below, and an init that reads
# /proc/cmdline afterwards finds nothing and hangs the run in a shell (reference pitfall 3).
RW=
INIT=
CTL=
for arg in $(cat /proc/cmdline); do
    case "$arg" in
    vcanvm.rw=*) RW=${arg#vcanvm.rw=} ;;
    vcanvm.init=*) INIT=${arg#vcanvm.init=} ;;
    vcanvm.ctl=*) CTL=${arg#vcanvm.ctl=} ;;
    esac
done
[ -n "$INIT" ] && [ -n "$CTL" ] || die "vcanvm.init= or vcanvm.ctl= missing from the kernel command line"

# The host's / read-only: the guest uses the host's python, venv and can-utils as they are.
# msize 256 KiB and cache=loose make the many small reads of Python imports fast enough.
mount -t 9p -o ro,trans=virtio,version=9p2000.L,msize=262144,cache=loose hostroot /newroot ||
    die "cannot mount the host root over 9p"

# Writable scratch space on tmpfs, mounted before the rw shares so that a share under /tmp
# (the control directory usually is) is not hidden by it.
mount -t tmpfs -o mode=0755 tmpfs /newroot/run
mount -t tmpfs -o mode=1777 tmpfs /newroot/tmp

# Read-write shares. cache=mmap caches nothing but shared writable mappings, so what the guest
# writes is on the host at once, and mmap works: SQLite's WAL (the DTC store) maps its -shm file
# and fails with "disk I/O error" on 9p's default cache=none.
i=0
IFS=,
for dir in $RW; do
    mkdir -p "/newroot$dir" 2>/dev/null # creates mount points on tmpfs; on the ro root they exist
    mount -t 9p -o trans=virtio,version=9p2000.L,msize=262144,cache=mmap "rw$i" "/newroot$dir" ||
        die "cannot mount read-write share rw$i at $dir"
    i=$((i + 1))
done
unset IFS

mount --move /dev /newroot/dev
mount --move /sys /newroot/sys
mount --move /proc /newroot/proc
exec switch_root /newroot /bin/bash "$INIT" "$CTL"
