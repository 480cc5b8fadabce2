//! Hooks, Motion-style: a program and its arguments (no shell) run on an
//! event, with the event's fields in `WIPERD_*` environment variables. One
//! worker thread runs them in turn, each with a timeout, from a bounded
//! queue: a slow hook delays other hooks, never capture.

use super::config::HooksConfig;
use crate::events::{Event, LensHealth};
use std::process::{Command, Stdio};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::time::{Duration, Instant};
use tracing::{info, warn};

/// What a hook runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HookKind {
    EventStart,
    EventEnd,
    LensDirty,
    LensClean,
    CameraLost,
    CameraFound,
}

impl HookKind {
    /// The config key, also in `WIPERD_HOOK`.
    pub fn key(self) -> &'static str {
        match self {
            HookKind::EventStart => "on_event_start",
            HookKind::EventEnd => "on_event_end",
            HookKind::LensDirty => "on_lens_dirty",
            HookKind::LensClean => "on_lens_clean",
            HookKind::CameraLost => "on_camera_lost",
            HookKind::CameraFound => "on_camera_found",
        }
    }

    fn command(self, cfg: &HooksConfig) -> &[String] {
        match self {
            HookKind::EventStart => &cfg.on_event_start,
            HookKind::EventEnd => &cfg.on_event_end,
            HookKind::LensDirty => &cfg.on_lens_dirty,
            HookKind::LensClean => &cfg.on_lens_clean,
            HookKind::CameraLost => &cfg.on_camera_lost,
            HookKind::CameraFound => &cfg.on_camera_found,
        }
    }
}

/// The environment of an event hook.
pub fn event_env(e: &Event) -> Vec<(String, String)> {
    let mut env = vec![
        ("WIPERD_EVENT_ID".to_string(), e.id.clone()),
        ("WIPERD_CAMERA".to_string(), e.camera.clone()),
        ("WIPERD_LABEL".to_string(), e.label.clone()),
        (
            "WIPERD_BOX".to_string(),
            e.bbox.map(|v| v.to_string()).join(","),
        ),
        (
            "WIPERD_START_TIME".to_string(),
            format!("{:.3}", e.start_time),
        ),
        (
            "WIPERD_FRAME_TIME".to_string(),
            format!("{:.3}", e.frame_time),
        ),
        ("WIPERD_FRAME_FILE".to_string(), e.frame_file.clone()),
        ("WIPERD_FRAMES".to_string(), e.frames.to_string()),
    ];
    if let Some(end) = e.end_time {
        env.push(("WIPERD_END_TIME".to_string(), format!("{end:.3}")));
    }
    if let Some(s) = &e.snapshot {
        env.push(("WIPERD_SNAPSHOT".to_string(), s.crop.clone()));
        env.push(("WIPERD_SNAPSHOT_FRAME".to_string(), s.frame.clone()));
    }
    env
}

/// The environment of a lens hook.
pub fn lens_env(h: &LensHealth) -> Vec<(String, String)> {
    vec![
        ("WIPERD_CAMERA".to_string(), h.camera.clone()),
        (
            "WIPERD_LENS_COVERAGE".to_string(),
            format!("{:.4}", h.coverage),
        ),
        ("WIPERD_LENS_DROPS".to_string(), h.drops.to_string()),
        ("WIPERD_LENS_MUD".to_string(), h.mud.to_string()),
        (
            "WIPERD_NEEDS_CLEANING".to_string(),
            if h.needs_cleaning { "1" } else { "0" }.to_string(),
        ),
        ("WIPERD_SINCE".to_string(), format!("{:.3}", h.since)),
    ]
}

type Job = (HookKind, Vec<(String, String)>);

/// The hooks of a run.
#[derive(Debug)]
pub struct Hooks {
    config: HooksConfig,
    jobs: Option<SyncSender<Job>>,
    worker: Option<std::thread::JoinHandle<()>>,
    dropped: u64,
}

impl Hooks {
    pub fn start(config: HooksConfig) -> Hooks {
        let any = [
            HookKind::EventStart,
            HookKind::EventEnd,
            HookKind::LensDirty,
            HookKind::LensClean,
            HookKind::CameraLost,
            HookKind::CameraFound,
        ]
        .iter()
        .any(|k| !k.command(&config).is_empty());
        if !any {
            return Hooks {
                config,
                jobs: None,
                worker: None,
                dropped: 0,
            };
        }
        let (tx, rx) = sync_channel::<Job>(config.queue.max(1));
        let worker_config = config.clone();
        let worker = std::thread::Builder::new()
            .name("wiperd-hooks".into())
            .spawn(move || work(worker_config, rx))
            .expect("spawning a thread");
        Hooks {
            config,
            jobs: Some(tx),
            worker: Some(worker),
            dropped: 0,
        }
    }

    /// Queues the hook of `kind`, if one is set; never waits.
    pub fn fire(&mut self, kind: HookKind, env: Vec<(String, String)>) {
        if kind.command(&self.config).is_empty() {
            return;
        }
        let Some(jobs) = &self.jobs else { return };
        match jobs.try_send((kind, env)) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                self.dropped += 1;
                if self.dropped.is_power_of_two() {
                    warn!(
                        event = "hook_dropped",
                        hook = kind.key(),
                        total = self.dropped,
                        "hooks are behind: not running this one"
                    );
                }
            }
        }
    }

    /// Waits for the queued hooks (each still bounded by its timeout).
    pub fn finish(mut self) {
        self.jobs = None;
        if let Some(worker) = self.worker.take() {
            let _ = worker.join();
        }
    }
}

fn work(config: HooksConfig, jobs: Receiver<Job>) {
    let timeout = Duration::from_secs_f64(config.timeout_s);
    while let Ok((kind, env)) = jobs.recv() {
        let argv = kind.command(&config);
        run_one(kind, argv, &env, timeout);
    }
}

/// Runs one hook to its end or its timeout; failures are logged.
fn run_one(kind: HookKind, argv: &[String], env: &[(String, String)], timeout: Duration) {
    let Some((program, args)) = argv.split_first() else {
        return;
    };
    let mut child = match Command::new(program)
        .args(args)
        .envs(env.iter().map(|(k, v)| (k, v)))
        .env("WIPERD_HOOK", kind.key())
        .stdin(Stdio::null())
        .spawn()
    {
        Ok(child) => child,
        Err(e) => {
            warn!(event = "hook_failed", hook = kind.key(), program = %program, error = %e, "cannot run hooks.{}: {e}; check the program's path", kind.key());
            return;
        }
    };
    let started = Instant::now();
    loop {
        match child.try_wait() {
            Ok(Some(status)) if status.success() => {
                info!(event = "hook_ran", hook = kind.key(), program = %program, "hook ran");
                return;
            }
            Ok(Some(status)) => {
                warn!(event = "hook_failed", hook = kind.key(), program = %program, %status, "hooks.{} exited with {status}", kind.key());
                return;
            }
            Ok(None) if started.elapsed() >= timeout => {
                let _ = child.kill();
                let _ = child.wait();
                warn!(event = "hook_timeout", hook = kind.key(), program = %program, "hooks.{} still running after {:.1} s: killed", kind.key(), timeout.as_secs_f64());
                return;
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => {
                warn!(event = "hook_failed", hook = kind.key(), program = %program, error = %e, "waiting for hooks.{} failed: {e}", kind.key());
                return;
            }
        }
    }
}
