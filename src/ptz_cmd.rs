//! `wiperd ptz` and `wiperd simulate-ptz`: for installers checking the
//! wiring of a pan unit, and for trying that without one.
//!
//! `wiperd ptz` prints `pan D.DD` (degrees, paper convention) after the
//! command. Where the device cannot report its position (a Pelco-D dome
//! without position feedback) it prints the commanded angle and says so on
//! stderr, or `pan unknown` where not even that is known (`position`,
//! `stop`). A VISCA reading is whole position counts, so `goto 5` on a camera
//! with 13.3 counts per degree (the EVI-D70, the serial default) reads back
//! `pan 5.02`; at the network default's 14.4, 5° is a whole 72 counts.

use crate::Failure;
use std::io::Write;
use wiperd_hal::ErrorKind;
use wiperd_hal::PanAxis;
use wiperd_hal::ptz::{Protocol, PtzSettings, open_pan, resolve_protocol};
use wiperd_hal::sim::ptz::{Fault, SimPtz, SimPtzOptions, SimWire};
use wiperd_hal::visca::exchange::POSITION_TOLERANCE_DEG;

#[derive(Debug, clap::Args)]
pub struct PtzArgs {
    /// The pan unit: a serial port (/dev/ttyUSB0) or a URL:
    /// visca-ip://HOST[:52381], visca-tcp://HOST:PORT,
    /// visca-udp://HOST:PORT, pelco-d-tcp://HOST:PORT.
    #[arg(long, value_name = "PATH|URL")]
    pub ptz: String,
    /// Protocol the unit speaks: pelco-d (the default on a serial port) or
    /// visca. A URL's scheme sets it; a contradicting one is refused.
    #[arg(long)]
    pub protocol: Option<Protocol>,
    /// Baud rate: 2400, 4800, 9600, 19200, 38400 or 115200.
    #[arg(long, default_value_t = 9600)]
    pub baud: u32,
    /// Device address (Pelco-D 1..=255, VISCA 1..=7).
    #[arg(long, default_value_t = 1)]
    pub address: u8,
    /// VISCA position counts per degree (overrides --model).
    #[arg(long, value_name = "X")]
    pub units_per_degree: Option<f64>,
    /// VISCA camera model, for its counts per degree (e.g. evi-d70).
    #[arg(long)]
    pub model: Option<String>,
    /// 1, or -1 if the unit turns the other way round.
    #[arg(long, default_value_t = 1, allow_negative_numbers = true)]
    pub direction_sign: i8,
    /// Pan speed, degrees per second (also sets the settle time where the
    /// dome does not report).
    #[arg(long, default_value_t = 30.0)]
    pub speed: f64,
    /// Pelco-D: the dome answers position queries.
    #[arg(long)]
    pub position_feedback: bool,
    /// Longest wait for one reply, milliseconds.
    #[arg(long, default_value_t = 500)]
    pub reply_timeout_ms: u64,
    /// Longest wait for a whole move, milliseconds.
    #[arg(long, default_value_t = 5000)]
    pub move_timeout_ms: u64,
    #[command(subcommand)]
    pub command: PtzCommand,
}

#[derive(Debug, Clone, Copy, PartialEq, clap::Subcommand)]
pub enum PtzCommand {
    /// Print the pan position.
    Position,
    /// Pan to an absolute angle, degrees (positive = left).
    Goto {
        #[arg(allow_negative_numbers = true)]
        deg: f64,
    },
    /// Pan by a relative angle, degrees (positive = left).
    Move {
        #[arg(allow_negative_numbers = true)]
        deg: f64,
    },
    /// Stop any motion.
    Stop,
    /// Pan to the home (zero) position.
    Home,
}

