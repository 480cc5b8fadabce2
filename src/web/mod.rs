//! The read-only web view and Prometheus metrics (`[http] listen`,
//! `--http ADDR`; off by default): an axum server on the daemon's tokio
//! runtime.
//!
//! - [`routes`]: `/` (the page), `/api/status`, `/api/live` (server-sent
//!   events), `/api/frame/latest.jpg?kind=raw|restored|glass`,
//!   `/api/events?limit=N`, `/metrics`; every route checks the token when
//!   there is one;
//! - [`frames`]: the JPEGs, encoded once per frame and kind for every
//!   client, off the async threads;
//! - [`guard`]: the connection limit and the stall and idle deadlines that
//!   drop a slow client instead of waiting for it;
//! - [`auth`], [`metrics`], [`history`]: the token check, the text
//!   format, the coverage history and frame rate (pure cores).
//!
//! Live view: server-sent events carry a small JSON line per new frame (at
//! most [`REFRESH`] apart) and the page then fetches the JPEGs. Chosen over
//! MJPEG because the pictures stay ordinary cached responses shared by
//! every client (an MJPEG stream pushes every frame into every client's
//! socket), because the same stream carries the state, the movers' boxes
//! and the events the page shows beside the pictures, and because a slow
//! phone simply fetches fewer pictures instead of backing up a stream.

pub mod auth;
pub mod frames;
pub mod guard;
pub mod history;
pub mod metrics;
pub mod recent;
pub mod routes;

use crate::daemon::counters::Counters;
use crate::daemon::observe::Watchers;
use auth::Token;
use frames::FrameCache;
use history::{CoverageHistory, FpsMeter};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime};
use tokio::sync::broadcast::error::RecvError;
use tokio::time::Instant;

/// The page's refresh interval: the live stream's events are at least
/// this far apart and each kind of picture is encoded at most this often.
pub const REFRESH: Duration = Duration::from_millis(500);

/// What the server is told at start.
#[derive(Debug, Clone)]
pub struct WebSettings {
    pub listen: SocketAddr,
    pub token: Option<Token>,
    pub max_connections: usize,
    pub watchers: Watchers,
    pub counters: Arc<Counters>,
    /// The camera device, or "simulated".
    pub camera: String,
    /// The pan unit's device, or "simulated".
    pub pan_unit: String,
    pub output_dir: PathBuf,
}

/// What the watcher task keeps for the page.
#[derive(Debug, Default)]
pub struct Tracked {
    pub fps: FpsMeter,
    pub coverage: CoverageHistory,
    /// The latest lens coverage, fraction.
    pub lens_coverage: Option<f64>,
    pub needs_cleaning: Option<bool>,
    /// The events stage's lens health, once it said any (then the frames'
    /// own noise fractions are no longer used).
    pub lens: Option<crate::events::LensHealth>,
    pub events: recent::RecentEvents,
}

/// Shared by every request.
#[derive(Debug)]
pub struct WebState {
    pub settings: WebSettings,
    pub cache: FrameCache,
    pub tracked: Mutex<Tracked>,
    pub started: Instant,
}

impl WebState {
    pub fn tracked(&self) -> std::sync::MutexGuard<'_, Tracked> {
        self.tracked.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// A bound server, not yet serving.
#[derive(Debug)]
pub struct Server {
    listener: tokio::net::TcpListener,
    state: Arc<WebState>,
}

impl Server {
    /// Binds the address; the error is one line saying what to do.
    pub async fn bind(settings: WebSettings) -> Result<Server, String> {
        let listen = settings.listen;
        let listener = tokio::net::TcpListener::bind(listen).await.map_err(|e| {
            format!(
                "http.listen {listen}: cannot listen there: {e}; pick a free address (--http ADDR)"
            )
        })?;
        let state = Arc::new(WebState {
            settings,
            cache: FrameCache::new(REFRESH),
            tracked: Mutex::new(Tracked::default()),
            started: Instant::now(),
        });
        Ok(Server { listener, state })
    }

    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.listener.local_addr()
    }

    /// Serves until the runtime stops, and tracks the frames for the page.
    pub fn spawn(self) {
        let state = self.state.clone();
        tokio::spawn(track(state.clone()));
        let listener = guard::GuardedListener::new(self.listener, state.settings.max_connections);
        let app = routes::router(state);
        tokio::spawn(async move {
            if let Err(e) = axum::serve(listener, app).await {
                tracing::warn!(error = %e, "http: the server stopped");
            }
        });
    }
}

/// Follows every written frame (the frame rate), the events and the lens
/// health (the coverage history).
async fn track(state: Arc<WebState>) {
    let watchers = &state.settings.watchers;
    let (mut frames, mut events, mut lens) =
        (watchers.frames(), watchers.events(), watchers.lens());
    loop {
        tokio::select! {
            frame = frames.recv() => match frame {
                Ok(frame) => {
                    let mut t = state.tracked();
                    t.fps.frame(state.started.elapsed());
                    // The frame's own noise fraction until the lens
                    // tracker says more.
                    if let (None, Some(coverage)) = (&t.lens, frame.record.noise_fraction) {
                        t.lens_coverage = Some(coverage);
                        t.coverage.record(unix_seconds(frame.wall_time), coverage);
                    }
                }
                Err(RecvError::Lagged(_)) => {}
                Err(RecvError::Closed) => return,
            },
            message = events.recv() => match message {
                Ok(message) => state.tracked().events.record(&message),
                Err(RecvError::Lagged(_)) => {}
                Err(RecvError::Closed) => return,
            },
            changed = lens.changed() => {
                if changed.is_err() {
                    return;
                }
                let health = lens.borrow_and_update().clone();
                if let Some(health) = health {
                    let mut t = state.tracked();
                    t.lens_coverage = Some(health.coverage);
                    t.needs_cleaning = Some(health.needs_cleaning);
                    t.coverage.record(health.time.max(0.0) as u64, health.coverage);
                    t.lens = Some(health);
                }
            }
        }
    }
}

pub fn unix_seconds(t: SystemTime) -> u64 {
    t.duration_since(SystemTime::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

/// Starts the server `config.http` asks for, if any: reads the token,
/// binds, serves. Called before the hardware opens, so that a bad address
/// or token file stops the daemon at once with one line.
pub async fn start_from_config(
    config: &crate::daemon::config::Config,
    simulate: bool,
    watchers: &Watchers,
    counters: &Arc<Counters>,
) -> Result<Option<SocketAddr>, crate::Failure> {
    use crate::Failure;
    let Some(listen) = config.http.listen else {
        return Ok(None);
    };
    let token = config
        .http
        .token_file
        .as_deref()
        .map(Token::read)
        .transpose()
        .map_err(|m| Failure::new(Failure::CONFIG, m))?;
    let device = |d: &Option<String>| match (simulate, d) {
        (true, _) | (false, None) => "simulated".to_string(),
        (false, Some(d)) => d.clone(),
    };
    let server = Server::bind(WebSettings {
        listen,
        token,
        max_connections: config.http.max_connections,
        watchers: watchers.clone(),
        counters: counters.clone(),
        camera: device(&config.camera.device),
        pan_unit: device(&config.pan.device),
        output_dir: config.output.dir.clone(),
    })
    .await
    .map_err(|m| Failure::new(Failure::CONFIG, m))?;
    let addr = server.local_addr().unwrap_or(listen);
    tracing::info!(address = %addr, "http: serving the live view and /metrics");
    server.spawn();
    Ok(Some(addr))
}
