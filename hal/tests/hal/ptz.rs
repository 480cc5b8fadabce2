//! The real Pelco-D and VISCA drivers against simulated units over real
//! ptys, faults included.

use std::time::{Duration, Instant};
use wiperd_hal::ptz::{PanDriver, Protocol, PtzSettings, open_pan};
use wiperd_hal::sim::ptz::{Fault, SimPtz, SimPtzOptions};
use wiperd_hal::{ErrorKind, MoveEvidence, PanAxis};

/// Fast units and short timeouts keep the whole module to a few seconds.
const SIM_SPEED: f64 = 400.0;
const REPLY_TIMEOUT_MS: u64 = 150;

fn sim(protocol: Protocol) -> SimPtzOptions {
    SimPtzOptions {
        protocol,
        speed_deg_s: SIM_SPEED,
        slow_completion_ms: 600,
        ..Default::default()
    }
}

fn settings(protocol: Protocol) -> PtzSettings {
    PtzSettings {
        protocol,
        speed_deg_s: SIM_SPEED,
        position_feedback: protocol == Protocol::PelcoD,
        reply_timeout_ms: REPLY_TIMEOUT_MS,
        move_timeout_ms: 2000,
        settle_ms: 0,
        ..Default::default()
    }
}

fn open(sim: &SimPtz, settings: &PtzSettings) -> Result<PanDriver, wiperd_hal::Error> {
    open_pan(sim.tty_path().to_str().unwrap(), settings)
}

fn assert_near(got: f64, want: f64, tolerance: f64) {
    assert!(
        (got - want).abs() <= tolerance,
        "got {got}, want {want} ± {tolerance}"
    );
}

/// One VISCA count at the default counts per degree.
fn visca_step() -> f64 {
    1.0 / wiperd_hal::visca::DEFAULT_UNITS_PER_DEGREE
}

fn tolerance(protocol: Protocol) -> f64 {
    match protocol {
        Protocol::PelcoD => 0.011,
        Protocol::Visca => visca_step(),
    }
}

fn expect_err<T: std::fmt::Debug>(
    result: Result<T, wiperd_hal::Error>,
    kind: ErrorKind,
) -> wiperd_hal::Error {
    let e = result.expect_err("expected an error");
    assert_eq!(e.kind(), kind, "{e}");
    assert!(!e.to_string().contains('\n'));
    e
}

/// goto, move, stop, home and position, with the evidence each protocol
/// gives, checked against the simulated unit's physical angle.
fn exercise_basic_moves(protocol: Protocol, evidence: MoveEvidence) {
    let unit = SimPtz::spawn(SimPtzOptions {
        start_deg: 3.0,
        ..sim(protocol)
    })
    .unwrap();
    let mut pan = open(&unit, &settings(protocol)).unwrap();
    let tol = tolerance(protocol);
    assert_near(pan.position().unwrap().unwrap(), 3.0, tol);

    pan.move_to(10.0).unwrap();
    let done = pan.wait_done(Duration::from_secs(2)).unwrap();
    assert_eq!(done.evidence, evidence);
    assert_near(done.position_deg.unwrap(), 10.0, tol);
    assert_near(unit.pan_deg(), 10.0, tol);

    pan.move_by(-25.0).unwrap();
    let done = pan.wait_done(Duration::from_secs(2)).unwrap();
    assert_near(done.position_deg.unwrap(), -15.0, 2.0 * tol);
    assert_near(unit.pan_deg(), -15.0, 2.0 * tol);

    // Stop part-way through a 150° move (0.375 s at 400°/s).
    pan.move_to(135.0).unwrap();
    std::thread::sleep(Duration::from_millis(100));
    pan.stop().unwrap();
    let stopped_at = pan.position().unwrap().unwrap();
    assert!(
        stopped_at > -15.0 && stopped_at < 135.0,
        "stopped at {stopped_at}"
    );
    std::thread::sleep(Duration::from_millis(100));
    assert_near(unit.pan_deg(), stopped_at, tol);
    let done = pan.wait_done(Duration::from_secs(1)).unwrap();
    assert_near(done.position_deg.unwrap(), stopped_at, tol);

    pan.home().unwrap();
    let done = pan.wait_done(Duration::from_secs(2)).unwrap();
    assert_near(done.position_deg.unwrap(), 0.0, tol);
    assert_near(unit.pan_deg(), 0.0, tol);
    assert!(unit.commands_received() >= 8, "{:?}", unit.command_log());
}

