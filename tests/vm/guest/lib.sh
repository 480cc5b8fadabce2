# Helpers for the guest's tests (sourced by suite.sh).
# A test is a shell function `t_NAME`; it passes by returning 0 and fails
# by calling `fail MESSAGE` (or returning non-zero); `skip MESSAGE` skips.
HOST=/mnt/host
RESULTS=$HOST/results
WIPERD=/usr/local/bin/wiperd
ONLY=$(cat "$HOST/only" 2>/dev/null || true)

note() { echo "vmtest: $*" >/dev/console; }
# One line a result, whatever the message holds.
record() {
    local line
    line=$(printf '%s' "$*" | tr '\n' '|')
    echo "$line" >>"$RESULTS/results.txt"
    sync
    note "$line"
}

# Inside a test: report and leave it (the test runs in a subshell).
fail() { echo "$*" >"$T_OUT/why"; exit 1; }
skip() { echo "$*" >"$T_OUT/skip"; exit 0; }
expect() { # description command... : fail with the description unless it succeeds
    local what=$1; shift
    "$@" || fail "$what"
}

run_test() { # name
    local name=$1 started rc
    if [ -n "$ONLY" ] && ! [[ $name =~ $ONLY ]]; then return 0; fi
    T_OUT=$(mktemp -d)
    export T_OUT
    started=$(date +%s)
    note "running $name"
    # Every test gets a hard limit, so that one hang cannot eat the run.
    ( set -u; "t_${name//[.-]/_}" ) >"$T_OUT/log" 2>&1 &
    local pid=$!
    local limit=${T_LIMIT:-180}
    local deadline=$((started + limit))
    while kill -0 "$pid" 2>/dev/null; do
        if [ "$(date +%s)" -ge "$deadline" ]; then
            pkill -KILL -P "$pid" 2>/dev/null || true
            kill -KILL "$pid" 2>/dev/null || true
            echo "did not finish within $limit s (hung?)" >"$T_OUT/why"
            break
        fi
        sleep 0.2
    done
    wait "$pid" 2>/dev/null && rc=0 || rc=$?
    reap_daemons
    local took=$(($(date +%s) - started))
    if [ -f "$T_OUT/skip" ]; then
        record "skip $name: $(cat "$T_OUT/skip")"
    elif [ "$rc" -eq 0 ] && [ ! -f "$T_OUT/why" ]; then
        record "ok $name (${took} s)"
    else
        local why="exit $rc"
        [ -f "$T_OUT/why" ] && why=$(cat "$T_OUT/why")
        record "FAIL $name: $why"
    fi
    cp "$T_OUT/log" "$RESULTS/$name.log"
    rm -rf "$T_OUT"
}

# Waits until a command succeeds, at most $1 seconds.
wait_until() {
    local deadline=$(($(date +%s) + $1)); shift
    until "$@"; do
        [ "$(date +%s)" -lt "$deadline" ] || return 1
        sleep 0.2
    done
}

# Daemons a test started and left behind (it failed midway): stopped, so
# that the next test finds the camera and the ports free; their logs' tails
# go to the test's log.
reap_daemons() {
    [ -f "$T_OUT/daemons" ] || return 0
    local pid log n
    while read -r pid log; do
        if kill -0 "$pid" 2>/dev/null; then
            kill -TERM "$pid" 2>/dev/null
            n=0
            while kill -0 "$pid" 2>/dev/null && [ "$n" -lt 50 ]; do sleep 0.2; n=$((n + 1)); done
            kill -KILL "$pid" 2>/dev/null || true
        fi
        { echo "---- $log (last 40 lines)"; tail -n 40 "$log"; } >>"$T_OUT/log"
    done <"$T_OUT/daemons"
}
