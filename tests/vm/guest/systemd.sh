# The units under systemd as PID 1, wiperd installed by deploy/install.sh.

CONF=/etc/wiperd/wiperd.toml
STATE=/var/lib/wiperd
unit_prop() { systemctl show -P "$2" "$1"; }
main_pid() { unit_prop wiperd.service MainPID; }
is_active() { [ "$(systemctl is-active "$1")" = active ]; }
journal_since() { # cursor-file unit -> the unit's journal since the cursor
    journalctl -q --no-pager -o cat -u "$2" --after-cursor="$(cat "$1")" 2>/dev/null
}
mark_journal() { journalctl -q -n 0 --show-cursor | sed -n 's/^-- cursor: //p' >"$1"; }
pngs_under() { find "$1" -name '*.png' 2>/dev/null | wc -l; }
pngs_beyond() { [ "$(pngs_under "$1")" -gt "$2" ]; }
new_main_pid() { local p; p=$(main_pid); [ "$p" != 0 ] && [ "$p" != "$1" ] && is_active wiperd.service; }

# The shipped config with the VM's devices: vivid's video0 and the Pelco-D
# unit on ttyS1 (which answers position queries).
vm_config() { # file camera tty protocol
    sed -e "s|^# device = \"/dev/video0\"|device = \"$2\"|" \
        -e "s|^# device = \"/dev/ttyUSB0\"|device = \"$3\"|" \
        -e "s|^#\{0,1\} \{0,1\}protocol = \"pelco-d\"|protocol = \"$4\"|" \
        -e "s|^position_feedback = false|position_feedback = true|" \
        -e "s|^width = 640$|width = ${SMALL% *}|" -e "s|^height = 480$|height = ${SMALL#* }|" \
        -e 's|^save = "events"|save = "all"|' -e 's|^format = "jpeg"|format = "png"|' \
        /mnt/host/repo/deploy/wiperd.toml >"$1"
    # These tests count the PNGs of every frame.
    grep -q '^save = "all"' "$1" && grep -q '^format = "png"' "$1" \
        || fail "could not set output.save = \"all\" and output.format = \"png\" in $1"
    # The shipped config may leave the protocol commented out (a pan.device
    # URL sets it): make sure the substitution took.
    grep -q "^protocol = \"$4\"" "$1" || fail "could not set ptz.protocol = $4 in $1"
}

TESTS+=(systemd.install systemd.start-ready systemd.frames-on-disk systemd.reload systemd.security
    systemd.watchdog systemd.restart-after-sigkill systemd.bad-config-no-restart systemd.clean-stop
    systemd.template-two-instances systemd.small-volume)

t_systemd_install() {
    load_vivid
    WIPERD_BIN=$WIPERD sh /mnt/host/repo/deploy/install.sh || fail "deploy/install.sh exited $?"
    getent passwd wiperd >/dev/null || fail "install.sh created no user wiperd"
    systemctl is-enabled wiperd.service >/dev/null || fail "install.sh did not enable wiperd.service"
    vm_config "$CONF" /dev/video0 /dev/ttyS1 pelco-d
    grep -q '^device = "/dev/video0"' "$CONF" || fail "could not set the camera in $CONF"
}

t_systemd_start_ready() {
    # Type=notify: start returns once wiperd sent READY=1.
    timeout 120 systemctl start wiperd.service || fail "systemctl start wiperd failed: $(journalctl -q -o cat -u wiperd -n 5)"
    is_active wiperd.service || fail "wiperd is $(systemctl is-active wiperd) after start"
    journalctl -q -o cat -u wiperd | grep -q "wiperd ready" || fail "no 'wiperd ready' in the journal"
    wait_until 90 sh -c '[ -n "$(systemctl show -P StatusText wiperd)" ]' || fail "wiperd sent no STATUS= within 90 s"
}

t_systemd_frames_on_disk() {
    is_active wiperd.service || fail "wiperd is not running"
    wait_until 150 pngs_beyond "$STATE" 2 || fail "fewer than 3 PNGs under $STATE within 150 s: $(journalctl -q -o cat -u wiperd -n 5)"
    local first n owner bad
    first=$(pngs_under "$STATE")
    wait_until 150 pngs_beyond "$STATE" "$((first + 1))" || fail "frames stop accumulating: $first PNGs, then no more in 150 s"
    # Frames stay: retention must not delete what it just wrote.
    sleep 5
    n=$(pngs_under "$STATE")
    [ "$n" -ge "$first" ] || fail "frames vanish: $first PNGs, then $n ($(journalctl -q -o cat -u wiperd | grep -i retention | tail -n 2))"
    # A frame being written (.NAME.tmp) may be renamed while find looks:
    # skip those, and names gone before find could stat them.
    bad=$(find "$STATE" -ignore_readdir_race -mindepth 1 ! -name '.*.tmp' ! -user wiperd | head -n 3)
    [ -z "$bad" ] || fail "not owned by wiperd: $bad"
    owner=$(stat -c %U:%G "$STATE")
    [ "$owner" = wiperd:wiperd ] || fail "$STATE is owned by $owner"
    # Every JSON line points at a file that exists.
    local f missing=0
    for f in $(sed -n 's/.*"file":"\([^"]*\)".*/\1/p' "$STATE/frames.jsonl"); do
        [ -f "$STATE/$f" ] || missing=$((missing + 1))
    done
    [ "$missing" -eq 0 ] || fail "$missing lines of frames.jsonl point at missing files"
    df -h "$STATE"
}