#[test]
fn pelco_d_with_position_feedback_moves_and_reports() {
    exercise_basic_moves(Protocol::PelcoD, MoveEvidence::PositionFeedback);
}

#[test]
fn visca_moves_and_reports_with_completion() {
    exercise_basic_moves(Protocol::Visca, MoveEvidence::Completion);
}

#[test]
fn pelco_d_crosses_the_back_the_short_way() {
    let unit = SimPtz::spawn(SimPtzOptions {
        start_deg: 170.0,
        ..sim(Protocol::PelcoD)
    })
    .unwrap();
    let source = unit.pan_source();
    let mut pan = open(&unit, &settings(Protocol::PelcoD)).unwrap();
    let t0 = wiperd_hal::Timestamp::now();
    pan.move_to(-170.0).unwrap();
    let done = pan.wait_done(Duration::from_secs(2)).unwrap();
    let t1 = wiperd_hal::Timestamp::now();
    assert_near(done.position_deg.unwrap(), -170.0, 0.011);
    // The unit's path, read back from the simulator: 20° over the back,
    // never through the front (340° the long way would pass 0°).
    let path: Vec<f64> = (0..)
        .map(|k| t0 + Duration::from_millis(2 * k))
        .take_while(|&t| t <= t1)
        .map(|t| source.pan_deg_at(t))
        .collect();
    assert!(path.len() > 1);
    assert!(
        path.iter().all(|deg| deg.abs() >= 170.0 - 0.011),
        "{path:?}"
    );
    let log = unit.command_log();
    // -170° is 190.00° on the dome's 0..360 scale.
    assert!(
        log.contains(&"SetPanPosition { hundredths: 19000 }".to_string()),
        "{log:?}"
    );
}

#[test]
fn pelco_d_without_feedback_waits_a_settle_time() {
    let unit = SimPtz::spawn(SimPtzOptions {
        position_feedback: false,
        ..sim(Protocol::PelcoD)
    })
    .unwrap();
    let s = PtzSettings {
        position_feedback: false,
        settle_ms: 20,
        ..settings(Protocol::PelcoD)
    };
    let mut pan = open(&unit, &s).unwrap();
    assert_eq!(pan.position().unwrap(), None);
    // Where a relative move starts is unknown until a goto.
    let e = expect_err(pan.move_by(5.0), ErrorKind::InvalidInput);
    assert!(e.to_string().contains("goto"), "{e}");

    pan.move_to(20.0).unwrap();
    let start = Instant::now();
    let done = pan.wait_done(Duration::from_secs(2)).unwrap();
    // Unknown start: settle for the worst case, 180° at 400°/s + 20 ms.
    assert!(
        start.elapsed() >= Duration::from_millis(450),
        "{:?}",
        start.elapsed()
    );
    assert_eq!(done.evidence, MoveEvidence::SettleTime);
    assert_eq!(done.position_deg, None);
    assert_near(unit.pan_deg(), 20.0, 0.011);
    assert_eq!(pan.commanded_deg(), Some(20.0));

    // Known start now: 40° takes 100 ms + 20 ms, which a wait of 150 ms
    // allows; the worst case (470 ms) would not fit.
    pan.move_by(-40.0).unwrap();
    let start = Instant::now();
    pan.wait_done(Duration::from_millis(150)).unwrap();
    assert!(start.elapsed() >= Duration::from_millis(115));
    assert_near(unit.pan_deg(), -20.0, 0.011);

    // A settle time longer than allowed is reported as a setting to
    // change, before any sleep: waiting again would not help. The unit is
    // still on its way (180° takes 450 ms).
    pan.move_to(160.0).unwrap();
    let e = expect_err(
        pan.wait_done(Duration::from_millis(100)),
        ErrorKind::InvalidInput,
    );
    assert!(e.to_string().contains("move_timeout_ms"), "{e}");
}

#[test]
fn silent_units_time_out_naming_the_reply_timeout() {
    for protocol in [Protocol::PelcoD, Protocol::Visca] {
        let unit = SimPtz::spawn(sim(protocol)).unwrap();
        unit.set_fault(Fault::Silent);
        // The exchanges' own tests check the deadline on an injected clock;
        // here: the kind, the words, and the time waited as measured, which
        // is the setting or a little more on a loaded machine.
        let e = expect_err(open(&unit, &settings(protocol)), ErrorKind::Timeout);
        assert!(e.to_string().contains("check wiring"), "{e}");
        assert_waited_the_setting(&e.to_string());

        unit.set_fault(Fault::None);
        let mut pan = open(&unit, &settings(protocol)).unwrap();
        unit.set_fault(Fault::Silent);
        let e = expect_err(pan.position(), ErrorKind::Timeout);
        assert_waited_the_setting(&e.to_string());
    }
}

