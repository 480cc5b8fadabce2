#!/bin/sh
# Installs the system packages wiperd's build needs, when they are missing.
# `v4l` generates its bindings with bindgen, which needs libclang. Runs as root
# or through sudo; does nothing when everything is there already.
set -eu

missing=""
for pkg in libclang-dev pkg-config; do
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