t_systemd_reload() {
    local pid cursor=/tmp/reload.cursor
    pid=$(main_pid)
    mark_journal "$cursor"
    sed -i 's/^angle_deg = 5.0$/angle_deg = 4.0/' "$CONF"
    timeout 30 systemctl reload wiperd.service || fail "systemctl reload failed"
    wait_until 30 sh -c "journalctl -q -o cat -u wiperd --after-cursor='$(cat $cursor)' | grep -q 'config reloaded'" \
        || fail "no 'config reloaded' in the journal within 30 s"
    [ "$(main_pid)" = "$pid" ] || fail "reload restarted wiperd (PID $pid -> $(main_pid))"
    is_active wiperd.service || fail "wiperd is $(systemctl is-active wiperd) after reload"
    # The new angle applies without a restart.
    wait_until 90 sh -c "journalctl -q -o cat -u wiperd --after-cursor='$(cat $cursor)' | grep -q 'commanded_deg=-\?4.0'" \
        || fail "no pair with the reloaded angle_deg = 4.0 within 90 s: $(journal_since "$cursor" wiperd.service | tail -n 3)"
    sed -i 's/^angle_deg = 4.0$/angle_deg = 5.0/' "$CONF"
    systemctl reload wiperd.service
}

exposure_of() { systemd-analyze security "$1" 2>&1 | sed -n 's/.*Overall exposure level for [^:]*: \([0-9.]*\).*/\1/p'; }
t_systemd_security() {
    is_active wiperd.service || fail "wiperd is not running"
    local e
    e=$(exposure_of wiperd.service)
    echo "wiperd.service exposure $e"
    [ -n "$e" ] || fail "systemd-analyze security gave no exposure: $(systemd-analyze security wiperd.service 2>&1 | tail -n 3)"
    awk -v e="$e" 'BEGIN { exit !(e <= 1.5) }' || fail "the live wiperd.service scores $e, above 1.5"
}

# WatchdogSec is 30 s in the unit; a drop-in shortens it so the test takes
# less time (the mechanism is the same).
WATCHDOG=6
t_systemd_watchdog() {
    mkdir -p /run/systemd/system/wiperd.service.d
    printf '[Service]\nWatchdogSec=%ss\n' "$WATCHDOG" >/run/systemd/system/wiperd.service.d/watchdog.conf
    systemctl daemon-reload
    timeout 60 systemctl restart wiperd.service || fail "restart with WatchdogSec=$WATCHDOG failed"
    local pid t0 t1 cursor=/tmp/watchdog.cursor
    pid=$(main_pid)
    mark_journal "$cursor"
    t0=$(date +%s)
    kill -STOP "$pid"
    # Killed once WatchdogSec passes without WATCHDOG=1, then restarted
    # after RestartSec (5 s).
    wait_until $((WATCHDOG + 25)) sh -c "! kill -0 $pid 2>/dev/null" \
        || { kill -KILL "$pid"; fail "a stopped wiperd (PID $pid) was not killed within $((WATCHDOG + 25)) s"; }
    t1=$(date +%s)
    journal_since "$cursor" wiperd.service | grep -qi "watchdog timeout" \
        || fail "no 'Watchdog timeout' in the journal: $(journal_since "$cursor" wiperd.service | tail -n 3)"
    wait_until 40 new_main_pid "$pid" || fail "wiperd was not restarted within 40 s of the watchdog kill"
    echo "stopped at $t0, killed by $t1, restarted by $(date +%s)"
    rm -f /run/systemd/system/wiperd.service.d/watchdog.conf
    systemctl daemon-reload
}

t_systemd_restart_after_sigkill() {
    timeout 60 systemctl restart wiperd.service || fail "restart failed"
    local pid restarts
    pid=$(main_pid)
    restarts=$(unit_prop wiperd.service NRestarts)
    kill -KILL "$pid"
    wait_until 40 new_main_pid "$pid" || fail "wiperd was not restarted within 40 s of a SIGKILL (Restart=on-failure, RestartSec=5s)"
    [ "$(unit_prop wiperd.service NRestarts)" -gt "$restarts" ] || fail "NRestarts did not grow"
}

