//! The daemon: `wiperd --device /dev/video0 --ptz /dev/ttyUSB0`, or
//! `wiperd --simulate --output ./wiperd-out` on simulated hardware.
//!
//! - [`config`]: the TOML file and flags;
//! - [`capture_core`]: the capture loop's decisions as a state machine with
//!   no I/O (camera and pan unit lost and found, retries, back-off, the
//!   cycle limit, stopping);
//! - [`cycle`]: pairing, calibration tracking, back-off, the stream items
//!   (pure);
//! - [`stages`]: the capture, restore and write stages, one file each;
//!   [`service`] wires them together (`serve`);
//! - [`restorer`]: the [`restorer::FrameRestorer`] the restore stage runs
//!   (the seam for a stateful restorer) and today's pairwise one;
//! - [`records`]: the `frames.jsonl` record of each written frame;
//! - [`counters`], [`shutdown`], [`rate_limit`], [`progress`]: the run's
//!   counts, the shutdown token, log rate limiting, the progress line;
//! - [`calibrate`]: `wiperd --calibrate`, the lens from a pan sweep;
//! - [`hardware`]: the camera and pan unit (the HAL's traits), real or
//!   simulated;
//! - [`output`] and [`retention`]: what goes to disk and what is deleted;
//! - [`notify`]: systemd readiness, watchdog and status.
//!
//! # Behaviour
//! The camera alternates between `pan.home_deg` and `pan.home_deg +
//! pan.angle_deg`; each new frame pairs with the one before (one cycle = one
//! pan + one capture = one pair). The first pair writes both its frames, every
//! later pair its newer one, so each captured frame is written once:
//! `DIR/YYYY-MM-DD/<UTC time>-c<cycle>-{ref,rot,raw}.{png,jpg}` plus a line in
//! `DIR/frames.jsonl`; with `output.raw = true` also the frame as captured,
//! `<UTC time>-c<cycle>-raw.png`, named as `raw_file`. `raw` frames are
//! written unrestored, with a `reason` (pan unit silent, camera lost before
//! the partner frame, partner dropped, restoration failed, stopped). With
//! the pan unit silent, frames keep coming at the retry pace (0.5 s
//! doubling to 10 s). A lost or timing-out camera is reopened with the
//! same backoff. Without a cycle limit a stage that falls behind makes the
//! one before it drop work (counted, logged as `dropped`); with `--cycles
//! N` the stages wait for each other and the run ends once every frame of
//! its N pairs is written. Retention deletes oldest first and trims
//! `frames.jsonl` of what it deleted in the same pass; on a volume too
//! small for `output.retention.min_free_bytes` it warns once and keeps the
//! newest frames. Log events: `camera_lost`, `camera_found`, `ptz_lost`,
//! `ptz_found`, `calibration_warning`, `write_failed`, `write_resumed`,
//! `dropped`, `retention_floor_unreachable`. SIGTERM/SIGINT stop (exit 0)
//! after at most `service.stop_timeout_s` (10 s) of draining; SIGHUP
//! re-reads `--config`. systemd's `WatchdogSec` must exceed the longest
//! blocking hardware call (`ptz.move_timeout_ms`, `camera.timeout_ms`),
//! and `TimeoutStopSec` the drain time.

pub mod calibrate;
pub mod capture_core;
pub mod config;
pub mod counters;
pub mod cycle;
pub mod events_stage;
pub mod hardware;
pub mod lens_check;
pub mod notify;
pub mod observe;
pub mod output;
pub mod progress;
pub mod rate_limit;
pub mod records;
pub mod restorer;
pub mod retention;
pub mod saving;
pub mod service;
pub mod shutdown;
pub mod stages;
pub mod stream_stage;

use crate::Failure;
use config::Config;
use notify::Notifier;
use service::{Live, ServiceSettings};
use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;
use tracing::{info, warn};
use wiperd_hal::ptz::Protocol;
use wiperd_hal::sim::ptz::SimWire;

