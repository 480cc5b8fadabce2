#!/bin/sh
# Deployment checks, run by .ci/run:
#  1. deploy/install.sh into a scratch root installs the expected files, and
#     a second run keeps the (edited) config;
#  2. `systemd-analyze verify` accepts both units, with no warnings;
#  3. `systemd-analyze security --offline=true` scores both at an overall
#     exposure of at most $MAX_EXPOSURE;
#  4. every hardening line is present in both units (some lines move the
#     score by less than 0.1, so the score alone would not notice one going),
#     and the lines that would cut wiperd off its devices are absent;
#  5. the cargo-deb assets in Cargo.toml exist;
#  6. the network pan unit drop-in (systemd/wiperd@.service.d/
#     network-ptz.conf.example) opens IP to one address only, and both units
#     with it applied pass 2. and 3. too.
#
# Environment:
#   WIPERD_BIN    binary to install; unset: `cargo build --locked --bin wiperd`
#                 and target/debug/wiperd
#   UNIT_DIR      where the units are, default systemd/ (to try variants)
#   MAX_EXPOSURE  default 1.5
set -eu

cd "$(dirname "$0")/.."
UNIT_DIR=${UNIT_DIR:-systemd}
MAX_EXPOSURE=${MAX_EXPOSURE:-1.5}
failures=0

fail() { echo "ci-check: FAIL: $*" >&2; failures=$((failures + 1)); }
ok() { echo "ci-check: ok: $*"; }

# systemd-analyze ships in Debian's `systemd` package (--offline needs 250+);
# the units' ExecReload= runs /bin/kill, from `procps`, and verify checks it.
# The project's one installer puts them in.
if ! command -v systemd-analyze >/dev/null 2>&1 || [ ! -x /bin/kill ]; then
    deploy/build-deps.sh --deploy
fi

if [ -z "${WIPERD_BIN:-}" ]; then
    cargo build --locked --bin wiperd
    WIPERD_BIN=target/debug/wiperd
fi

stage=$(mktemp -d)
trap 'rm -rf "$stage"' EXIT INT TERM

# --- 1. install into a scratch root
root="$stage/root"
DESTDIR="$root" WIPERD_BIN="$WIPERD_BIN" deploy/install.sh >"$stage/install.log" 2>&1 \
    || { cat "$stage/install.log" >&2; fail "deploy/install.sh exited non-zero"; }
expect_file() { # path mode
    if [ ! -f "$root$1" ]; then
        fail "install.sh did not install $1"
    elif [ "$(stat -c %a "$root$1")" != "$2" ]; then
        fail "$1 has mode $(stat -c %a "$root$1"), expected $2"
    fi
}
expect_file /usr/bin/wiperd 755
expect_file /lib/systemd/system/wiperd.service 644
expect_file /lib/systemd/system/wiperd@.service 644
expect_file /usr/share/doc/wiperd/README.md 644
expect_file /usr/share/doc/wiperd/examples/99-wiperd.rules 644
expect_file /usr/share/doc/wiperd/examples/wiperd-mqtt.conf 644
if [ -f deploy/wiperd.toml ]; then
    expect_file /etc/wiperd/wiperd.toml 644
    cmp -s deploy/wiperd.toml "$root/etc/wiperd/wiperd.toml" || fail "installed config differs from deploy/wiperd.toml"
    # A reinstall over the shipped config leaves it alone...
    DESTDIR="$root" WIPERD_BIN="$WIPERD_BIN" deploy/install.sh >"$stage/install2.log" 2>&1 \
        || { cat "$stage/install2.log" >&2; fail "second deploy/install.sh run exited non-zero"; }
    [ ! -e "$root/etc/wiperd/wiperd.toml.new" ] || fail "reinstall over an unchanged config wrote wiperd.toml.new"
    # ...and an admin's edits survive one.
    echo "# edited by the admin" >>"$root/etc/wiperd/wiperd.toml"
    DESTDIR="$root" WIPERD_BIN="$WIPERD_BIN" deploy/install.sh >"$stage/install3.log" 2>&1 \
        || { cat "$stage/install3.log" >&2; fail "third deploy/install.sh run exited non-zero"; }
    grep -q "edited by the admin" "$root/etc/wiperd/wiperd.toml" || fail "reinstall overwrote the admin's config"
    expect_file /etc/wiperd/wiperd.toml.new 644
