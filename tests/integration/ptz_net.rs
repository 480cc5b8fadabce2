//! `wiperd ptz` against `wiperd simulate-ptz` on the network transports,
//! the issue's demo, the daemon over a simulated network unit, and a
//! published client (the `visca-over-ip` Python package) against wiperd's
//! simulated VISCA-over-IP camera.

use crate::ptz::SimProcess;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

const WIPERD: &str = env!("CARGO_BIN_EXE_wiperd");

/// `wiperd ptz --ptz URL ARGS`: exit code, stdout, stderr.
fn ptz(url: &str, args: &[&str]) -> (i32, String, String) {
    let out = Command::new(WIPERD)
        .args(["ptz", "--ptz", url, "--reply-timeout-ms", "300"])
        .args(args)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A fast simulated unit with exact readings on a free loopback port.
fn fast_network_unit(protocol: &str, extra: &[&str]) -> SimProcess {
    let mut args = vec![
        "--protocol",
        protocol,
        "--listen",
        "127.0.0.1:0",
        "--speed",
        "400",
        "--units-per-degree",
        "100",
    ];
    args.extend(extra);
    SimProcess::start(&args)
}

#[test]
fn the_issues_demo_visca_ip_goto_5_prints_pan_5() {
    // As in the issue: `simulate-ptz --protocol visca-ip`, then `wiperd ptz`
    // at the URL it printed (Sony's port, on 127.0.0.2).
    // With nothing given, both sides take the network cameras' 14.4
    // counts per degree, where 5° is a whole 72 counts.
    let sim = SimProcess::start(&["--protocol", "visca-ip"]);
    assert_eq!(sim.path, "visca-ip://127.0.0.2:52381");
    assert_eq!(
        ptz(&sim.path, &["goto", "5"]),
        (0, "pan 5.00\n".into(), String::new())
    );
    assert_eq!(
        ptz(&sim.path, &["position"]),
        (0, "pan 5.00\n".into(), String::new())
    );
    assert!(sim.terminate().success());
    // A camera of another table, told on both sides: the EVI-D70's 13.3
    // counts per degree, whose whole counts put 5° at 5.02°.
    let sim = SimProcess::start(&["--protocol", "visca-ip", "--units-per-degree", "13.335"]);
    assert_eq!(
        ptz(&sim.path, &["--model", "evi-d70", "goto", "5"]),
        (0, "pan 5.02\n".into(), String::new())
    );
    assert!(sim.terminate().success());
}

#[test]
fn wiperd_ptz_drives_every_network_transport() {
    for protocol in ["visca-tcp", "visca-udp", "pelco-d-tcp", "visca-ip"] {
        let sim = fast_network_unit(protocol, &[]);
        assert!(
            sim.path.starts_with(&format!("{protocol}://127.0.0.1:")),
            "{}",
            sim.path
        );
        let mut args = vec!["--speed", "400"];
        if protocol.starts_with("visca") {
            args.extend(["--units-per-degree", "100"]);
        } else {
            args.push("--position-feedback");
        }
        let run = |command: &[&str]| {
            let all: Vec<&str> = args.iter().chain(command).copied().collect();
            ptz(&sim.path, &all)
        };
        assert_eq!(
            run(&["position"]),
            (0, "pan 0.00\n".into(), String::new()),
            "{protocol}"
        );
        assert_eq!(run(&["goto", "5"]).1, "pan 5.00\n", "{protocol}");
        assert_eq!(run(&["move", "-7.25"]).1, "pan -2.25\n", "{protocol}");
        assert_eq!(run(&["home"]).1, "pan 0.00\n", "{protocol}");
        // The scheme sets the protocol: an agreeing --protocol is fine.
        let agreeing = if protocol.starts_with("visca") {
            "visca"
        } else {
            "pelco-d"
        };
        let mut with_protocol = vec!["--protocol", agreeing];
        with_protocol.extend(["goto", "1"]);
        assert_eq!(run(&with_protocol).1, "pan 1.00\n", "{protocol}");
        assert!(sim.terminate().success());
    }
}

#[test]
fn a_contradicting_protocol_and_a_bad_url_are_refused_in_one_line() {
    let (code, stdout, stderr) = ptz(
        "visca-ip://127.0.0.1",
        &["--protocol", "pelco-d", "position"],
    );
    assert_eq!((code, stdout.as_str()), (64, ""), "{stderr}");
    assert_eq!(stderr.lines().count(), 1, "{stderr}");
    assert!(
        stderr.contains(
            "visca-ip://127.0.0.1:52381 speaks visca, but the protocol is set to pelco-d"
        ),
        "{stderr}"
    );
    let (code, _, stderr) = ptz("visca-tcp://127.0.0.1", &["position"]);
    assert_eq!(code, 64, "{stderr}");
    assert!(stderr.contains("has no standard port"), "{stderr}");
    // Nothing listens: said plainly, as unavailable.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let (code, _, stderr) = ptz(&format!("pelco-d-tcp://127.0.0.1:{port}"), &["position"]);
    assert_eq!(code, 69, "{stderr}");
    assert_eq!(stderr.lines().count(), 1, "{stderr}");
    assert!(stderr.contains("connecting to"), "{stderr}");
}

#[test]
fn simulate_ptz_refuses_options_that_do_not_fit() {
    for (args, words) in [
        (&["--protocol", "visca-tcp", "--loss", "0.1"][..], "UDP"),
        (
            &["--protocol", "visca", "--listen", "127.0.0.1:0"],
            "network units",
        ),
        (&["--protocol", "visca-ip", "--loss", "2"], "from 0 to 1"),
        (
            &["--protocol", "visca-ip", "--listen", "10.1.2.3:52381"],
            "loopback",
        ),
    ] {
        let out = Command::new(WIPERD)
            .arg("simulate-ptz")
            .args(args)
            .stdin(Stdio::null())
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(64), "{args:?}: {stderr}");
        assert!(stderr.contains(words), "{args:?}: {stderr}");
        assert_eq!(stderr.lines().count(), 1, "{stderr}");
    }
}