#[derive(Debug, clap::Args)]
pub struct SimulatePtzArgs {
    /// What to speak: pelco-d or visca on a pseudo-terminal, or on a
    /// loopback socket visca-ip (Sony's framing, UDP), visca-tcp,
    /// visca-udp (raw VISCA) or pelco-d-tcp.
    #[arg(long, default_value = "pelco-d")]
    pub protocol: SimWire,
    /// Network units: the loopback address to serve on (default
    /// 127.0.0.2:52381 for visca-ip, a free port on 127.0.0.1 otherwise).
    #[arg(long, value_name = "ADDR:PORT")]
    pub listen: Option<std::net::SocketAddr>,
    /// UDP units: the share of datagrams lost, each way (0 to 1).
    #[arg(long, default_value_t = 0.0, value_name = "P")]
    pub loss: f64,
    /// UDP units: the share of datagrams doubled (0 to 1).
    #[arg(long, default_value_t = 0.0, value_name = "P")]
    pub duplicate: f64,
    /// Device address (Pelco-D 1..=255, VISCA 1..=7).
    #[arg(long, default_value_t = 1)]
    pub address: u8,
    /// Pan speed, degrees per second.
    #[arg(long, default_value_t = 90.0)]
    pub speed: f64,
    /// Misbehave: none, silent, garbage, bad-checksum, error-reply,
    /// slow-completion, wrong-address.
    #[arg(long, default_value = "none")]
    pub fault: Fault,
    /// Pelco-D: do not answer position queries (like many real domes).
    #[arg(long)]
    pub no_position_feedback: bool,
    /// VISCA position counts per degree.
    #[arg(long, value_name = "X")]
    pub units_per_degree: Option<f64>,
    /// -1 to turn the other way round.
    #[arg(long, default_value_t = 1, allow_negative_numbers = true)]
    pub direction_sign: i8,
    /// Pan angle at start, degrees.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub start: f64,
    /// Serve this existing tty instead of a new pseudo-terminal, e.g. the
    /// host side of a virtual machine's UART (QEMU's /dev/pts/N).
    #[arg(long, value_name = "PATH")]
    pub tty: Option<std::path::PathBuf>,
}

impl PtzArgs {
    pub fn settings(&self) -> PtzSettings {
        PtzSettings {
            protocol: self.protocol.unwrap_or(Protocol::PelcoD),
            baud: self.baud,
            address: self.address,
            units_per_degree: self.units_per_degree,
            model: self.model.clone(),
            direction_sign: self.direction_sign,
            speed_deg_s: self.speed,
            position_feedback: self.position_feedback,
            reply_timeout_ms: self.reply_timeout_ms,
            move_timeout_ms: self.move_timeout_ms,
            ..PtzSettings::default()
        }
    }
}

/// The exit code for a device error of `kind`.
fn exit_code(kind: ErrorKind) -> u8 {
    match kind {
        ErrorKind::Timeout | ErrorKind::Disconnected => Failure::UNAVAILABLE,
        ErrorKind::InvalidInput => Failure::USAGE,
        _ => Failure::GENERIC,
    }
}

fn device_failure(path: &str, e: wiperd_hal::Error) -> Failure {
    Failure::new(exit_code(e.kind()), format!("ptz {path}: {e}"))
}

/// The line `wiperd ptz` prints for a position.
pub fn format_pan(deg: Option<f64>) -> String {
    match deg {
        // Print -0.00 as 0.00.
        Some(d) => format!("pan {:.2}", if d.abs() < 0.005 { 0.0 } else { d }),
        None => "pan unknown".to_string(),
    }
}

/// A warning when the unit reports a position far from where it was sent.
fn off_target_warning(reported: Option<f64>, commanded: Option<f64>) -> Option<String> {
    let (reported, commanded) = (reported?, commanded?);
    let off = wiperd_hal::ptz::normalize_deg(reported - commanded);
    (off.abs() > POSITION_TOLERANCE_DEG).then(|| {
        format!(
            "warning: the unit reports pan {reported:.2}° after the move to {commanded:.2}°; check units_per_degree, direction_sign and the unit"
        )
    })
}