fi
cmp -s "$WIPERD_BIN" "$root/usr/bin/wiperd" || fail "installed binary differs from $WIPERD_BIN"
unexpected=$(find "$root" -mindepth 1 \( -path "$root/usr" -o -path "$root/lib" -o -path "$root/etc" \) -prune -o -print)
[ -z "$unexpected" ] || fail "install.sh wrote outside /usr, /lib, /etc: $unexpected"
[ "$failures" -eq 0 ] && ok "install.sh staged $(find "$root" -type f | wc -l) files into a scratch root"

# --- 2. and 3. verify and score the units. verify wants ExecStart's binary to
# exist, so check copies pointing at the staged one; the template is checked
# as an instance.
units="$stage/units"
mkdir -p "$units"
sed "s#/usr/bin/wiperd#$root/usr/bin/wiperd#g" "$UNIT_DIR/wiperd.service" >"$units/wiperd.service"
sed "s#/usr/bin/wiperd#$root/usr/bin/wiperd#g" "$UNIT_DIR/wiperd@.service" >"$units/wiperd@ci.service"
# A drop-in's lines after the unit's, in one file, mean what the drop-in
# does: a later PrivateNetwork= wins, an empty RestrictAddressFamilies=
# resets the list.
network_dropin="$UNIT_DIR/wiperd@.service.d/network-ptz.conf.example"
scored="$units/wiperd.service $units/wiperd@ci.service"
if [ -f "$network_dropin" ]; then
    for base in wiperd wiperd@ci; do
        { cat "$units/$base.service"; echo; cat "$network_dropin"; } >"$units/$base-network.service"
        scored="$scored $units/$base-network.service"
    done
else
    fail "$network_dropin is missing"
fi
for unit in $scored; do
    name=$(basename "$unit")
    if ! out=$(systemd-analyze verify "$unit" 2>&1); then
        fail "systemd-analyze verify $name: $out"
    elif [ -n "$out" ]; then
        # verify exits 0 on unknown keys and bad values; treat warnings as errors.
        fail "systemd-analyze verify $name warned: $out"
    else
        ok "systemd-analyze verify $name"
    fi

    report=$(systemd-analyze security --offline=true "$unit" 2>&1) || true
    exposure=$(printf '%s\n' "$report" | sed -n 's/.*Overall exposure level for [^:]*: \([0-9][0-9.]*\).*/\1/p')
    if [ -z "$exposure" ]; then
        fail "systemd-analyze security $name gave no exposure level: $report"
    elif awk -v e="$exposure" -v max="$MAX_EXPOSURE" 'BEGIN { exit !(e > max) }'; then
        printf '%s\n' "$report" | grep -v '✓' >&2 || true
        fail "$name exposure $exposure is above $MAX_EXPOSURE"
    else
        ok "$name exposure $exposure (at most $MAX_EXPOSURE)"
    fi
done

# With MQTT on: each unit with the drop-in systemd/wiperd-mqtt.conf (as
# shipped, and with a LAN broker's address) still scores at most the limit,
# and keeps IP traffic denied but for the broker.
for unit in "$units/wiperd.service" "$units/wiperd@ci.service"; do
    for broker in 127.0.0.1 192.0.2.10; do
        name="$(basename "$unit" .service)+mqtt($broker)"
        combined="$units/mqtt-$broker-$(basename "$unit")"
        { cat "$unit"; sed "s/^IPAddressAllow=127.0.0.1$/IPAddressAllow=$broker/" "$UNIT_DIR/wiperd-mqtt.conf"; } >"$combined"
        if ! out=$(systemd-analyze verify "$combined" 2>&1) || [ -n "$out" ]; then
            fail "systemd-analyze verify $name: $out"
        fi
        exposure=$(systemd-analyze security --offline=true "$combined" 2>&1 \
            | sed -n 's/.*Overall exposure level for [^:]*: \([0-9][0-9.]*\).*/\1/p')
        if [ -z "$exposure" ]; then
            fail "systemd-analyze security $name gave no exposure level"
        elif awk -v e="$exposure" -v max="$MAX_EXPOSURE" 'BEGIN { exit !(e > max) }'; then
            fail "$name exposure $exposure is above $MAX_EXPOSURE"
        else
            ok "$name exposure $exposure (at most $MAX_EXPOSURE)"
        fi
    done