/// The message says `in N ms` with N the reply timeout (a millisecond less
/// from rounding down), or up to a scheduler's delay beyond it: the time
/// is measured, not the setting echoed.
fn assert_waited_the_setting(message: &str) {
    let n: u64 = message
        .split_once(" ms")
        .and_then(|(before, _)| before.rsplit_once(" in "))
        .and_then(|(_, n)| n.parse().ok())
        .unwrap_or_else(|| panic!("no `in N ms` in: {message}"));
    assert!(
        (REPLY_TIMEOUT_MS - 1..REPLY_TIMEOUT_MS + 250).contains(&n),
        "waited {n} ms, the setting is {REPLY_TIMEOUT_MS} ms: {message}"
    );
}

#[test]
fn garbage_on_the_line_is_skipped() {
    for protocol in [Protocol::PelcoD, Protocol::Visca] {
        let unit = SimPtz::spawn(sim(protocol)).unwrap();
        unit.set_fault(Fault::Garbage);
        let mut pan = open(&unit, &settings(protocol)).unwrap();
        pan.move_to(-30.0).unwrap();
        let done = pan.wait_done(Duration::from_secs(2)).unwrap();
        assert_near(done.position_deg.unwrap(), -30.0, tolerance(protocol));
        assert_near(pan.position().unwrap().unwrap(), -30.0, tolerance(protocol));
    }
}

#[test]
fn bad_checksums_and_corrupt_replies_are_protocol_errors() {
    for protocol in [Protocol::PelcoD, Protocol::Visca] {
        let unit = SimPtz::spawn(sim(protocol)).unwrap();
        let mut pan = open(&unit, &settings(protocol)).unwrap();
        unit.set_fault(Fault::BadChecksum);
        let e = expect_err(pan.position(), ErrorKind::Protocol);
        let expected = match protocol {
            Protocol::PelcoD => "checksum",
            Protocol::Visca => "unrecognised",
        };
        assert!(e.to_string().contains(expected), "{e}");
        // Back to normal, the same driver works again.
        unit.set_fault(Fault::None);
        pan.position().unwrap().unwrap();
    }
}

#[test]
fn replies_for_another_address_are_skipped() {
    for protocol in [Protocol::PelcoD, Protocol::Visca] {
        let unit = SimPtz::spawn(sim(protocol)).unwrap();
        let mut pan = open(&unit, &settings(protocol)).unwrap();
        unit.set_fault(Fault::WrongAddress);
        let e = expect_err(pan.position(), ErrorKind::Timeout);
        assert!(e.to_string().contains("only replies from"), "{e}");
        assert!(e.to_string().contains('2'), "{e}");
    }
}

#[test]
fn visca_error_replies_are_decoded_by_code() {
    let unit = SimPtz::spawn(sim(Protocol::Visca)).unwrap();
    let mut pan = open(&unit, &settings(Protocol::Visca)).unwrap();
    unit.set_fault(Fault::ErrorReply);
    for (code, words) in [
        (0x41, "not executable"),
        (0x03, "buffer full"),
        (0x02, "syntax"),
        (0x01, "message length"),
    ] {
        unit.set_error_code(code);
        let e = expect_err(pan.move_to(12.0), ErrorKind::Rejected);
        assert!(e.to_string().contains(words), "{code:#x}: {e}");
    }
    unit.set_error_code(0x41);
    let e = expect_err(pan.position(), ErrorKind::Rejected);
    assert!(e.to_string().contains("position inquiry"), "{e}");
    unit.set_fault(Fault::None);
    pan.move_to(12.0).unwrap();
    assert_near(
        pan.wait_done(Duration::from_secs(1))
            .unwrap()
            .position_deg
            .unwrap(),
        12.0,
        visca_step(),
    );
}

#[test]
fn pelco_d_dome_that_ignores_commands_times_out() {
    // Pelco-D has no error reply: a refusing dome just does not move.
    let unit = SimPtz::spawn(sim(Protocol::PelcoD)).unwrap();
    let mut pan = open(&unit, &settings(Protocol::PelcoD)).unwrap();
    unit.set_fault(Fault::ErrorReply);
    pan.move_to(45.0).unwrap();
    expect_err(
        pan.wait_done(Duration::from_millis(400)),
        ErrorKind::Timeout,
    );
    assert_near(unit.pan_deg(), 0.0, 1e-9);
}

