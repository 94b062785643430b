#!/usr/bin/env bash
# Prepare the guest kernel and busybox initramfs for the vcan VM lane; print the cache directory.
#
#   tests/vm/prepare-kernel.sh            -> prints e.g. ~/.cache/diagd-vcanvm/linux-image-6.1.0-58-amd64
#
# Needs: apt-get (lists updated), dpkg-deb, python3, busybox-static. No root, no installed kernel.
# Environment: VM_CACHE (default ~/.cache/diagd-vcanvm), VM_KERNEL_PKG (default: what
# linux-image-amd64 depends on, i.e. Debian's current kernel).
#
# Why a Debian kernel that is downloaded, not installed: `apt-get install linux-image-amd64` drags
# in initramfs-tools, udev and systemd and costs ~500 MB and ~80 s (reference). We only need the
# kernel image and ~16 modules, extracted from the .deb with dpkg-deb.
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
# (~ rather than $HOME: it still works where HOME is unset, as it may be under CI.)
cache_root=${VM_CACHE:-${XDG_CACHE_HOME:-$(echo ~)/.cache}/diagd-vcanvm}
log() { echo "prepare-kernel: $*" >&2; }

# Modules the guest needs; kernel_tools.py adds their dependencies in load order. Debian builds
# virtio, 9p and CAN all as modules, which is why an initramfs is needed at all.
MODULES=(virtio_pci 9pnet_virtio 9p can-raw can-bcm can-isotp vcan)

pkg=${VM_KERNEL_PKG:-}
if [ -z "$pkg" ]; then
    pkg=$(apt-cache depends linux-image-amd64 2>/dev/null |
        sed -n 's/^ *Depends: \(linux-image-[0-9].*\)$/\1/p' | head -n1) || true
fi
if [ -z "$pkg" ]; then
    # Offline or no apt lists: use a kernel we prepared before, if any.
    pkg=$(find "$cache_root" -mindepth 2 -maxdepth 2 -name vmlinux -printf '%h\n' 2>/dev/null |
        xargs -r -n1 basename | sort -V | tail -n1)
    [ -n "$pkg" ] || {
        log "cannot tell which kernel to fetch: run 'apt-get update' first (or set VM_KERNEL_PKG)"
        exit 1
    }
    log "apt knows no linux-image-amd64; using cached $pkg"
fi

# The cache is keyed on the kernel package name (its ABI): a new Debian kernel gets a new directory.
dir=$cache_root/$pkg
mkdir -p "$dir"

if [ ! -s "$dir/vmlinux" ] || [ ! -d "$dir/modules" ]; then
    log "fetching $pkg (about 70 MB) into $dir"
    work=$(mktemp -d "$dir/.work.XXXXXX")
    trap 'rm -rf "$work"' EXIT
    # apt-get download writes to the current directory; as root it warns that _apt cannot write
    # there (download is then unsandboxed), which is harmless.
    (cd "$work" && apt-get download -q "$pkg" >&2 2> >(grep -v unsandboxed >&2))
    deb=$(ls "$work"/*.deb)
    mkdir "$work/x"
    # Only the kernel and the module subtrees MODULES and their dependencies live in (a few MB of
    # the package's 400); the .deb itself is dropped afterwards.
    members=('./boot/vmlinuz-*')
    for sub in drivers/virtio net/9p fs/9p fs/netfs fs/fscache net/can drivers/net/can; do
        members+=("./lib/modules/*/kernel/$sub/*")
    done
    dpkg-deb --fsys-tarfile "$deb" | tar -x -C "$work/x" --wildcards "${members[@]}"
    python3 "$here/kernel_tools.py" extract-vmlinux "$work"/x/boot/vmlinuz-* "$work/vmlinux"
    rm -rf "$dir/modules"
    mv "$work"/x/lib/modules/* "$dir/modules"
    mv "$work/vmlinux" "$dir/vmlinux"         # last: its presence marks the cache complete
    rm -rf "$work"
    trap - EXIT
fi

# The initramfs is cheap (~1 s) and rebuilt whenever its inputs change, so editing initramfs-init.sh
# or MODULES takes effect without clearing the cache.
stamp=$(cat "$here/initramfs-init.sh" "$here/kernel_tools.py" <(echo "${MODULES[*]}") /bin/busybox |
    sha256sum | cut -c1-16)
if [ ! -s "$dir/initrd.cpio" ] || [ "$(cat "$dir/initrd.stamp" 2>/dev/null)" != "$stamp" ]; then
    log "building initramfs ($stamp)"
    [ -x /bin/busybox ] && /bin/busybox --list | grep -qx switch_root || {
        log "/bin/busybox (a static busybox) is missing: apt-get install busybox-static"
        exit 1
    }
    stage=$(mktemp -d)
    trap 'rm -rf "$stage"' EXIT
    mkdir -p "$stage"/{bin,dev,proc,sys,newroot,lib/modules}
    cp /bin/busybox "$stage/bin/busybox"
    cp "$here/initramfs-init.sh" "$stage/init"
    chmod 755 "$stage/init"
    python3 "$here/kernel_tools.py" module-order "$dir/modules" "${MODULES[@]}" |
        while read -r rel; do
            cp "$dir/modules/$rel" "$stage/lib/modules/"
            basename "$rel" >>"$stage/lib/modules/order"
        done
    # Uncompressed cpio: the kernel maps it as is, no decompression under emulation.
    (cd "$stage" && find . | /bin/busybox cpio -o -H newc 2>/dev/null) >"$dir/initrd.cpio.tmp"
    mv "$dir/initrd.cpio.tmp" "$dir/initrd.cpio"
    echo "$stamp" >"$dir/initrd.stamp"
    rm -rf "$stage"
    trap - EXIT
fi

echo "$dir"