done
for line in "PrivateNetwork=no" "IPAddressAllow=127.0.0.1" "RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6"; do
    grep -qxF "$line" "$UNIT_DIR/wiperd-mqtt.conf" || fail "wiperd-mqtt.conf lacks '$line'"
done
grep -q '^IPAddressDeny=' "$UNIT_DIR/wiperd-mqtt.conf" && fail "wiperd-mqtt.conf must not reset IPAddressDeny="

# The gate itself must be able to fail: the unit without its capability and
# system-call lines scores well above the limit.
grep -v -e '^CapabilityBoundingSet=' -e '^SystemCallFilter=' "$units/wiperd.service" >"$units/weakened.service"
weak=$(systemd-analyze security --offline=true "$units/weakened.service" 2>&1 \
    | sed -n 's/.*Overall exposure level for [^:]*: \([0-9][0-9.]*\).*/\1/p')
if [ -n "$weak" ] && awk -v e="$weak" -v max="$MAX_EXPOSURE" 'BEGIN { exit !(e > max) }'; then
    ok "the exposure gate trips on a weakened unit ($weak)"
else
    fail "a unit without CapabilityBoundingSet= and SystemCallFilter= scored '$weak'; is the exposure parsed right?"
fi

# The web view's drop-ins (systemd/http*.conf): each unit with each drop-in
# appended (as systemd applies it) verifies cleanly and stays within the
# exposure limit; the default units above stay without network.
for dropin in "$UNIT_DIR"/http*.conf; do
    [ -e "$dropin" ] || continue
    for unit in "$units/wiperd.service" "$units/wiperd@ci.service"; do
        name="$(basename "$dropin" .conf)-$(basename "$unit")"
        cat "$unit" "$dropin" >"$units/$name"
        if ! out=$(systemd-analyze verify "$units/$name" 2>&1) || [ -n "$out" ]; then
            fail "systemd-analyze verify $name: $out"
        fi
        exposure=$(systemd-analyze security --offline=true "$units/$name" 2>&1 \
            | sed -n 's/.*Overall exposure level for [^:]*: \([0-9][0-9.]*\).*/\1/p')
        if [ -n "$exposure" ] && ! awk -v e="$exposure" -v max="$MAX_EXPOSURE" 'BEGIN { exit !(e > max) }'; then
            ok "$name exposure $exposure (at most $MAX_EXPOSURE)"
        else
            fail "$name exposure '$exposure' is above $MAX_EXPOSURE"
        fi
        rm -f "$units/$name"
    done
    grep -qx 'IPAddressAllow=localhost' "$dropin" || fail "$(basename "$dropin") must allow localhost"
done

# --- 4. hardening lines, one by one
required="NoNewPrivileges=yes
CapabilityBoundingSet=
AmbientCapabilities=
RestrictSUIDSGID=yes
PrivateNetwork=yes
IPAddressDeny=any
RestrictAddressFamilies=AF_UNIX
ProtectSystem=strict
ProtectHome=yes
PrivateTmp=yes
PrivateMounts=yes
DevicePolicy=closed
DeviceAllow=char-video4linux rw
DeviceAllow=char-ttyUSB rw
DeviceAllow=char-ttyACM rw
DeviceAllow=char-ttyS rw
ProtectKernelTunables=yes
ProtectKernelModules=yes
ProtectKernelLogs=yes
ProtectControlGroups=yes
ProtectClock=yes
ProtectHostname=yes
ProtectProc=invisible
ProcSubset=pid
RestrictNamespaces=yes
RestrictRealtime=yes
LockPersonality=yes
MemoryDenyWriteExecute=yes
RemoveIPC=yes
KeyringMode=private
SystemCallArchitectures=native
SystemCallFilter=@system-service
SystemCallFilter=~@privileged @resources
User=wiperd
Type=notify
Restart=on-failure
RestartPreventExitStatus=78"
# These would raise the score but hide /dev/video* and the ttys from wiperd.
forbidden="PrivateDevices=yes
PrivateUsers=yes
DynamicUser=yes"
for unit in "$UNIT_DIR/wiperd.service" "$UNIT_DIR/wiperd@.service"; do
    missing=0
    while IFS= read -r line; do
        grep -qxF "$line" "$unit" || { fail "$unit lacks the line '$line'"; missing=1; }
    done <<EOF