#[test]
fn slow_completion_needs_a_longer_wait() {
    // VISCA: the camera arrives on time but says so 600 ms late.
    let unit = SimPtz::spawn(sim(Protocol::Visca)).unwrap();
    let mut pan = open(&unit, &settings(Protocol::Visca)).unwrap();
    unit.set_fault(Fault::SlowCompletion);
    pan.move_to(20.0).unwrap();
    let start = Instant::now();
    let e = expect_err(
        pan.wait_done(Duration::from_millis(250)),
        ErrorKind::Timeout,
    );
    assert!(e.to_string().contains("Completion"), "{e}");
    assert_near(unit.pan_deg(), 20.0, visca_step());
    let done = pan.wait_done(Duration::from_secs(2)).unwrap();
    assert!(
        start.elapsed() >= Duration::from_millis(600),
        "{:?}",
        start.elapsed()
    );
    assert_eq!(done.evidence, MoveEvidence::Completion);

    // Pelco-D with feedback: the dome moves at a quarter speed; the
    // position polls see it arrive late.
    let unit = SimPtz::spawn(sim(Protocol::PelcoD)).unwrap();
    let mut pan = open(&unit, &settings(Protocol::PelcoD)).unwrap();
    unit.set_fault(Fault::SlowCompletion);
    pan.move_to(40.0).unwrap(); // 400 ms at 100°/s
    let start = Instant::now();
    let e = expect_err(
        pan.wait_done(Duration::from_millis(150)),
        ErrorKind::Timeout,
    );
    assert!(e.to_string().contains("did not reach"), "{e}");
    let done = pan.wait_done(Duration::from_secs(2)).unwrap();
    assert!(
        start.elapsed() >= Duration::from_millis(350),
        "{:?}",
        start.elapsed()
    );
    assert_near(done.position_deg.unwrap(), 40.0, 0.2);
}

#[test]
fn direction_sign_flips_the_device_axis() {
    for protocol in [Protocol::PelcoD, Protocol::Visca] {
        let mirrored = SimPtz::spawn(SimPtzOptions {
            direction_sign: -1,
            ..sim(protocol)
        })
        .unwrap();
        // Configured right: the paper's angle is the physical one.
        let mut pan = open(
            &mirrored,
            &PtzSettings {
                direction_sign: -1,
                ..settings(protocol)
            },
        )
        .unwrap();
        pan.move_to(15.0).unwrap();
        assert_near(
            pan.wait_done(Duration::from_secs(1))
                .unwrap()
                .position_deg
                .unwrap(),
            15.0,
            tolerance(protocol),
        );
        assert_near(mirrored.pan_deg(), 15.0, tolerance(protocol));
        drop(pan);
        // Configured wrong: the unit turns the other way, and reports the
        // commanded angle, so only the physical angle shows it.
        let mut pan = open(&mirrored, &settings(protocol)).unwrap();
        pan.move_to(10.0).unwrap();
        assert_near(
            pan.wait_done(Duration::from_secs(1))
                .unwrap()
                .position_deg
                .unwrap(),
            10.0,
            tolerance(protocol),
        );
        assert_near(mirrored.pan_deg(), -10.0, tolerance(protocol));
    }
}

#[test]
fn visca_units_per_degree_scale_the_move() {
    // The driver thinks there are twice the counts per degree the camera
    // has: the camera turns twice as far.
    let unit = SimPtz::spawn(SimPtzOptions {
        units_per_degree: 10.0,
        ..sim(Protocol::Visca)
    })
    .unwrap();
    let mut pan = open(
        &unit,
        &PtzSettings {
            units_per_degree: Some(20.0),
            ..settings(Protocol::Visca)
        },
    )
    .unwrap();
    pan.move_to(5.0).unwrap();
    pan.wait_done(Duration::from_secs(1)).unwrap();
    assert_near(unit.pan_deg(), 10.0, 1e-9);
}

