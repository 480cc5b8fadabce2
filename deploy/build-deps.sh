#!/bin/sh
# Installs the system packages wiperd's build needs, when they are missing.
# `v4l` generates its bindings with bindgen, which needs libclang. The tests
# run the `visca-over-ip` Python client (from PyPI, in a virtual environment
# under target/) against the simulated camera: python3 and python3-venv. Runs
# as root or through sudo; does nothing when everything is there already.
#
#   deploy/build-deps.sh        the build and `cargo test`
#   deploy/build-deps.sh --vm   also what the VM suite (tests/vm/run) needs:
#                               QEMU, mmdebstrap (the guest's root file
#                               system), cpio, e2fsprogs and kmod (its images)
#   deploy/build-deps.sh --deploy
#                               also what deploy/ci-check.sh needs: systemd
#                               (systemd-analyze) and procps (/bin/kill)
set -eu

# chromium: the web view's test drives it headless (tests/integration/web.rs);
# fonts-dejavu-core gives its screenshot legible text. mosquitto: the events
# tests' broker. python3-venv: the published VISCA-over-IP client's test.
packages="libclang-dev pkg-config mosquitto mosquitto-clients chromium fonts-dejavu-core python3 python3-venv"
case "${1:-}" in
    "") ;;
    --vm) packages="$packages qemu-system-x86 mmdebstrap cpio e2fsprogs kmod" ;;
    --deploy) packages="$packages systemd procps" ;;
    *) echo "build-deps: unknown option '$1' (try --vm or --deploy)" >&2; exit 2 ;;
esac

missing=""
for pkg in $packages; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" \
        || missing="$missing $pkg"
done
[ -z "$missing" ] && exit 0

if [ "$(id -u)" -eq 0 ]; then
    as_root=""
elif command -v sudo >/dev/null 2>&1; then
    as_root="sudo"
else
    echo "build-deps: need root (or sudo) to install:$missing" >&2
    exit 1
fi

echo "build-deps: installing$missing" >&2
$as_root env DEBIAN_FRONTEND=noninteractive apt-get update -qq
# shellcheck disable=SC2086 # word splitting of the package list is intended
$as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $missing