pub fn run_ptz(args: PtzArgs) -> Result<(), Failure> {
    let mut settings = args.settings();
    let path = args.ptz.as_str();
    settings.protocol = resolve_protocol(path, args.protocol)
        .map_err(|m| Failure::new(Failure::USAGE, format!("ptz: {m}")))?;
    let fail = |e| device_failure(path, e);
    // A wiring check asks even a dome said not to report: it may.
    let ask_anyway = args.command == PtzCommand::Position
        && settings.protocol == Protocol::PelcoD
        && !settings.position_feedback;
    if ask_anyway {
        settings.position_feedback = true;
    }
    let mut pan = match open_pan(path, &settings) {
        Err(e) if ask_anyway && e.kind() == ErrorKind::Timeout => {
            eprintln!(
                "wiperd: nothing answered a position query on {path}: the pelco-d unit does not report its position, or check wiring, baud rate and address"
            );
            println!("{}", format_pan(None));
            return Ok(());
        }
        opened => opened.map_err(fail)?,
    };
    let reported = match args.command {
        PtzCommand::Position => pan.position().map_err(fail)?,
        PtzCommand::Stop => {
            pan.stop().map_err(fail)?;
            pan.position().map_err(fail)?
        }
        PtzCommand::Goto { deg } | PtzCommand::Move { deg } => {
            if matches!(args.command, PtzCommand::Goto { .. }) {
                pan.move_to(deg).map_err(fail)?;
            } else {
                pan.move_by(deg).map_err(fail)?;
            }
            let wait = pan.move_wait();
            pan.wait_done(wait).map_err(fail)?.position_deg
        }
        PtzCommand::Home => {
            pan.home().map_err(fail)?;
            let wait = pan.move_wait();
            pan.wait_done(wait).map_err(fail)?.position_deg
        }
    };
    if let PtzCommand::Goto { .. } | PtzCommand::Move { .. } | PtzCommand::Home = args.command
        && let Some(warning) = off_target_warning(reported, pan.commanded_deg())
    {
        eprintln!("wiperd: {warning}");
    }
    let shown = match reported {
        Some(deg) => Some(deg),
        None => {
            let commanded = match args.command {
                PtzCommand::Goto { .. } | PtzCommand::Move { .. } | PtzCommand::Home => {
                    pan.commanded_deg()
                }
                PtzCommand::Position | PtzCommand::Stop => None,
            };
            eprintln!(
                "wiperd: the {} unit does not report its position (position feedback off){}",
                settings.protocol,
                if commanded.is_some() {
                    "; showing the commanded angle"
                } else {
                    ""
                }
            );
            commanded
        }
    };
    println!("{}", format_pan(shown));
    Ok(())
}

/// Refuses network options that do not fit the protocol.
fn check_network_options(args: &SimulatePtzArgs) -> Result<(), Failure> {
    let usage = |m: &str| Err(Failure::new(Failure::USAGE, format!("simulate-ptz: {m}")));
    for (name, p) in [("--loss", args.loss), ("--duplicate", args.duplicate)] {
        if !(0.0..=1.0).contains(&p) {
            return usage(&format!("{name} must be a share from 0 to 1, got {p}"));
        }
    }
    match args.protocol {
        SimWire::Pty(_) if args.listen.is_some() => usage(
            "--listen is for network units: use --protocol visca-ip, visca-tcp, visca-udp or pelco-d-tcp",
        ),
        SimWire::Net(_) if args.tty.is_some() => {
            usage("--tty serves pelco-d or visca on a tty; drop it for a network unit")
        }
        SimWire::Net(scheme) if !scheme.is_udp() && (args.loss > 0.0 || args.duplicate > 0.0) => {
            usage(
                "--loss and --duplicate are for UDP units (visca-ip, visca-udp); TCP does not lose bytes",
            )
        }
        SimWire::Pty(_) if args.loss > 0.0 || args.duplicate > 0.0 => {
            usage("--loss and --duplicate are for UDP units (visca-ip, visca-udp)")
        }
        _ => Ok(()),
    }
}

