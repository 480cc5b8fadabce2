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

BAUDS="2400 4800 9600 19200 38400 115200"
for b in $BAUDS; do
    TESTS+=("serial.pelco-d-$b" "serial.visca-$b")
    eval "t_serial_pelco_d_$b() { check_unit /dev/ttyS1 pelco-d $b; }"
    eval "t_serial_visca_$b() { check_unit /dev/ttyS2 visca $b; }"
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
    [ "$PTZ_RC" -ne 0 ] || fail "a VISCA error reply gave exit 0: $PTZ_OUT"
    [ "$PTZ_RC" -ne 124 ] || fail "a VISCA error reply made wiperd ptz hang for 30 s"
    expect_failure "$PTZ_RC" "error reply" /dev/ttyS4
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
    write_config "$dir.toml" /dev/video0 640 480 yuyv /dev/ttyS2 visca
    sed -i 's/^position_feedback = true$/position_feedback = true\nbaud = 38400/' "$dir.toml"
    rm -rf "$dir"; mkdir -p "$dir"
    timeout 120 "$WIPERD" --config "$dir.toml" --output "$dir" --cycles 3 >"$dir.log" 2>&1 \
        || fail "wiperd on VISCA exited $?: $(tail -n 3 "$dir.log")"
    cat "$dir.log"
    [ "$(grep -c '"restored":true' "$dir/frames.jsonl")" -ge 3 ] || fail "fewer than 3 restored frames over VISCA"
}
t_serial_daemon_silent_unit() {
    load_vivid
    local dir=/var/tmp/daemon-silent
    write_config "$dir.toml" /dev/video0 640 480 yuyv /dev/ttyS5 pelco-d
    start_daemon "$dir.toml" "$dir"
    wait_until 60 log_has "$dir" ptz_lost || fail "no ptz_lost within 60 s with a silent unit: $(tail -n 5 "$dir.log")"
    wait_until 60 frames_beyond "$dir" 1 || fail "no frames with a silent pan unit"
    grep -q '"restored":false' "$dir/frames.jsonl" || fail "frames with a silent pan unit are marked restored"
    grep -q '"reason":' "$dir/frames.jsonl" || fail "unrestored frames give no reason"
    stop_daemon
    cat "$dir.log"
}