t_systemd_bad_config_no_restart() {
    local cursor=/tmp/badconfig.cursor
    cp "$CONF" /tmp/good.toml
    sed -i 's/^angle_deg = 5.0$/angle_deg = 99.0/' "$CONF"
    mark_journal "$cursor"
    systemctl restart wiperd.service 2>/dev/null && fail "wiperd started with angle_deg = 99"
    wait_until 20 sh -c '[ "$(systemctl is-active wiperd)" = failed ]' \
        || fail "wiperd is $(systemctl is-active wiperd), not failed, with a bad config"
    local restarts
    restarts=$(unit_prop wiperd.service NRestarts)
    [ "$(unit_prop wiperd.service ExecMainStatus)" = 78 ] || fail "exit status $(unit_prop wiperd.service ExecMainStatus), not 78"
    # RestartSec is 5 s: a restart loop would show by now.
    sleep 8
    [ "$(unit_prop wiperd.service NRestarts)" = "$restarts" ] || fail "restarted with a bad config (NRestarts $restarts -> $(unit_prop wiperd.service NRestarts))"
    [ "$(systemctl is-active wiperd)" = failed ] || fail "wiperd is $(systemctl is-active wiperd) later"
    journal_since "$cursor" wiperd.service
    journal_since "$cursor" wiperd.service | grep -q "angle_deg" || fail "the journal does not name the bad key angle_deg"
    cp /tmp/good.toml "$CONF"
    systemctl reset-failed wiperd.service
    timeout 120 systemctl start wiperd.service || fail "wiperd did not start again with the good config"
}

t_systemd_clean_stop() {
    is_active wiperd.service || fail "wiperd is not running"
    local cursor=/tmp/stop.cursor t0
    mark_journal "$cursor"
    t0=$(date +%s)
    timeout 60 systemctl stop wiperd.service || fail "systemctl stop failed"
    echo "stopped in $(($(date +%s) - t0)) s"
    [ "$(unit_prop wiperd.service Result)" = success ] || fail "stop result $(unit_prop wiperd.service Result), not success"
    [ "$(unit_prop wiperd.service ExecMainStatus)" = 0 ] || fail "exit status $(unit_prop wiperd.service ExecMainStatus) on stop"
    journal_since "$cursor" wiperd.service
    journal_since "$cursor" wiperd.service | grep -q "stopped: wrote" || fail "no 'stopped: wrote' line on stop"
}

t_systemd_template_two_instances() {
    # Whatever happens, free the cameras for the tests that follow.
    trap 'systemctl stop wiperd@left.service wiperd@right.service 2>/dev/null' EXIT
    vm_config /etc/wiperd/left.toml /dev/video0 /dev/ttyS1 pelco-d
    vm_config /etc/wiperd/right.toml /dev/video1 /dev/ttyS2 visca
    systemctl stop wiperd.service
    timeout 120 systemctl start wiperd@left.service wiperd@right.service \
        || fail "starting wiperd@left and wiperd@right failed: $(journalctl -q -o cat -u 'wiperd@*' -n 6)"
    is_active wiperd@left.service || fail "wiperd@left is $(systemctl is-active wiperd@left)"
    is_active wiperd@right.service || fail "wiperd@right is $(systemctl is-active wiperd@right)"
    wait_until 150 pngs_beyond "$STATE/left" 1 || fail "no frames under $STATE/left"
    wait_until 150 pngs_beyond "$STATE/right" 1 || fail "no frames under $STATE/right"
    local i e
    for i in left right; do
        [ "$(stat -c %U "$STATE/$i")" = wiperd ] || fail "$STATE/$i is owned by $(stat -c %U "$STATE/$i")"
        e=$(exposure_of "wiperd@$i.service")
        echo "wiperd@$i.service exposure $e"
        awk -v e="$e" 'BEGIN { exit !(e != "" && e <= 1.5) }' || fail "the live wiperd@$i.service scores '$e', above 1.5"
    done
    timeout 60 systemctl stop wiperd@left.service wiperd@right.service || fail "stopping the instances failed"
    for i in left right; do
        [ "$(unit_prop "wiperd@$i.service" Result)" = success ] || fail "wiperd@$i stopped with $(unit_prop "wiperd@$i.service" Result)"
    done
}

