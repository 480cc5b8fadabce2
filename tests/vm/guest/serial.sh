# Serial on the guest's 16550 UARTs, against the project's simulated units
# serving the host side (tests/vm/run says which port speaks what).

# ptz_cmd TTY PROTOCOL BAUD COMMAND... -> runs `wiperd ptz`, at most 30 s;
# leaves PTZ_OUT, PTZ_ERR, PTZ_RC.
ptz_cmd() {
    local tty=$1 protocol=$2 baud=$3; shift 3
    local feedback=()
    [ "$protocol" = pelco-d ] && feedback=(--position-feedback)
    PTZ_RC=0
    PTZ_OUT=$(timeout 30 "$WIPERD" ptz --ptz "$tty" --protocol "$protocol" --baud "$baud" \
        "${feedback[@]}" "$@" 2>/tmp/ptz.err) || PTZ_RC=$?
    PTZ_ERR=$(cat /tmp/ptz.err)
    echo "$tty $protocol $baud $*: rc $PTZ_RC, out '$PTZ_OUT', err '$PTZ_ERR'"
}
# expect_pan DEG: PTZ_OUT is `pan X` with X within 0.1 of DEG.
expect_pan() {
    [ "$PTZ_RC" -eq 0 ] || fail "wiperd ptz $* exited $PTZ_RC: $PTZ_ERR"
    awk -v got="$PTZ_OUT" -v want="$1" 'BEGIN { split(got, w, " "); d = w[2] - want; exit !(w[1] == "pan" && d < 0.1 && d > -0.1) }' \
        || fail "expected 'pan $1', got '$PTZ_OUT' ($PTZ_ERR)"
}

# goto, move, position and home at one line speed.
check_unit() { # tty protocol baud
    ptz_cmd "$1" "$2" "$3" goto 5; expect_pan 5
    ptz_cmd "$1" "$2" "$3" move -7.5; expect_pan -2.5
    ptz_cmd "$1" "$2" "$3" position; expect_pan -2.5
    ptz_cmd "$1" "$2" "$3" home; expect_pan 0
}

# At each line speed a move and a reading; every command at 9600.
check_speed() { # tty protocol baud
    if [ "$3" = 9600 ]; then check_unit "$@"; return; fi
    ptz_cmd "$1" "$2" "$3" goto -3; expect_pan -3
    ptz_cmd "$1" "$2" "$3" position; expect_pan -3
}
BAUDS="2400 4800 9600 19200 38400 115200"
for b in $BAUDS; do
    TESTS+=("serial.pelco-d-$b" "serial.visca-$b")
    eval "t_serial_pelco_d_$b() { check_speed /dev/ttyS1 pelco-d $b; }"
    eval "t_serial_visca_$b() { check_speed /dev/ttyS2 visca $b; }"
done

# A fault the driver must see through, or report in one line and in time.
TESTS+=(serial.pelco-d-garbage serial.visca-garbage serial.visca-error-reply serial.pelco-d-silent serial.visca-silent)
t_serial_pelco_d_garbage() { check_unit /dev/ttyS3 pelco-d 9600; }
t_serial_visca_garbage() { check_unit /dev/ttyS6 visca 9600; }
expect_failure() { # exit-code what
    [ "$PTZ_RC" -eq "$1" ] || fail "$2: expected exit $1, got $PTZ_RC ($PTZ_OUT / $PTZ_ERR)"
    [ "$(printf '%s\n' "$PTZ_ERR" | grep -c .)" -eq 1 ] || fail "$2: expected one line on stderr, got: $PTZ_ERR"
    case "$PTZ_ERR" in *"$3"*) ;; *) fail "$2: stderr does not name $3: $PTZ_ERR" ;; esac
}
t_serial_visca_error_reply() {
    ptz_cmd /dev/ttyS4 visca 9600 goto 5
    [ "$PTZ_RC" -ne 124 ] || fail "a VISCA error reply made wiperd ptz hang for 30 s"
    # Exit 1: refused by the camera, not 69 (no answer).
    expect_failure 1 "a VISCA error reply" /dev/ttyS4
}
t_serial_pelco_d_silent() {
    local t0=$(date +%s)
    ptz_cmd /dev/ttyS5 pelco-d 9600 position
    expect_failure 69 "a silent Pelco-D dome" /dev/ttyS5
    [ $(($(date +%s) - t0)) -le 10 ] || fail "a silent Pelco-D dome took $(($(date +%s) - t0)) s to report (reply timeout 0.5 s)"
}
t_serial_visca_silent() {
    local t0=$(date +%s)
    ptz_cmd /dev/ttyS7 visca 9600 goto 5
    expect_failure 69 "a silent VISCA camera" /dev/ttyS7
    [ $(($(date +%s) - t0)) -le 15 ] || fail "a silent VISCA camera took $(($(date +%s) - t0)) s to report"
}

# The daemon over the UART: VISCA at 38400, and a silent unit, with which
# frames keep coming, unrestored, with the reason.
TESTS+=(serial.daemon-visca serial.daemon-silent-unit)
t_serial_daemon_visca() {
    load_vivid
    local dir=/var/tmp/daemon-visca
    write_config "$dir.toml" /dev/video0 $SMALL yuyv /dev/ttyS2 visca
    sed -i 's/^position_feedback = true$/position_feedback = true\nbaud = 38400/' "$dir.toml"
    start_daemon "$dir.toml" "$dir"
    wait_until 90 sh -c "grep -q '\"restored\":true' '$dir/frames.jsonl' 2>/dev/null" \
        || fail "no restored frame over VISCA within 90 s: $(tail -n 3 "$dir.log")"
    stop_daemon
    cat "$dir.log"
    grep -q 'ptz_lost' "$dir.log" && fail "ptz_lost over a working VISCA line: $(grep ptz_lost "$dir.log" | head -n 1)"
    return 0
}
t_serial_daemon_silent_unit() {
    # A unit silent from the start: the daemon does not start blind; it
    # exits 69 (EX_UNAVAILABLE, which systemd restarts) with one line that
    # names the port.
    load_vivid
    local dir=/var/tmp/daemon-silent rc=0 t0
    write_config "$dir.toml" /dev/video0 $SMALL yuyv /dev/ttyS5 pelco-d
    rm -rf "$dir"; mkdir -p "$dir"
    t0=$(date +%s)
    timeout 60 "$WIPERD" --config "$dir.toml" --output "$dir" >"$dir.log" 2>&1 || rc=$?
    cat "$dir.log"
    [ "$rc" -ne 124 ] || fail "the daemon hung for 60 s on a silent pan unit"
    [ "$rc" -eq 69 ] || fail "the daemon exited $rc on a silent pan unit, not 69"
    [ $(($(date +%s) - t0)) -le 20 ] || fail "the daemon took $(($(date +%s) - t0)) s to give up on a silent pan unit"
    grep -q '^wiperd: .*/dev/ttyS5' "$dir.log" || fail "no 'wiperd: ...' line naming /dev/ttyS5: $(tail -n 2 "$dir.log")"
}