/// The daemon's command line (the top level of `wiperd`).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct DaemonArgs {
    /// V4L2 camera device, e.g. /dev/video0 (config: camera.device).
    #[arg(long, value_name = "PATH")]
    pub device: Option<String>,
    /// The pan unit: a serial port, e.g. /dev/ttyUSB0, or a URL such as
    /// visca-ip://camera (config: pan.device).
    #[arg(long, value_name = "PATH|URL")]
    pub ptz: Option<String>,
    /// Pan unit protocol: pelco-d or visca (config: ptz.protocol); a URL's
    /// scheme sets it.
    #[arg(long, value_name = "PROTOCOL")]
    pub protocol: Option<Protocol>,
    /// With --simulate: the simulated pan unit's protocol and transport,
    /// pelco-d or visca on a pty, or visca-ip, visca-tcp, visca-udp or
    /// pelco-d-tcp on a loopback socket.
    #[arg(long, value_name = "PROTOCOL")]
    pub ptz_protocol: Option<SimWire>,
    /// Configuration file (TOML; see deploy/wiperd.toml for every option).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Where restored frames and frames.jsonl go (config: output.dir).
    #[arg(long, value_name = "DIR")]
    pub output: Option<PathBuf>,
    /// Run on a simulated camera and pan unit: no hardware needed.
    #[arg(long)]
    pub simulate: bool,
    /// Stop after N pairs (cycles) and exit 0.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    pub cycles: Option<u64>,
    /// Serve the live view and /metrics on ADDR, e.g. 127.0.0.1:8780
    /// (config: http.listen).
    #[arg(long, value_name = "ADDR")]
    pub http: Option<std::net::SocketAddr>,
    /// Calibrate instead: pan through 0, ±3, ±6, ±10° around pan.home_deg,
    /// capture, estimate camera.focal_px and camera.k1, print the [camera]
    /// section and exit (the frames stay in OUTPUT/calibration).
    #[arg(long)]
    pub calibrate: bool,
    /// With --calibrate: also write the [camera] section to FILE.
    #[arg(long, value_name = "FILE", requires = "calibrate")]
    pub calibration_file: Option<PathBuf>,
}

/// Reads the config file (if any), applies the flags over it and validates.
pub fn load_config(args: &DaemonArgs) -> Result<Config, Failure> {
    let config_failure = |m: String| Failure::new(Failure::CONFIG, m);
    let mut config = match &args.config {
        Some(path) => config::load(path).map_err(config_failure)?,
        None => Config::default(),
    };
    if let Some(device) = &args.device {
        config.camera.device = Some(device.clone());
    }
    if let Some(ptz) = &args.ptz {
        config.pan.device = Some(ptz.clone());
    }
    if let Some(protocol) = args.protocol {
        config.ptz.protocol = protocol;
    } else if let Some(scheme) = args
        .ptz
        .as_deref()
        .and_then(|ptz| wiperd_hal::transport::Endpoint::parse(ptz).ok())
        .and_then(|endpoint| endpoint.protocol())
    {
        // The URL given on the command line sets the protocol.
        config.ptz.protocol = scheme;
    }
    if let Some(wire) = args.ptz_protocol {
        if !args.simulate {
            return Err(Failure::new(
                Failure::USAGE,
                "--ptz-protocol chooses the simulated pan unit: add --simulate, or give the real unit with --ptz and --protocol",
            ));
        }
        config.ptz.protocol = wire.protocol();
    }
    if let Some(dir) = &args.output {
        config.output.dir = dir.clone();
    }
    if let Some(addr) = args.http {
        config.http.listen = Some(addr);
    }
    config.validate().map_err(|m| match &args.config {
        Some(path) => config_failure(format!(
            "config {} with the command-line flags: {m}",
            path.display()
        )),
        None => config_failure(m),
    })?;
    Ok(config)
}

/// Logs to stderr; plain text when it is not a terminal (journald), and
/// without timestamps under journald, which adds its own.
fn init_logging() {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_env("WIPERD_LOG")
        .or_else(|_| EnvFilter::try_from_default_env())
        .unwrap_or_else(|_| EnvFilter::new("info"));
    let ansi = std::io::stderr().is_terminal();
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(ansi);
    let _ = if std::env::var_os("JOURNAL_STREAM").is_some() {
        builder.without_time().try_init()
    } else {
        builder.try_init()
    };
}

