# V4L2 on vivid, the kernel's test driver: formats and sizes through the
# daemon, frame timing against the driver's sequence numbers, and vivid's
# error injection (disconnect, a corrupt buffer, a stalled stream).

# vivid with two capture-only instances: /dev/video0 and /dev/video1 (the
# second is for the template unit's second instance).
load_vivid() {
    if [ ! -c /dev/video1 ]; then
        modprobe vivid n_devs=2 node_types=0x1,0x1 || fail "modprobe vivid failed"
        wait_until 10 test -c /dev/video1 || fail "vivid made no /dev/video1"
        udevadm settle -t 10 || true
    fi
}

# The frame size of the tests where size does not matter: restoration
# under TCG takes seconds a pair at 640x480.
SMALL="320 180"

# A config for the daemon on a vivid device and the Pelco-D unit on ttyS1.
# write_config FILE DEVICE WIDTH HEIGHT FORMAT [TTY PROTOCOL]
write_config() {
    cat >"$1" <<EOT
[camera]
device = "$2"
width = $3
height = $4
pixel_format = "$5"
fps = 30.0
timeout_ms = 2000
[pan]
device = "${6:-/dev/ttyS1}"
angle_deg = 5.0
[ptz]
protocol = "${7:-pelco-d}"
position_feedback = true
[output]
dir = "/var/tmp/unused"
# Every frame, as PNG: the checks count and measure them.
save = "all"
format = "png"
EOT
}

# Frames listed in frames.jsonl.
frame_count() { [ -f "$1/frames.jsonl" ] && wc -l <"$1/frames.jsonl" || echo 0; }
# The numbers of one JSON field over frames.jsonl, one a line.
json_numbers() { sed -n "s/.*\"$2\":\\([0-9.eE+-]*\\).*/\\1/p" "$1/frames.jsonl"; }
json_strings() { sed -n "s/.*\"$2\":\"\\([^\"]*\\)\".*/\\1/p" "$1/frames.jsonl"; }
# Width and height of a PNG, from its IHDR.
png_size() { od -An -tu1 -j16 -N8 "$1" | awk '{ printf "%dx%d\n", $1*16777216+$2*65536+$3*256+$4, $5*16777216+$6*65536+$7*256+$8 }'; }
# Seconds since the epoch of an RFC 3339 UTC time with milliseconds.
epoch() { date -u -d "$1" +%s.%N; }

# The daemon in the background: start_daemon CONFIG OUT [flags...]; sets
# DAEMON_PID; its log is $OUT.log.
start_daemon() {
    local config=$1 out=$2; shift 2
    rm -rf "$out"; mkdir -p "$out"
    "$WIPERD" --config "$config" --output "$out" "$@" >"$out.log" 2>&1 &
    DAEMON_PID=$!
    echo "$DAEMON_PID $out.log" >>"$T_OUT/daemons"
}
stop_daemon() { # -> fails unless the daemon exits 0 within 20 s of SIGTERM
    kill -TERM "$DAEMON_PID" 2>/dev/null || true
    local n=0
    while kill -0 "$DAEMON_PID" 2>/dev/null; do
        n=$((n + 1))
        if [ "$n" -gt 100 ]; then
            kill -KILL "$DAEMON_PID"
            fail "the daemon did not exit within 20 s of SIGTERM (hung)"
        fi
        sleep 0.2
    done
    wait "$DAEMON_PID" || fail "the daemon exited $? after SIGTERM, not 0"
}
daemon_alive() { kill -0 "$DAEMON_PID" 2>/dev/null || fail "the daemon died: $(tail -n 5 "$1.log")"; }
log_has() { grep -q -- "$2" "$1.log"; }
frames_beyond() { [ "$(frame_count "$1")" -gt "$2" ]; }

