//! The real Pelco-D and VISCA drivers over the network transports, against
//! simulated units on loopback sockets: faults, lost and doubled
//! datagrams, a camera that reboots.

use std::net::SocketAddr;
use std::time::Duration;
use wiperd_hal::ptz::{PanDriver, PtzSettings, open_pan};
use wiperd_hal::sim::ptz::{Fault, SimPtz, SimPtzOptions};
use wiperd_hal::transport::{SCHEMES, Scheme};
use wiperd_hal::{ErrorKind, MoveEvidence, PanAxis};

const SIM_SPEED: f64 = 400.0;
/// Counts per degree of the simulated VISCA cameras: whole hundredths, so
/// readings are exact.
const UNITS_PER_DEGREE: f64 = 100.0;

fn any_port() -> SocketAddr {
    "127.0.0.1:0".parse().unwrap()
}

fn serve(scheme: Scheme) -> SimPtz {
    SimPtz::serve_net(
        SimPtzOptions {
            speed_deg_s: SIM_SPEED,
            units_per_degree: UNITS_PER_DEGREE,
            slow_completion_ms: 600,
            ..SimPtzOptions::default()
        },
        scheme,
        any_port(),
    )
    .unwrap()
}

fn settings(scheme: Scheme) -> PtzSettings {
    PtzSettings {
        protocol: scheme.protocol(),
        speed_deg_s: SIM_SPEED,
        units_per_degree: Some(UNITS_PER_DEGREE),
        position_feedback: true,
        reply_timeout_ms: 200,
        move_timeout_ms: 2000,
        settle_ms: 0,
        ..PtzSettings::default()
    }
}

fn open(unit: &SimPtz, scheme: Scheme) -> Result<PanDriver, wiperd_hal::Error> {
    open_pan(&unit.address(), &settings(scheme))
}

fn assert_near(got: f64, want: f64) {
    assert!((got - want).abs() <= 0.011, "got {got}, want {want}");
}

#[test]
fn every_transport_moves_and_reads_back() {
    for scheme in SCHEMES {
        let unit = serve(scheme);
        assert!(
            unit.address()
                .starts_with(&format!("{scheme}://127.0.0.1:")),
            "{}",
            unit.address()
        );
        let mut pan = open(&unit, scheme).unwrap_or_else(|e| panic!("{scheme}: {e}"));
        assert_near(pan.position().unwrap().unwrap(), 0.0);
        pan.move_to(5.0).unwrap();
        let done = pan.wait_done(pan.move_wait()).unwrap();
        assert_near(done.position_deg.unwrap(), 5.0);
        assert_near(unit.pan_deg(), 5.0);
        let evidence = match scheme.protocol() {
            wiperd_hal::ptz::Protocol::Visca => MoveEvidence::Completion,
            wiperd_hal::ptz::Protocol::PelcoD => MoveEvidence::PositionFeedback,
        };
        assert_eq!(done.evidence, evidence, "{scheme}");
        pan.move_by(-7.25).unwrap();
        let done = pan.wait_done(pan.move_wait()).unwrap();
        assert_near(done.position_deg.unwrap(), -2.25);
        pan.home().unwrap();
        pan.wait_done(pan.move_wait()).unwrap();
        assert_near(unit.pan_deg(), 0.0);
        pan.stop().unwrap();
        assert_near(pan.position().unwrap().unwrap(), 0.0);
    }
}

#[test]
fn visca_over_ip_skips_the_daisy_chain_handshake() {
    let unit = serve(Scheme::ViscaIp);
    open(&unit, Scheme::ViscaIp).unwrap();
    let log = unit.command_log();
    assert!(
        !log.iter().any(|c| c.starts_with("AddressSet")),
        "one camera per address over IP: {log:?}"
    );
    assert_eq!(log[0], "IfClear { to: 1 }", "{log:?}");
    // Raw VISCA may be a serial server with a chain behind it.
    let unit = serve(Scheme::ViscaTcp);
    open(&unit, Scheme::ViscaTcp).unwrap();
    assert!(unit.command_log()[0].starts_with("AddressSet"));
}

#[test]
fn faults_fail_with_their_kind_on_every_transport() {
    for scheme in SCHEMES {
        let unit = serve(scheme);
        let mut pan = open(&unit, scheme).unwrap();
        unit.set_fault(Fault::Silent);
        let e = pan.position().unwrap_err();
        assert_eq!(e.kind(), ErrorKind::Timeout, "{scheme}: {e}");
        assert!(e.to_string().contains(&unit.address()), "{e}");
        assert!(!e.to_string().contains('\n'));
        unit.set_fault(Fault::Garbage);
        assert_near(pan.position().unwrap().unwrap(), 0.0);
        unit.set_fault(Fault::None);
        if scheme.protocol() == wiperd_hal::ptz::Protocol::Visca {
            unit.set_fault(Fault::ErrorReply);
            let e = pan.move_to(3.0).unwrap_err();
            assert_eq!(e.kind(), ErrorKind::Rejected, "{scheme}: {e}");
            unit.set_fault(Fault::SlowCompletion);
            pan.move_to(3.0).unwrap();
            let e = pan.wait_done(Duration::from_millis(300)).unwrap_err();
            assert_eq!(e.kind(), ErrorKind::Timeout, "{scheme}: {e}");
            assert!(e.to_string().contains("Completion"), "{e}");
            unit.set_fault(Fault::None);
        }
    }
}

