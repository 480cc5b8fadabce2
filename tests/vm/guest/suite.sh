#!/bin/bash
# The VM suite's guest side, run by systemd (vmtest.service) in the VM.
set -u
here=$(dirname "$0")
. "$here/lib.sh"

note "suite starting"
timeout 120 systemctl is-system-running --wait >/dev/null 2>&1 || true
install -m 0755 "$HOST/wiperd" "$WIPERD"
TESTS=()
for group in v4l2 serial systemd; do
    [ -f "$here/$group.sh" ] && . "$here/$group.sh"
done
for name in "${TESTS[@]}"; do
    run_test "$name"
done
touch "$RESULTS/done"
sync
note "suite done"
systemctl poweroff --force --force