# One format at one size, through the daemon: every frame restored, at the
# asked size, with sequence numbers rising at the negotiated rate.
check_format() { # fourcc width height
    local fmt=$1 w=$2 h=$3 dir=/var/tmp/v4l2-$1-$2x$3
    load_vivid
    v4l2-ctl -d /dev/video0 --list-formats | grep -q "'${fmt^^}'" \
        || skip "vivid does not offer ${fmt^^}"
    write_config "$dir.toml" /dev/video0 "$w" "$h" "$fmt"
    # Frames as they come, then a stop (--cycles is the stop test's).
    start_daemon "$dir.toml" "$dir"
    wait_until 150 frames_beyond "$dir" 1 || fail "fewer than 2 frames within 150 s: $(tail -n 3 "$dir.log")"
    stop_daemon
    cat "$dir.log"
    grep -q "camera opened.*pixel_format: ${fmt^}" "$dir.log" \
        || fail "wiperd did not negotiate ${fmt^^}: $(grep 'camera opened' "$dir.log")"
    grep -q "width: $w, height: $h" "$dir.log" \
        || fail "wiperd did not get ${w}x$h: $(grep 'camera opened' "$dir.log")"
    local fps n
    fps=$(sed -n 's/.*camera opened.*fps: \([0-9.]*\).*/\1/p' "$dir.log" | head -n 1)
    n=$(frame_count "$dir")
    [ "$n" -ge 2 ] || fail "only $n frames in frames.jsonl"
    [ "$(grep -c '"restored":true' "$dir/frames.jsonl")" -eq "$n" ] \
        || fail "not every frame was restored: $(grep -v '"restored":true' "$dir/frames.jsonl" | head -n 1)"
    local f size
    for f in $(json_strings "$dir" file); do
        size=$(png_size "$dir/$f")
        [ "$size" = "${w}x$h" ] || fail "$f is $size, not ${w}x$h"
    done
    # Sequence numbers rise strictly; vivid counts them from its clock, so
    # over the run they advance at the frame rate against the capture times.
    json_numbers "$dir" sequence | awk 'NR > 1 && $1 <= prev { bad = 1 } { prev = $1 } END { exit bad }' \
        || fail "sequence numbers do not rise: $(json_numbers "$dir" sequence | tr '\n' ' ')"
    local seq0 seq1 t0 t1
    seq0=$(json_numbers "$dir" sequence | head -n 1); seq1=$(json_numbers "$dir" sequence | tail -n 1)
    t0=$(epoch "$(json_strings "$dir" time | head -n 1)"); t1=$(epoch "$(json_strings "$dir" time | tail -n 1)")
    echo "fps $fps; sequence $seq0..$seq1 over $t0..$t1"
    awk -v s0="$seq0" -v s1="$seq1" -v t0="$t0" -v t1="$t1" -v fps="$fps" 'BEGIN {
        if (t1 <= t0) exit 1
        rate = (s1 - s0) / (t1 - t0)
        printf "measured %.2f frames/s against %.2f negotiated\n", rate, fps
        exit !(rate > 0.8 * fps && rate < 1.25 * fps) }' \
        || fail "sequence numbers advance at $(awk -v s0="$seq0" -v s1="$seq1" -v t0="$t0" -v t1="$t1" 'BEGIN { printf "%.2f", (s1 - s0) / (t1 - t0) }') frames/s of capture time, not the negotiated $fps"
}

TESTS+=(v4l2.yuyv-640x480 v4l2.yuyv-1280x720 v4l2.rgb3-640x480 v4l2.rgb3-1280x720 v4l2.mjpg-640x480)
t_v4l2_yuyv_640x480() { check_format yuyv 640 480; }
t_v4l2_yuyv_1280x720() { check_format yuyv 1280 720; }
t_v4l2_rgb3_640x480() { check_format rgb3 640 480; }
t_v4l2_rgb3_1280x720() { check_format rgb3 1280 720; }
t_v4l2_mjpg_640x480() { check_format mjpg 640 480; }

# Error injection: each runs the daemon, injects, and expects camera_lost,
# no hang, and frames again once the driver allows it.
inject_run() { # name -> starts the daemon on video0 and waits for frames
    load_vivid
    local dir=/var/tmp/inject-$1
    write_config "$dir.toml" /dev/video0 $SMALL yuyv
    start_daemon "$dir.toml" "$dir"
    wait_until 60 frames_beyond "$dir" 1 || fail "no frames within 60 s: $(tail -n 5 "$dir.log")"
    INJECT_DIR=$dir
}

TESTS+=(v4l2.disconnect v4l2.buffer-error v4l2.stalled-stream)
# After an injection at $1's daemon: camera_lost within $2 s, the daemon
# alive, then (after $3, a command that lets the driver deliver again)
# camera_found and new frames.
expect_lost_then_found() { # dir seconds what [command...]
    local dir=$1 within=$2 what=$3 before; shift 3
    wait_until "$within" log_has "$dir" camera_lost || fail "no camera_lost within $within s of $what"
    daemon_alive "$dir"
    [ "$#" -gt 0 ] && "$@"
    wait_until 60 log_has "$dir" camera_found || fail "no camera_found within 60 s after $what"
    before=$(frame_count "$dir")
    wait_until 60 frames_beyond "$dir" "$before" || fail "no new frames within 60 s of camera_found after $what"
    stop_daemon
    cat "$dir.log"
}

t_v4l2_disconnect() {
    inject_run disconnect
    v4l2-ctl -d /dev/video0 -c disconnect=1 || fail "v4l2-ctl could not press vivid's disconnect"
    # vivid reconnects once every handle is closed: the daemon's reopen
    # must then find it again.
    expect_lost_then_found "$INJECT_DIR" 15 "vivid's disconnect"
}

t_v4l2_buffer_error() {
    inject_run buffer-error
    local dir=$INJECT_DIR before
    before=$(frame_count "$dir")
    # Every buffer marked V4L2_BUF_FLAG_ERROR for a while, then clean ones.
    local i
    for i in 1 2 3 4 5 6 7 8 9 10; do
        v4l2-ctl -d /dev/video0 -c inject_v4l2_buf_flag_error=1 || fail "v4l2-ctl could not inject V4L2_BUF_FLAG_ERROR"
        sleep 0.1
    done
    daemon_alive "$dir"
    wait_until 60 frames_beyond "$dir" $((before + 2)) || fail "no frames after corrupt buffers: $(tail -n 5 "$dir.log")"
    stop_daemon
    cat "$dir.log"
}

t_v4l2_stalled_stream() {
    inject_run stalled
    # vivid drops every buffer: the stream stalls with the device open
    # (camera.timeout_ms is 2 s); then it flows again.
    v4l2-ctl -d /dev/video0 -c percentage_of_dropped_buffers=100 || fail "v4l2-ctl could not set percentage_of_dropped_buffers"
    expect_lost_then_found "$INJECT_DIR" 20 "a stalled stream" \
        sh -c 'sleep 3; v4l2-ctl -d /dev/video0 -c percentage_of_dropped_buffers=0'
}