/// `wiperd` without a subcommand.
pub fn run(args: DaemonArgs) -> Result<(), Failure> {
    init_logging();
    let config = load_config(&args)?;
    if args.calibrate {
        return calibrate::run(args.simulate, config, args.calibration_file);
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("wiperd")
        .enable_all()
        .build()
        .map_err(|e| Failure::generic(format!("cannot start the async runtime: {e}")))?;
    let result = runtime.block_on(run_async(args, config));
    runtime.shutdown_timeout(Duration::from_secs(1));
    result
}

async fn run_async(args: DaemonArgs, config: Config) -> Result<(), Failure> {
    use tokio::signal::unix::{SignalKind, signal};
    let signal_failure =
        |e: std::io::Error| Failure::generic(format!("cannot install signal handlers: {e}"));
    // Before the hardware opens: a SIGTERM during a slow open still stops us.
    let mut term = signal(SignalKind::terminate()).map_err(signal_failure)?;
    let mut interrupt = signal(SignalKind::interrupt()).map_err(signal_failure)?;
    let mut hangup = signal(SignalKind::hangup()).map_err(signal_failure)?;

    let counters = Arc::new(counters::Counters::default());
    let watchers = observe::Watchers::default();
    crate::web::start_from_config(&config, args.simulate, &watchers, &counters).await?;

    let opened = {
        let config = config.clone();
        let simulate = args.simulate;
        tokio::task::spawn_blocking(move || {
            if simulate {
                hardware::open_simulated_on(&config, args.ptz_protocol)
                    .map(|(rig, handles)| (rig, Some(handles), config.simulated_camera_model()))
            } else {
                hardware::open_real(&config).map(|(rig, (width, height))| {
                    let mut model = config.camera_model();
                    // The driver may have picked another size than asked.
                    model.width = width;
                    model.height = height;
                    (rig, None, model)
                })
            }
        })
    };
    let (rig, sim_handles, model) = tokio::select! {
        opened = opened => opened.map_err(|e| Failure::generic(format!("opening the hardware failed: {e}")))??,
        _ = term.recv() => return Ok(()),
        _ = interrupt.recv() => return Ok(()),
    };
    // The stream restorer (issue 13); its warm-up is today's pair restoration.
    let restorer: Box<dyn restorer::FrameRestorer> = Box::new(
        stream_stage::StreamStage::new(model, config.pipeline.params(), config.pan.home_deg)
            .map_err(|e| {
                Failure::new(
                    Failure::CONFIG,
                    format!("camera model: {e}; check [camera] width, height, focal_px and k1"),
                )
            })?,
    );
    let writer =
        output::Writer::open(&config.output.dir, config.output.settings()).map_err(|e| {
            Failure::new(
                Failure::IO,
                format!("output: {e}; check --output (output.dir) and its permissions"),
            )
        })?;

    let notifier = Arc::new(Notifier::from_env());
    notifier.ready();
    info!(
        simulate = args.simulate,
        output = %config.output.dir.display(),
        width = model.width,
        height = model.height,
        angle_deg = config.pan.angle_deg,
        "wiperd ready"
    );

    let (live_tx, live_rx) = tokio::sync::watch::channel(Live::from_config(&config));
    {
        let notifier = notifier.clone();
        let args = args.clone();
        let running = config.clone();
        tokio::spawn(async move {
            while hangup.recv().await.is_some() {
                notifier.reloading();
                reload(&args, &running, &live_tx);
                notifier.ready();
            }
        });
    }
    let shutdown = async move {
        tokio::select! {
            _ = term.recv() => info!("SIGTERM: stopping"),
            _ = interrupt.recv() => info!("SIGINT: stopping"),
        }
    };
    // Issue 15: the events stage watches the written frames (the same
    // watchers as the web view, made before the hardware opens).
    let events = events_stage::start(
        events_stage::EventsSettings::from_config(&config, model.focal_px),
        &watchers,
    )
    .map_err(|m| Failure::new(Failure::CONFIG, m))?;
    let settings = ServiceSettings {
        home_deg: config.pan.home_deg,
        cycles: args.cycles,
        progress: std::io::stdout().is_terminal(),
        write_queue: config.output.queue_frames,
        notifier: notifier.clone(),
        drain_timeout: config.service.stop_timeout(),
        watchers,
        counters,
        // The simulator's model is its truth: nothing to check there.
        lens_check_focal_px: (!args.simulate).then_some(model.focal_px),
        events: Some(events.feed()),
        ..ServiceSettings::default()
    };
    let summary = service::serve(rig, restorer, writer, settings, live_rx, shutdown).await;
    // A service stop leaves the events stage 3 s to say `offline` and send
    // what it holds; a run to its cycle limit (a test, a trial) lets it send
    // everything, as the other stages do, within a bound.
    let events_finish = if args.cycles.is_some() {
        Duration::from_secs(30)
    } else {
        Duration::from_secs(3)
    };
    events.finish(events_finish).await;
    notifier.stopping();
    drop(sim_handles);
    info!(
        pairs = summary.pairs,
        restored = summary.written_restored,
        unrestored = summary.written_unrestored,
        dropped = summary.dropped,
        write_failures = summary.write_failures,
        "stopped: wrote {} restored frames to {}",
        summary.written_restored,
        config.output.dir.display()
    );
    Ok(())
}

/// SIGHUP: re-reads the config file and applies what can change live.
fn reload(args: &DaemonArgs, running: &Config, live: &tokio::sync::watch::Sender<Live>) {
    if args.config.is_none() {
        info!("SIGHUP: no --config file to reload");
        return;
    }
    match load_config(args) {
        Ok(new) => {
            let restart = running.needs_restart(&new);
            if !restart.is_empty() {
                warn!(keys = %restart.join(", "), "config reloaded; these changes need a restart");
            }
            let _ = live.send(Live::from_config(&new));
            info!("config reloaded");
        }
        Err(failure) => warn!("config reload refused, keeping the running config: {failure}"),
    }
}