$required
EOF
    while IFS= read -r line; do
        ! grep -qxF "$line" "$unit" || { fail "$unit has '$line', which cuts wiperd off its devices"; missing=1; }
    done <<EOF
$forbidden
EOF
    [ "$missing" -eq 0 ] && ok "$(basename "$unit") has all $(printf '%s\n' "$required" | wc -l) hardening lines"
done
# Both units share one hardening block (from its marker to the end).
sed -n '/^# --- Hardening/,$p' "$UNIT_DIR/wiperd.service" >"$stage/single.block"
sed -n '/^# --- Hardening/,$p' "$UNIT_DIR/wiperd@.service" >"$stage/template.block"
if [ ! -s "$stage/single.block" ]; then
    fail "wiperd.service has no '# --- Hardening' block"
elif ! cmp -s "$stage/single.block" "$stage/template.block"; then
    fail "the hardening blocks of wiperd.service and wiperd@.service differ; keep them identical"
fi
grep -qxF "StateDirectory=wiperd/%i" "$UNIT_DIR/wiperd@.service" || fail "wiperd@.service must use StateDirectory=wiperd/%i"
grep -q -- "--config /etc/wiperd/%i.toml --output /var/lib/wiperd/%i" "$UNIT_DIR/wiperd@.service" \
    || fail "wiperd@.service must read /etc/wiperd/%i.toml and write /var/lib/wiperd/%i"

# --- 6. the network drop-in: IP to one address, never to any.
if [ -f "$network_dropin" ]; then
    for line in "PrivateNetwork=no" "RestrictAddressFamilies=" "RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6"; do
        grep -qxF "$line" "$network_dropin" || fail "$network_dropin lacks the line '$line'"
    done
    allows=$(grep -c '^IPAddressAllow=' "$network_dropin" || true)
    if [ "$allows" -ne 1 ]; then
        fail "$network_dropin must have exactly one IPAddressAllow= line (the camera), has $allows"
    elif grep -qE '^IPAddressAllow=.*(any|0\.0\.0\.0/0|::/0)' "$network_dropin"; then
        fail "$network_dropin allows any address"
    elif grep -qE '^IPAddressDeny=' "$network_dropin"; then
        fail "$network_dropin must keep the unit's IPAddressDeny=any"
    else
        ok "$(basename "$network_dropin") opens IP to one address"
    fi
fi

# --- 5. cargo-deb assets: every source but the release binary must exist.
assets=$(sed -n '/^\[package\.metadata\.deb\]/,/^\[/p' Cargo.toml | sed -n 's/^ *\["\([^"]*\)", *"[^"]*", *"[0-7]*"\],*$/\1/p')
[ -n "$assets" ] || fail "no [package.metadata.deb] assets found in Cargo.toml"
for asset in $assets; do
    case "$asset" in target/*) continue ;; esac
    [ -e "$asset" ] || fail "cargo-deb asset $asset does not exist"
done
grep -q '^#DEBHELPER#$' deploy/debian/postinst || fail "deploy/debian/postinst lacks the #DEBHELPER# token"

if [ "$failures" -ne 0 ]; then
    echo "ci-check: $failures check(s) failed" >&2
    exit 1
fi
echo "ci-check: all deployment checks passed"