#[test]
fn visca_address_must_be_on_the_chain() {
    // A camera third on a chain of three answers at address 3.
    let unit = SimPtz::spawn(SimPtzOptions {
        address: 3,
        ..sim(Protocol::Visca)
    })
    .unwrap();
    let mut pan = open(
        &unit,
        &PtzSettings {
            address: 3,
            ..settings(Protocol::Visca)
        },
    )
    .unwrap();
    pan.move_to(-5.0).unwrap();
    pan.wait_done(Duration::from_secs(1)).unwrap();
    drop(pan);
    // A lone camera has no address 3.
    let lone = SimPtz::spawn(sim(Protocol::Visca)).unwrap();
    let e = expect_err(
        open(
            &lone,
            &PtzSettings {
                address: 3,
                ..settings(Protocol::Visca)
            },
        ),
        ErrorKind::InvalidInput,
    );
    assert!(e.to_string().contains("found 1 camera"), "{e}");
}

#[test]
fn sim_pan_source_ramps_over_time() {
    let unit = SimPtz::spawn(sim(Protocol::Visca)).unwrap();
    let source = unit.pan_source();
    let mut pan = open(&unit, &settings(Protocol::Visca)).unwrap();
    let t0 = wiperd_hal::Timestamp::now();
    pan.move_to(40.0).unwrap(); // 100 ms at 400°/s
    pan.wait_done(Duration::from_secs(1)).unwrap();
    let t1 = wiperd_hal::Timestamp::now();
    assert_near(source.pan_deg_at(t0), 0.0, 1e-9);
    assert_near(source.pan_deg_at(t1), 40.0, visca_step());
    // Half-way in time, part-way in angle.
    let mid = source.pan_deg_at(t0 + Duration::from_millis(60));
    assert!(mid > 0.0 && mid < 40.0, "{mid}");
}

#[test]
fn a_vanished_unit_reads_as_disconnected() {
    for protocol in [Protocol::PelcoD, Protocol::Visca] {
        let unit = SimPtz::spawn(sim(protocol)).unwrap();
        let mut pan = open(&unit, &settings(protocol)).unwrap();
        drop(unit);
        // Disconnected, not a Timeout after waiting for a reply.
        let e = pan.position().expect_err("the pty is gone");
        assert_eq!(e.kind(), ErrorKind::Disconnected, "{protocol}: {e}");
    }
}

#[test]
fn settings_read_from_toml_with_defaults_and_named_errors() {
    let s: PtzSettings =
        toml::from_str("protocol = \"visca\"\naddress = 2\nmodel = \"EVI-D30\"").unwrap();
    assert_eq!(s.protocol, Protocol::Visca);
    assert_eq!(s.address, 2);
    assert_eq!(s.baud, 9600);
    assert_eq!(s.visca_units_per_degree(false), 8.8);
    s.validate().unwrap();
    let e = toml::from_str::<PtzSettings>("protocol = \"pelco-p\"").unwrap_err();
    assert!(e.to_string().contains("pelco-p"), "{e}");
    let e = toml::from_str::<PtzSettings>("adress = 3").unwrap_err();
    assert!(e.to_string().contains("adress"), "{e}");
}
#[test]
fn a_move_that_overruns_its_wait_is_stopped() {
    // Issue 14 #6: the unit turns at 20°/s, but the settings say 1000°/s,
    // so a half turn is given about a second; the unit must not keep
    // turning after the wait gives up.
    for protocol in [Protocol::PelcoD, Protocol::Visca] {
        let unit = SimPtz::spawn(SimPtzOptions {
            speed_deg_s: 20.0,
            ..sim(protocol)
        })
        .unwrap();
        let settings = PtzSettings {
            speed_deg_s: 1000.0,
            move_timeout_ms: 300,
            ..settings(protocol)
        };
        let mut pan = open(&unit, &settings).unwrap();
        pan.move_to(180.0).unwrap();
        let wait = pan.move_wait();
        let e = expect_err(pan.wait_done(wait), ErrorKind::Timeout);
        // The simulator reads the stop on its own thread: give it a moment.
        let mut log = unit.command_log();
        for _ in 0..100 {
            if log.iter().any(|c| c.contains("Stop")) {
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
            log = unit.command_log();
        }
        assert!(
            log.iter().any(|c| c.contains("Stop")),
            "{protocol}: {e}; commands: {log:?}"
        );
        let stopped_at = unit.pan_deg();
        assert!(stopped_at < 90.0, "{protocol}: {stopped_at}");
        std::thread::sleep(Duration::from_millis(200));
        assert_eq!(unit.pan_deg(), stopped_at, "{protocol}: still turning");
        // Where it stands is unknown to the driver now.
        assert_eq!(pan.commanded_deg(), None, "{protocol}");
    }
}
