#!/bin/sh
# Builds the VM suite's images from Debian's packages, once per recipe:
#   vmlinuz      Debian's kernel (linux-image-amd64, fetched with
#                `apt-get download` and unpacked, never installed here)
#   initrd       busybox-static and the few modules needed to mount the root
#                (virtio disk, ext4, 9p), with tests/vm/initramfs-init as /init
#   rootfs.ext4  Debian bookworm from mmdebstrap: systemd, udev, v4l-utils,
#                with the kernel's modules (vivid among them)
# under $WIPERD_VM_CACHE (default /var/cache/wiperd-vm): the kernel and
# initrd in boot-<hash> (this script, the init and the kernel's version),
# the root in rootfs-<hash> (its recipe below and the kernel's version), so
# that an unchanged recipe is reused and a new kernel builds afresh. Prints
# the boot directory, which links to its root. Needs root and the packages
# of `deploy/build-deps.sh --vm`.
set -eu

here=$(cd "$(dirname "$0")" && pwd)
cache_root=${WIPERD_VM_CACHE:-/var/cache/wiperd-vm}
say() { echo "vm-image: $*" >&2; }
die() { echo "vm-image: error: $*" >&2; exit 1; }

# The guest's root. systemd-analyze comes with systemd; kmod gives
# modprobe, v4l-utils v4l2-ctl (vivid's controls), procps pgrep and kill.
# Change rootfs_recipe with anything that changes the root's contents.
guest_packages="systemd,systemd-sysv,udev,kmod,procps,v4l-utils,util-linux,passwd"
rootfs_recipe="2 bookworm minbase $guest_packages 3G"

# linux-image-amd64 is a metapackage: the kernel is the package it depends on.
kernel_of() { apt-cache depends linux-image-amd64 2>/dev/null | sed -n 's/^ *Depends: \(linux-image-[0-9].*\)$/\1/p' | head -n 1; }
kernel_pkg=$(kernel_of)
[ -n "$kernel_pkg" ] || { apt-get update -qq >&2; kernel_pkg=$(kernel_of); }
[ -n "$kernel_pkg" ] || die "apt knows no linux-image-amd64; check the apt sources"
kernel_version=$(apt-cache policy "$kernel_pkg" | sed -n 's/^ *Candidate: //p')

hash() { sha256sum | cut -c1-16; }
boot_key=$( (cat "$0" "$here/initramfs-init"; echo "$kernel_pkg $kernel_version") | hash)
root_key=$(echo "$rootfs_recipe $kernel_pkg $kernel_version" | hash)
boot="$cache_root/boot-$boot_key"
root="$cache_root/rootfs-$root_key"
if [ -f "$boot/complete" ] && [ -f "$root/complete" ]; then
    say "cached: $boot, $root"
    echo "$boot"
    exit 0
fi

mkdir -p "$cache_root"
work=$(mktemp -d "$cache_root/build.XXXXXX")
trap 'rm -rf "$work"' EXIT INT TERM

# --- kernel and modules (both images need them)
say "fetching $kernel_pkg $kernel_version"
download() { (cd "$work" && apt-get download -q "$@" >&2 2>/dev/null); }
download "$kernel_pkg" busybox-static || { apt-get update -qq >&2; download "$kernel_pkg" busybox-static; } \
    || die "apt-get download $kernel_pkg busybox-static failed"
dpkg-deb -x "$work"/linux-image-*.deb "$work/kernel"
kver=$(ls "$work/kernel/lib/modules")
moddir="$work/kernel/lib/modules/$kver"
depmod -b "$work/kernel" "$kver"

if [ ! -f "$boot/complete" ]; then
    # --- initramfs: busybox and the modules that reach the root, in load order
    dpkg-deb -x "$work"/busybox-static_*.deb "$work/busybox"
    init="$work/initramfs"
    mkdir -p "$init/bin" "$init/proc" "$init/sys" "$init/dev" "$init/newroot" "$init/lib/modules"
    cp "$work/busybox/bin/busybox" "$init/bin/busybox"
    cp "$here/initramfs-init" "$init/init"
    chmod 0755 "$init/init"
    # modprobe lists each module's dependencies before it.
    for m in virtio_pci virtio_blk crc32c_generic ext4 9pnet_virtio 9p; do
        modprobe -d "$work/kernel" -S "$kver" --show-depends "$m"
    done | sed -n 's/^insmod \([^ ]*\).*/\1/p' | awk '!seen[$0]++' >"$work/load-order"
    while read -r path; do
        cp "$path" "$init/lib/modules/"
        basename "$path" >>"$init/lib/modules/load-order"
    done <"$work/load-order"
    mkdir -p "$work/boot"
    (cd "$init" && find . | cpio -o -H newc --quiet) | gzip -1 >"$work/boot/initrd"
    cp "$work/kernel/boot/vmlinuz-$kver" "$work/boot/vmlinuz"
    rm -rf "$boot"
    mv "$work/boot" "$boot"
    echo "$kernel_pkg $kernel_version" >"$boot/complete"
    say "built $boot"
fi

if [ ! -f "$root/complete" ]; then
    say "mmdebstrap bookworm ($guest_packages)"
    mmdebstrap --variant=minbase --include="$guest_packages" \
        --customize-hook='echo wiperd-vm >"$1/etc/hostname"' \
        --customize-hook='mkdir -p "$1/mnt/host"' \
        --customize-hook='passwd -R "$1" -d root >/dev/null' \
        --customize-hook='printf "/dev/vda / ext4 rw 0 1\n" >"$1/etc/fstab"' \
        --customize-hook='rm -f "$1"/etc/systemd/system/timers.target.wants/*' \
        bookworm "$work/root" >&2
    # The modules the guest loads itself: vivid and its dependencies (the
    # initramfs loaded the disk's and the share's).
    for m in vivid; do
        modprobe -d "$work/kernel" -S "$kver" --show-depends "$m"
    done | sed -n 's/^insmod \([^ ]*\).*/\1/p' | while read -r path; do
        mkdir -p "$work/root/$(dirname "${path#"$work/kernel/"}")"
        cp "$path" "$work/root/${path#"$work/kernel/"}"
    done
    cp "$moddir"/modules.builtin* "$moddir"/modules.order "$work/root/lib/modules/$kver/"
    depmod -b "$work/root" "$kver"
    # Room for frames: retention keeps 256 MiB free by default, so the
    # volume has well over that (the file is sparse; QEMU opens it with
    # snapshot=on, so runs never change it).
    mkdir -p "$work/rootfs"
    mke2fs -q -t ext4 -L wiperd-vm -d "$work/root" "$work/rootfs/rootfs.ext4" 3G
    rm -rf "$root"
    mv "$work/rootfs" "$root"
    echo "$rootfs_recipe $kernel_pkg $kernel_version" >"$root/complete"
    say "built $root"
fi
ln -sfn "$root/rootfs.ext4" "$boot/rootfs.ext4"
# Older recipes' images go: the cache holds one set.
for old in "$cache_root"/boot-* "$cache_root"/rootfs-*; do
    [ "$old" = "$boot" ] || [ "$old" = "$root" ] || rm -rf "$old"
done
echo "$boot"
