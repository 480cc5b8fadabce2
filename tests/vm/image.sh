#!/bin/sh
# Builds the VM suite's images from Debian's packages, once per recipe:
#   vmlinuz      Debian's kernel (linux-image-amd64, fetched with
#                `apt-get download` and unpacked, never installed here)
#   initrd       busybox-static and the few modules needed to mount the root
#                (virtio disk, ext4, 9p), with tests/vm/initramfs-init as /init
#   rootfs.ext4  Debian bookworm from mmdebstrap: systemd, udev, v4l-utils,
#                with the kernel's modules (vivid among them)
# into $WIPERD_VM_CACHE/<hash>/ (default /var/cache/wiperd-vm), where <hash>
# covers this script, the initramfs init and the kernel's version: an
# unchanged recipe is reused, a new kernel or recipe builds afresh. Prints
# the directory. Needs root and the packages of `deploy/build-deps.sh --vm`.
set -eu

here=$(cd "$(dirname "$0")" && pwd)
cache_root=${WIPERD_VM_CACHE:-/var/cache/wiperd-vm}
say() { echo "vm-image: $*" >&2; }
die() { echo "vm-image: error: $*" >&2; exit 1; }

# The guest's packages. systemd-analyze comes with systemd; kmod gives
# modprobe, v4l-utils v4l2-ctl (vivid's controls), procps pgrep/kill.
guest_packages="systemd,systemd-sysv,udev,kmod,procps,v4l-utils,util-linux,e2fsprogs,passwd"

# linux-image-amd64 is a metapackage: the kernel is the package it depends on.
kernel_pkg=$(apt-cache depends linux-image-amd64 2>/dev/null | sed -n 's/^ *Depends: \(linux-image-[0-9].*\)$/\1/p' | head -n 1)
[ -n "$kernel_pkg" ] || {
    apt-get update -qq >&2
    kernel_pkg=$(apt-cache depends linux-image-amd64 | sed -n 's/^ *Depends: \(linux-image-[0-9].*\)$/\1/p' | head -n 1)
}
[ -n "$kernel_pkg" ] || die "apt knows no linux-image-amd64; check the apt sources"
kernel_version=$(apt-cache policy "$kernel_pkg" | sed -n 's/^ *Candidate: //p')

key=$( (cat "$0" "$here/initramfs-init"; echo "$kernel_pkg $kernel_version $guest_packages") | sha256sum | cut -c1-16)
out="$cache_root/$key"
if [ -f "$out/complete" ]; then
    say "cached: $out"
    echo "$out"
    exit 0
fi

say "building into $out ($kernel_pkg $kernel_version)"
mkdir -p "$cache_root"
work=$(mktemp -d "$cache_root/build.XXXXXX")
trap 'rm -rf "$work"' EXIT INT TERM

# --- kernel and modules
(cd "$work" && apt-get download -q "$kernel_pkg" busybox-static >&2 2>/dev/null) \
    || (cd "$work" && apt-get update -qq >&2 && apt-get download -q "$kernel_pkg" busybox-static >&2) \
    || die "apt-get download $kernel_pkg busybox-static failed"
dpkg-deb -x "$work"/linux-image-*.deb "$work/kernel"
dpkg-deb -x "$work"/busybox-static_*.deb "$work/busybox"
kver=$(ls "$work/kernel/lib/modules")
moddir="$work/kernel/lib/modules/$kver"
depmod -b "$work/kernel" "$kver"

# --- initramfs: busybox and the modules to reach the root, in load order
init="$work/initramfs"
mkdir -p "$init/bin" "$init/proc" "$init/sys" "$init/dev" "$init/newroot" "$init/lib/modules"
cp "$work/busybox/bin/busybox" "$init/bin/busybox"
cp "$here/initramfs-init" "$init/init"
chmod 0755 "$init/init"
# modules.dep lists "path: dep dep ..."; a module's dependencies load first.
resolve() { # module name -> its .ko and its dependencies', dependencies first
    path=$(sed -n "s#^\(.*/$1\.ko\):.*#\1#p" "$moddir/modules.dep" | head -n 1)
    [ -n "$path" ] || die "module $1 is not in $kernel_pkg"
    for dep in $(sed -n "s#^$path: *##p" "$moddir/modules.dep"); do
        resolve "$(basename "$dep" .ko)"
    done
    echo "$path"
}
for m in virtio_pci virtio_blk crc32c_generic ext4 9pnet_virtio 9p; do
    resolve "$m"
done | awk '!seen[$0]++' >"$work/load-order"
while read -r path; do
    cp "$moddir/$path" "$init/lib/modules/"
    basename "$path" >>"$init/lib/modules/load-order"
done <"$work/load-order"
(cd "$init" && find . | cpio -o -H newc --quiet) | gzip -1 >"$work/initrd"

# --- root file system
say "mmdebstrap bookworm ($guest_packages)"
mmdebstrap --variant=minbase --include="$guest_packages" \
    --customize-hook='echo wiperd-vm >"$1/etc/hostname"' \
    --customize-hook='mkdir -p "$1/mnt/host"' \
    --customize-hook='passwd -R "$1" -d root >/dev/null' \
    --customize-hook='printf "/dev/vda / ext4 rw 0 1\n" >"$1/etc/fstab"' \
    --customize-hook='rm -f "$1"/etc/systemd/system/timers.target.wants/*' \
    bookworm "$work/root" >&2
mkdir -p "$work/root/lib/modules"
cp -a "$moddir" "$work/root/lib/modules/"
# Room for frames: retention keeps 256 MiB free by default, so the volume
# has well over that (the file is sparse; QEMU runs it with snapshot=on).
mke2fs -q -t ext4 -L wiperd-vm -d "$work/root" "$work/rootfs.ext4" 3G

cp "$work/kernel/boot/vmlinuz-$kver" "$work/vmlinuz"
mkdir -p "$out"
mv "$work/vmlinuz" "$work/initrd" "$work/rootfs.ext4" "$out/"
echo "$kernel_pkg $kernel_version" >"$out/complete"
say "built $out"
echo "$out"