pub fn run_simulate_ptz(args: SimulatePtzArgs) -> Result<(), Failure> {
    let defaults = SimPtzOptions::default();
    let opts = SimPtzOptions {
        protocol: args.protocol.protocol(),
        address: args.address,
        speed_deg_s: args.speed,
        position_feedback: !args.no_position_feedback,
        units_per_degree: args
            .units_per_degree
            .unwrap_or(args.protocol.default_units_per_degree()),
        direction_sign: args.direction_sign,
        start_deg: args.start,
        ..defaults
    };
    if args.direction_sign != 1 && args.direction_sign != -1 {
        return Err(Failure::new(
            Failure::USAGE,
            "--direction-sign must be 1 or -1",
        ));
    }
    check_network_options(&args)?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| Failure::generic(format!("cannot start the signal handler: {e}")))?;
    // Install the handlers before announcing the tty, so a caller that reads
    // the path and then signals is never too early.
    let signals = runtime.block_on(async {
        use tokio::signal::unix::{SignalKind, signal};
        Ok::<_, std::io::Error>((
            signal(SignalKind::interrupt())?,
            signal(SignalKind::terminate())?,
        ))
    });
    let (mut interrupt, mut terminate) =
        signals.map_err(|e| Failure::generic(format!("cannot install signal handlers: {e}")))?;
    let sim = match (&args.tty, args.protocol) {
        (Some(path), _) => SimPtz::serve_tty(opts, path),
        (None, SimWire::Pty(_)) => SimPtz::spawn(opts),
        (None, SimWire::Net(scheme)) => {
            let listen = args.listen.or(args.protocol.default_listen());
            SimPtz::serve_net(opts, scheme, listen.unwrap_or(([127, 0, 0, 1], 0).into()))
        }
    }
    .map_err(|e| Failure::new(Failure::USAGE, format!("simulate-ptz: {e}")))?;
    sim.set_fault(args.fault);
    sim.set_datagram_faults(args.loss, args.duplicate);
    let mut stdout = std::io::stdout().lock();
    writeln!(stdout, "{}", sim.address())
        .and_then(|()| stdout.flush())
        .map_err(|e| Failure::new(Failure::IO, format!("cannot write the unit's address: {e}")))?;
    drop(stdout);
    eprintln!(
        "wiperd: simulated {} unit at address {} on {} (fault: {}); stop with Ctrl-C",
        args.protocol,
        args.address,
        sim.address(),
        args.fault
    );
    runtime.block_on(async {
        tokio::select! {
            _ = interrupt.recv() => {}
            _ = terminate.recv() => {}
        }
    });
    drop(sim);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Debug, Parser)]
    struct Cli {
        #[command(flatten)]
        args: PtzArgs,
    }

    #[test]
    fn parses_negative_angles_and_options() {
        let cli = Cli::try_parse_from([
            "ptz",
            "--ptz",
            "/dev/ttyUSB0",
            "--protocol",
            "visca",
            "--address",
            "2",
            "--units-per-degree",
            "13.3",
            "goto",
            "-5",
        ])
        .unwrap();
        assert_eq!(cli.args.command, PtzCommand::Goto { deg: -5.0 });
        let s = cli.args.settings();
        assert_eq!(s.protocol, Protocol::Visca);
        assert_eq!(s.address, 2);
        assert_eq!(s.units_per_degree, Some(13.3));
        s.validate().unwrap();
        let cli = Cli::try_parse_from(["ptz", "--ptz", "/dev/x", "move", "-2.5"]).unwrap();
        assert_eq!(cli.args.command, PtzCommand::Move { deg: -2.5 });
        assert!(Cli::try_parse_from(["ptz", "--ptz", "/dev/x", "spin"]).is_err());
    }

    #[test]
    fn pan_lines() {
        assert_eq!(format_pan(Some(5.0)), "pan 5.00");
        assert_eq!(format_pan(Some(-0.001)), "pan 0.00");
        assert_eq!(format_pan(Some(-12.345)), "pan -12.35");
        assert_eq!(format_pan(None), "pan unknown");
    }

    #[test]
    fn invalid_settings_fail_as_usage_without_touching_the_port() {
        let cli = Cli::try_parse_from([
            "ptz",
            "--ptz",
            "/dev/x",
            "--protocol",
            "visca",
            "--address",
            "9",
            "position",
        ])
        .unwrap();
        let f = run_ptz(cli.args).unwrap_err();
        assert_eq!(f.code, Failure::USAGE);
        assert!(f.message.contains("address"), "{}", f.message);
    }

    #[test]
    fn far_positions_after_a_move_are_flagged() {
        let warning = off_target_warning(Some(172.0), Some(5.0)).unwrap();
        assert!(
            warning.contains("172.00° after the move to 5.00°"),
            "{warning}"
        );
        assert_eq!(off_target_warning(Some(5.07), Some(5.0)), None);
        // Across the ±180° seam the distance is short.
        assert_eq!(off_target_warning(Some(-179.8), Some(179.9)), None);
        assert_eq!(off_target_warning(None, Some(5.0)), None);
        assert_eq!(off_target_warning(Some(5.0), None), None);
    }

    #[test]
    fn device_errors_map_to_exit_codes() {
        assert_eq!(exit_code(ErrorKind::Timeout), Failure::UNAVAILABLE);
        assert_eq!(exit_code(ErrorKind::Rejected), Failure::GENERIC);
        let f = device_failure(
            "/dev/x",
            wiperd_hal::Error::new(ErrorKind::Timeout, "no answer"),
        );
        assert_eq!(f.message, "ptz /dev/x: no answer");
    }
}