# A volume smaller than the default free-space floor (256 MiB): retention
# must keep the newest frames it can, and say which setting to lower
# (issue 14 #3), not delete every frame silently.
t_systemd_small_volume() {
    vm_config /etc/wiperd/small.toml /dev/video0 /dev/ttyS1 pelco-d
    mkdir -p "$STATE/small"
    mount -t tmpfs -o size=8m tmpfs "$STATE/small" || fail "cannot mount an 8 MiB tmpfs"
    timeout 120 systemctl start wiperd@small.service || fail "wiperd@small did not start: $(journalctl -q -o cat -u wiperd@small -n 4)"
    wait_until 150 sh -c "[ \$(journalctl -q -o cat -u wiperd@small | grep -c 'pair restored') -ge 4 ]" \
        || fail "wiperd@small restored fewer than 4 pairs in 150 s: $(journalctl -q -o cat -u wiperd@small -n 3)"
    sleep 2
    local n
    n=$(pngs_under "$STATE/small")
    journalctl -q -o cat -u wiperd@small | grep -E "retention|min_free" | head -n 3
    df -h "$STATE/small"
    timeout 60 systemctl stop wiperd@small.service
    umount "$STATE/small"
    [ "$n" -gt 0 ] || fail "no frame left on an 8 MiB volume: retention deleted every frame it wrote"
    journalctl -q -o cat -u wiperd@small | grep -q "min_free_bytes" \
        || fail "no warning naming output.retention.min_free_bytes on an 8 MiB volume"
}

# Stopping keeps the work (issue 19 item 4): a stop drains what was
# captured within the time systemd allows (TimeoutStopSec=15s), and
# --cycles N writes every frame of its N pairs.
TESTS+=(stop.systemctl-stop-drains stop.cycles-write-every-frame)
DRAIN_LOST="did not finish in time|abandoned|dropped the"
t_stop_systemctl_stop_drains() {
    local cursor=/tmp/drain.cursor t0 took
    timeout 120 systemctl start wiperd.service || fail "wiperd did not start"
    wait_until 150 sh -c "journalctl -q -o cat -u wiperd -n 100 | grep -q 'pair restored'" || fail "no pair restored within 150 s"
    mark_journal "$cursor"
    t0=$(date +%s)
    timeout 60 systemctl stop wiperd.service || fail "systemctl stop failed"
    took=$(($(date +%s) - t0))
    journal_since "$cursor" wiperd.service
    [ "$(unit_prop wiperd.service Result)" = success ] || fail "stop result $(unit_prop wiperd.service Result) after $took s (TimeoutStopSec=15s)"
    local lost
    # What the stop itself lost: from the SIGTERM on (a pair dropped while
    # running, because restoration under TCG is slow, is not the stop's).
    lost=$(journal_since "$cursor" wiperd.service | sed -n '/SIGTERM/,$p' | grep -E "$DRAIN_LOST" | head -n 2 | tr '\n' ' ')
    [ -z "$lost" ] || fail "the stop (after $took s of the 15 s systemd allows) lost work: $lost"
}
t_stop_cycles_write_every_frame() {
    load_vivid
    local dir=/var/tmp/cycles n=3 lines lost
    write_config "$dir.toml" /dev/video0 640 480 yuyv
    rm -rf "$dir"; mkdir -p "$dir"
    timeout 150 "$WIPERD" --config "$dir.toml" --output "$dir" --cycles "$n" >"$dir.log" 2>&1 \
        || fail "wiperd --cycles $n exited $?: $(tail -n 3 "$dir.log")"
    cat "$dir.log"
    lines=$(frame_count "$dir")
    # Every frame of the N pairs is written: the first pair's two, then one
    # a pair, plus any unrestored frame where the chain broke (a pan unit
    # slow to answer under TCG); and what the summary says was written is
    # what frames.jsonl lists.
    local summary restored unrestored
    summary=$(grep "stopped: wrote" "$dir.log")
    [ -n "$summary" ] || fail "no 'stopped: wrote' summary"
    case "$summary" in *" pairs=$n "*) ;; *) fail "--cycles $n ended after other than $n pairs: $summary" ;; esac
    lost=$(grep -E "$DRAIN_LOST" "$dir.log" | head -n 2 | tr '\n' ' ')
    [ -z "$lost" ] || fail "--cycles $n lost work: $lost"
    [ "$lines" -ge $((n + 1)) ] || fail "--cycles $n wrote $lines frames, fewer than $((n + 1)): $summary"
    restored=$(grep -c '"restored":true' "$dir/frames.jsonl")
    unrestored=$(grep -c '"restored":false' "$dir/frames.jsonl")
    case "$summary" in *" restored=$restored unrestored=$unrestored "*) ;;
        *) fail "frames.jsonl lists $restored restored and $unrestored unrestored frames; the summary says: $summary" ;;
    esac
    local f
    for f in $(json_strings "$dir" file); do
        [ -f "$dir/$f" ] || fail "frames.jsonl lists $f, which is not on disk"
    done
}