#[test]
fn wiperd_ptz_rides_out_lost_and_doubled_datagrams() {
    let sim = fast_network_unit("visca-ip", &["--loss", "0.1", "--duplicate", "0.1"]);
    let mut ok = 0;
    for target in 1..=10 {
        let target = target.to_string();
        let (code, stdout, stderr) = ptz(
            &sim.path,
            &[
                "--speed",
                "400",
                "--units-per-degree",
                "100",
                "--move-timeout-ms",
                "500",
                "goto",
                &target,
            ],
        );
        if code == 0 {
            ok += 1;
            assert_eq!(stdout, format!("pan {target}.00\n"), "{stderr}");
        } else {
            assert_eq!(code, 69, "a timeout: {stderr}");
            assert_eq!(stderr.lines().count(), 1, "{stderr}");
        }
    }
    assert!(ok >= 5, "{ok} of 10 moves completed");
    assert!(sim.terminate().success());
}

#[test]
fn the_daemon_runs_over_a_simulated_network_unit() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let result = Command::new(WIPERD)
        .args([
            "--simulate",
            "--ptz-protocol",
            "visca-ip",
            "--cycles",
            "2",
            "--output",
        ])
        .arg(&out)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert!(
        result.status.success(),
        "exit {:?}: {stderr}",
        result.status
    );
    let records = std::fs::read_to_string(out.join("frames.jsonl")).unwrap();
    let restored = records
        .lines()
        .filter(|l| l.contains("\"restored\":true"))
        .count();
    assert!(restored >= 2, "{restored} restored frames: {records}");
    // Without --simulate the option is refused.
    let result = Command::new(WIPERD)
        .args([
            "--ptz-protocol",
            "visca-ip",
            "--ptz",
            "/dev/null",
            "--device",
            "/dev/null",
        ])
        .output()
        .unwrap();
    assert_eq!(result.status.code(), Some(64));
    assert!(String::from_utf8_lossy(&result.stderr).contains("--simulate"));
}

/// The published client, pinned.
const VISCA_OVER_IP: &str = "visca-over-ip==0.5.2";

/// A virtual environment under target/ with the client installed; built
/// once, reused after. PyPI unreachable is a failure, not a skip.
fn python_with_client() -> PathBuf {
    let venv = Path::new(env!("CARGO_TARGET_TMPDIR")).join("visca-over-ip-0.5.2");
    let python = venv.join("bin/python");
    let has_client = |python: &Path| {
        Command::new(python)
            .args(["-c", "import visca_over_ip"])
            .output()
            .is_ok_and(|o| o.status.success())
    };
    if has_client(&python) {
        return python;
    }
    let made = Command::new("python3")
        .args(["-m", "venv", "--clear"])
        .arg(&venv)
        .output()
        .unwrap_or_else(|e| {
            panic!("python3 is missing ({e}); run deploy/build-deps.sh, which installs python3 and python3-venv")
        });
    assert!(
        made.status.success(),
        "python3 -m venv failed: {}; run deploy/build-deps.sh (python3-venv)",
        String::from_utf8_lossy(&made.stderr).trim()
    );
    let pip = Command::new(venv.join("bin/pip"))
        .args([
            "install",
            "--disable-pip-version-check",
            "--quiet",
            VISCA_OVER_IP,
        ])
        .output()
        .unwrap();
    assert!(
        pip.status.success(),
        "cannot install {VISCA_OVER_IP} from PyPI (this test needs the registry): {}",
        String::from_utf8_lossy(&pip.stderr).trim()
    );
    assert!(
        has_client(&python),
        "{VISCA_OVER_IP} installed but does not import"
    );
    python
}

/// Pans with the package's absolute move and reads the position back with
/// its inquiry, as its own users do.
const CLIENT_SCRIPT: &str = r#"
import sys, time
from visca_over_ip import Camera
host, port, target = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
cam = Camera(host, port)
cam.pantilt(24, 20, target, 0)
deadline = time.time() + 5
while True:
    pan, tilt = cam.get_pantilt_position()
    if pan == target or time.time() > deadline:
        break
    time.sleep(0.05)
print(pan, tilt)
cam.close_connection()
"#;

#[test]
fn the_visca_over_ip_python_client_pans_the_simulated_camera() {
    let python = python_with_client();
    // 127.0.0.2: the client binds its inquiry socket to the camera's port
    // on every local address.
    let sim = SimProcess::start(&[
        "--protocol",
        "visca-ip",
        "--listen",
        "127.0.0.2:0",
        "--units-per-degree",
        "100",
        "--speed",
        "400",
    ]);
    let authority = sim.path.strip_prefix("visca-ip://").unwrap();
    let (host, port) = authority.rsplit_once(':').unwrap();
    assert_eq!(host, "127.0.0.2");
    let out = Command::new(&python)
        .args(["-c", CLIENT_SCRIPT, host, port, "-750"])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "the client failed: {stderr}");
    assert_eq!(String::from_utf8_lossy(&out.stdout), "-750 0\n", "{stderr}");
    // Our driver reads the same place: -750 counts at 100 per degree.
    assert_eq!(
        ptz(&sim.path, &["--units-per-degree", "100", "position"]),
        (0, "pan -7.50\n".into(), String::new())
    );
    assert!(sim.terminate().success());
}
