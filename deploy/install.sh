#!/bin/sh
# Installs wiperd on this host: the release binary, the systemd units, the
# config (never overwriting an existing one), the udev example and the docs;
# then creates the user and enables the service.
#
#   sudo deploy/install.sh                        # build (cargo) and install
#   cargo build --release --locked && sudo WIPERD_BIN=target/release/wiperd deploy/install.sh
#   DESTDIR=$(mktemp -d) WIPERD_BIN=target/debug/wiperd deploy/install.sh   # staging / CI
#
# Environment:
#   WIPERD_BIN  an already-built binary to install; unset: `cargo build --release`
#   DESTDIR     staging root; when set, nothing outside it is touched (no
#               useradd, no systemctl, no root needed)
#   PREFIX      binary prefix, default /usr
#   UNITDIR     systemd unit directory, default /lib/systemd/system
#   NO_ENABLE=1 do not enable wiperd.service
set -eu

cd "$(dirname "$0")/.."
DESTDIR=${DESTDIR:-}
PREFIX=${PREFIX:-/usr}
UNITDIR=${UNITDIR:-/lib/systemd/system}
SYSCONFDIR=/etc/wiperd
DOCDIR=$PREFIX/share/doc/wiperd
STATEDIR=/var/lib/wiperd

say() { echo "install.sh: $*"; }
die() { echo "install.sh: error: $*" >&2; exit 1; }

if [ -z "$DESTDIR" ] && [ "$(id -u)" -ne 0 ]; then
    die "installing into / needs root: run it with sudo (or set DESTDIR to stage into a directory)"
fi

if [ -n "${WIPERD_BIN:-}" ]; then
    bin=$WIPERD_BIN
else
    command -v cargo >/dev/null 2>&1 \
        || die "cargo not found (root's PATH often lacks it): build first with 'cargo build --release --locked', then run: sudo WIPERD_BIN=target/release/wiperd $0"
    say "building the release binary"
    cargo build --release --locked --bin wiperd
    bin=target/release/wiperd
fi
[ -f "$bin" ] && [ -x "$bin" ] || die "$bin is not an executable file; build it or point WIPERD_BIN at the wiperd binary"

say "installing into ${DESTDIR:-/}"
install -D -m 0755 "$bin" "$DESTDIR$PREFIX/bin/wiperd"
install -D -m 0644 systemd/wiperd.service "$DESTDIR$UNITDIR/wiperd.service"
install -D -m 0644 systemd/wiperd@.service "$DESTDIR$UNITDIR/wiperd@.service"
install -D -m 0644 deploy/99-wiperd.rules "$DESTDIR$DOCDIR/examples/99-wiperd.rules"
install -D -m 0644 systemd/wiperd-mqtt.conf "$DESTDIR$DOCDIR/examples/wiperd-mqtt.conf"
install -D -m 0644 deploy/README.md "$DESTDIR$DOCDIR/README.md"

# The config is the admin's once installed: never overwrite it; put the new
# default beside it so changes can be merged by hand.
if [ -f deploy/wiperd.toml ]; then
    conf="$DESTDIR$SYSCONFDIR/wiperd.toml"
    if [ ! -e "$conf" ]; then
        install -D -m 0644 deploy/wiperd.toml "$conf"
    elif ! cmp -s deploy/wiperd.toml "$conf"; then
        install -D -m 0644 deploy/wiperd.toml "$conf.new"
        say "kept your $SYSCONFDIR/wiperd.toml; the new defaults are in $SYSCONFDIR/wiperd.toml.new"
    fi
else
    say "deploy/wiperd.toml not found: no config installed (write $SYSCONFDIR/wiperd.toml yourself)"
    install -d -m 0755 "$DESTDIR$SYSCONFDIR"
fi

if [ -n "$DESTDIR" ]; then
    say "staged into $DESTDIR (no user created, no service enabled)"
    exit 0
fi

# A system user without login or home directory; systemd creates and owns
# the state directory (StateDirectory=) and adds the video and dialout
# groups (SupplementaryGroups=) when the service starts.
if ! getent passwd wiperd >/dev/null; then
    nologin=$(command -v nologin || echo /usr/sbin/nologin)
    useradd --system --user-group --no-create-home --home-dir "$STATEDIR" \
        --shell "$nologin" --comment "wiperd daemon" wiperd
    say "created system user wiperd"
fi

if command -v systemctl >/dev/null 2>&1 && [ -d /run/systemd/system ]; then
    systemctl daemon-reload
    if [ "${NO_ENABLE:-0}" != 1 ]; then
        systemctl enable wiperd.service
    fi
    say "done. Set [camera] device and [pan] device in $SYSCONFDIR/wiperd.toml, then:"
    say "  systemctl start wiperd && journalctl -u wiperd -f"
else
    say "done; systemd is not running here, so nothing was enabled"
fi