#[test]
fn a_refused_port_and_an_unknown_host_are_clear_errors() {
    // A port nothing listens on: bind one, learn it, close it.
    let port = std::net::TcpListener::bind(any_port())
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let url = format!("visca-tcp://127.0.0.1:{port}");
    let e = open_pan(&url, &settings(Scheme::ViscaTcp)).unwrap_err();
    assert_eq!(e.kind(), ErrorKind::Disconnected, "{e}");
    assert!(e.to_string().contains(&url), "{e}");
    let e = open_pan(
        "pelco-d-tcp://no-such-host.invalid:4001",
        &settings(Scheme::PelcoDTcp),
    )
    .unwrap_err();
    assert_eq!(e.kind(), ErrorKind::Disconnected, "{e}");
    assert!(e.to_string().contains("cannot resolve"), "{e}");
    // The scheme sets the protocol; settings that contradict it are refused.
    let e = open_pan("visca-ip://127.0.0.1", &settings(Scheme::PelcoDTcp)).unwrap_err();
    assert_eq!(e.kind(), ErrorKind::InvalidInput, "{e}");
    assert!(e.to_string().contains("speaks visca"), "{e}");
}

#[test]
fn host_names_resolve_at_open() {
    let unit = serve(Scheme::PelcoDTcp);
    let port = unit.address().rsplit(':').next().unwrap().to_string();
    let mut pan = open_pan(
        &format!("pelco-d-tcp://localhost:{port}"),
        &settings(Scheme::PelcoDTcp),
    )
    .unwrap();
    assert_near(pan.position().unwrap().unwrap(), 0.0);
}

#[test]
fn a_dropped_connection_is_disconnected_and_reopen_reconnects() {
    for scheme in [Scheme::ViscaTcp, Scheme::PelcoDTcp] {
        let unit = serve(scheme);
        let mut pan = open(&unit, scheme).unwrap();
        unit.reboot();
        // The server notices within a poll; the next read sees the close.
        std::thread::sleep(Duration::from_millis(50));
        let e = pan.position().unwrap_err();
        assert_eq!(e.kind(), ErrorKind::Disconnected, "{scheme}: {e}");
        assert!(e.to_string().contains("closed the connection"), "{e}");
        pan.reopen().unwrap();
        pan.move_to(4.0).unwrap();
        let done = pan.wait_done(pan.move_wait()).unwrap();
        assert_near(done.position_deg.unwrap(), 4.0);
    }
}

#[test]
fn a_rebooted_visca_ip_camera_is_driven_on() {
    let unit = serve(Scheme::ViscaIp);
    let mut pan = open(&unit, Scheme::ViscaIp).unwrap();
    pan.move_to(2.0).unwrap();
    pan.wait_done(pan.move_wait()).unwrap();
    unit.reboot();
    pan.move_to(-3.0).unwrap();
    let done = pan.wait_done(pan.move_wait()).unwrap();
    assert_near(done.position_deg.unwrap(), -3.0);
}

/// Moves over a link that loses 10 % of datagrams each way and doubles
/// 10 %: each completes, or fails with a timeout and a message that says
/// what was missing; relative moves are never performed twice.
fn lossy_moves(scheme: Scheme) {
    let unit = serve(scheme);
    unit.set_datagram_faults(0.1, 0.1);
    // A lost Completion costs the whole move wait: keep it short.
    let settings = PtzSettings {
        move_timeout_ms: 300,
        ..settings(scheme)
    };
    let mut pan = loop {
        // The handshake itself may lose all its tries; a caller reopens.
        match open_pan(&unit.address(), &settings) {
            Ok(pan) => break pan,
            Err(e) => assert_eq!(e.kind(), ErrorKind::Timeout, "{e}"),
        }
    };
    let relative_performed = || {
        unit.command_log()
            .iter()
            .filter(|c| c.starts_with("Relative"))
            .count()
    };
    let (moves, mut completed) = (30, 0);
    for i in 0..moves {
        let step = if i % 2 == 0 { 2.0 } else { -1.5 };
        let relative = i % 4 < 2;
        let before = relative_performed();
        let started = if relative {
            pan.move_by(step)
        } else {
            pan.move_to(f64::from(i % 7))
        };
        let result = started.and_then(|()| pan.wait_done(pan.move_wait()));
        match result {
            Ok(done) => {
                completed += 1;
                let reported = done.position_deg.unwrap();
                assert!((reported - unit.pan_deg()).abs() <= 0.011, "{reported}");
            }
            Err(e) => {
                assert_eq!(e.kind(), ErrorKind::Timeout, "{scheme}: {e}");
                let text = e.to_string();
                assert!(
                    text.contains("in ") && text.contains(" ms"),
                    "says what it waited for: {text}"
                );
                assert!(!text.contains('\n'));
            }
        }
        if relative {
            // A doubled command is seen by now.
            std::thread::sleep(Duration::from_millis(20));
            let performed = relative_performed() - before;
            assert!(
                performed <= 1,
                "{scheme}: move {i} performed {performed} times"
            );
        }
    }
    let (lost, doubled) = unit.datagrams_lost_and_doubled();
    eprintln!("{scheme}: {completed} of {moves} completed; lost {lost}, doubled {doubled}");
    assert!(lost > 0 && doubled > 0, "lost {lost}, doubled {doubled}");
    assert!(
        completed >= moves / 2,
        "{completed} of {moves} moves completed"
    );
}

#[test]
fn visca_over_ip_survives_lost_and_doubled_datagrams() {
    lossy_moves(Scheme::ViscaIp);
}

#[test]
fn raw_visca_over_udp_survives_lost_and_doubled_datagrams() {
    lossy_moves(Scheme::ViscaUdp);
}
