//! `wiperd ptz` against `wiperd simulate-ptz` end to end (the drivers
//! themselves are tested in the HAL's own tests, hal/tests/).

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub(crate) struct SimProcess {
    child: Child,
    pub(crate) path: String,
}
impl SimProcess {
    /// `wiperd simulate-ptz ARGS`, once it printed the unit's tty path or
    /// URL.
    pub(crate) fn start(args: &[&str]) -> SimProcess {
        let mut child = Command::new(env!("CARGO_BIN_EXE_wiperd"))
            .arg("simulate-ptz")
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let path = line.trim().to_string();
        assert!(
            path.starts_with("/dev/") || path.contains("://"),
            "simulate-ptz printed {line:?}"
        );
        SimProcess { child, path }
    }

    /// SIGTERM, and the exit status it led to.
    pub(crate) fn terminate(mut self) -> std::process::ExitStatus {
        // SAFETY: kill(2) on our own child's pid; no memory is touched.
        let rc = unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
        assert_eq!(rc, 0);
        let deadline = Instant::now() + Duration::from_secs(3);
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return status;
            }
            assert!(Instant::now() < deadline, "simulate-ptz ignored SIGTERM");
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}
impl Drop for SimProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
fn wiperd_ptz(sim: &SimProcess, args: &[&str]) -> (i32, String, String) {
    let with_speed: Vec<&str> = ["--speed", "400"].iter().chain(args).copied().collect();
    wiperd_ptz_as_given(sim, &with_speed)
}
/// `wiperd ptz` with only the port and reply timeout set.
fn wiperd_ptz_as_given(sim: &SimProcess, args: &[&str]) -> (i32, String, String) {
    let start = Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_wiperd"))
        .args(["ptz", "--ptz", &sim.path, "--reply-timeout-ms", "300"])
        .args(args)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(
        start.elapsed() < Duration::from_secs(5),
        "wiperd ptz took {:?}",
        start.elapsed()
    );
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}
#[test]
fn wiperd_ptz_drives_simulated_units_end_to_end() {
    let cases: [(&[&str], &[&str]); 2] = [
        (
            &["--protocol", "pelco-d", "--speed", "400"],
            &["--protocol", "pelco-d", "--position-feedback"],
        ),
        (
            &[
                "--protocol",
                "visca",
                "--speed",
                "400",
                "--units-per-degree",
                "100",
            ],
            &["--protocol", "visca", "--units-per-degree", "100"],
        ),
    ];
    for (sim_args, ptz_args) in cases {
        let sim = SimProcess::start(sim_args);
        let run = |command: &[&str]| {
            let args: Vec<&str> = ptz_args.iter().chain(command).copied().collect();
            wiperd_ptz(&sim, &args)
        };
        assert_eq!(run(&["position"]), (0, "pan 0.00\n".into(), String::new()));
        assert_eq!(run(&["goto", "5"]), (0, "pan 5.00\n".into(), String::new()));
        assert_eq!(run(&["move", "-7.25"]).1, "pan -2.25\n");
        assert_eq!(run(&["position"]).1, "pan -2.25\n");
        assert_eq!(run(&["stop"]).1, "pan -2.25\n");
        assert_eq!(run(&["home"]).1, "pan 0.00\n");
        let (code, _, stderr) = run(&["goto", "nowhere"]);
        assert_eq!(code, 2, "clap rejects a non-number: {stderr}");
        assert!(sim.terminate().success());
    }
}
#[test]
fn wiperd_ptz_without_feedback_says_what_it_shows() {
    let sim = SimProcess::start(&[
        "--protocol",
        "pelco-d",
        "--speed",
        "400",
        "--no-position-feedback",
    ]);
    let (code, stdout, stderr) = wiperd_ptz(&sim, &["goto", "5"]);
    assert_eq!(code, 0, "{stderr}");
    assert_eq!(stdout, "pan 5.00\n");
    assert!(stderr.contains("commanded angle"), "{stderr}");
    let (code, stdout, stderr) = wiperd_ptz(&sim, &["position"]);
    assert_eq!(code, 0, "{stderr}");
    assert_eq!(stdout, "pan unknown\n");
    assert!(stderr.contains("does not report"), "{stderr}");
}
#[test]
fn wiperd_ptz_fails_in_one_line_on_device_errors() {
    for (protocol, fault, code, words) in [
        ("visca", "silent", 69, "did not reply"),
        ("pelco-d", "silent", 69, "did not answer"),
        ("visca", "error-reply", 1, "not executable"),
    ] {
        let sim = SimProcess::start(&["--protocol", protocol, "--fault", fault]);
        let mut args = vec!["--protocol", protocol, "goto", "5"];
        if protocol == "pelco-d" {
            args.insert(0, "--position-feedback");
        }
        let (got, stdout, stderr) = wiperd_ptz(&sim, &args);
        assert_eq!(got, code, "{protocol} {fault}: {stderr}");
        assert_eq!(stdout, "");
        assert_eq!(stderr.lines().count(), 1, "{stderr}");
        assert!(stderr.starts_with("wiperd: ptz /dev/"), "{stderr}");
        assert!(stderr.contains(words), "{stderr}");
    }
    // No such port at all.
    let out = Command::new(env!("CARGO_BIN_EXE_wiperd"))
        .args(["ptz", "--ptz", "/dev/no-such-wiperd-port", "position"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(69));
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot open serial port"));
}
#[test]
fn wiperd_ptz_refuses_garbage_targets_and_speeds() {
    // Issue 14 #7 and #4: these used to move to -64°, -80°, do nothing, or
    // wait for ever.
    let sim = SimProcess::start(&["--protocol", "pelco-d", "--speed", "400"]);
    for args in [
        &["--position-feedback", "goto", "1e308"][..],
        &["--position-feedback", "goto", "1e18"],
        &["--position-feedback", "goto", "400"],
        &["--position-feedback", "move", "1e308"],
        &["goto", "5", "move", "1e308"][2..],
    ] {
        let (code, stdout, stderr) = wiperd_ptz(&sim, args);
        assert_eq!(code, 64, "{args:?}: {stdout}{stderr}");
        assert!(stderr.contains("within ±360"), "{args:?}: {stderr}");
        assert!(stderr.len() < 200, "numbers are shown short: {stderr}");
        assert_eq!(stdout, "");
    }
    let (code, _, stderr) = wiperd_ptz(&sim, &["--position-feedback", "goto", "1e308"]);
    assert_eq!(code, 64);
    assert!(stderr.contains("got 1e308"), "{stderr}");
    let (code, _, stderr) = wiperd_ptz_as_given(&sim, &["--speed", "1e-9", "goto", "5"]);
    assert_eq!(code, 64, "{stderr}");
    assert!(
        stderr.contains("speed_deg_s") && stderr.contains("got 1e-9"),
        "{stderr}"
    );
    // Nothing moved.
    assert_eq!(
        wiperd_ptz(&sim, &["--position-feedback", "position"]).1,
        "pan 0.00\n"
    );
    assert!(sim.terminate().success());
}
#[test]
fn wiperd_ptz_slow_speed_without_feedback_is_refused_not_waited_out() {
    // Issue 14 #4: `goto 5 --speed 1` on a dome that does not report used
    // to wait 180 s (a half turn at 1°/s from an unknown start).
    let sim = SimProcess::start(&["--protocol", "pelco-d", "--no-position-feedback"]);
    let (code, stdout, stderr) = wiperd_ptz_as_given(&sim, &["--speed", "1", "goto", "5"]);
    // EX_USAGE: the settings ask for the impossible; waiting cannot help.
    assert_eq!(code, 64, "{stdout}{stderr}");
    assert!(
        stderr.contains("needs 180.10 s to settle, more than the 60000 ms allowed"),
        "{stderr}"
    );
    assert!(sim.terminate().success());
}
#[test]
fn wiperd_ptz_position_asks_a_pelco_dome_even_without_the_flag() {
    // A wiring check: the dome is asked, and says where it is.
    let sim = SimProcess::start(&["--protocol", "pelco-d", "--start", "12.5"]);
    let (code, stdout, stderr) = wiperd_ptz(&sim, &["position"]);
    assert_eq!((code, stdout.as_str()), (0, "pan 12.50\n"), "{stderr}");
    assert!(sim.terminate().success());
    // Nothing answers: said plainly.
    let sim = SimProcess::start(&["--protocol", "pelco-d", "--no-position-feedback"]);
    let (code, stdout, stderr) = wiperd_ptz(&sim, &["position"]);
    assert_eq!((code, stdout.as_str()), (0, "pan unknown\n"), "{stderr}");
    assert!(
        stderr.contains("nothing answered a position query"),
        "{stderr}"
    );
    assert!(sim.terminate().success());
}
