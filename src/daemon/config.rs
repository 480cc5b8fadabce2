//! The daemon's configuration: a TOML file, command-line flags over it,
//! defaults under both. Every error names the key, e.g.
//! `pan.angle_deg: must be between 0.5 and 20 degrees, got 90`.
//!
//! `deploy/wiperd.toml` lists every option with its default; a test loads it.

use super::events_stage::config::{EventsConfig, HooksConfig, LensConfig, MqttConfig};
use super::output::{ImageFormat, OutputSettings, SaveMode};
use super::retention::Limits;
use crate::pipeline::{CameraModel, Params};
use serde::Deserialize;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::Duration;
use toml::Spanned;
use toml::de::{DeTable, DeValue, ValueDeserializer};
use wiperd_hal::ptz::PtzSettings;
use wiperd_hal::sim::scene::SceneConfig;
use wiperd_hal::v4l2::V4l2Settings;

/// Everything the daemon can be told.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Config {
    pub camera: CameraConfig,
    pub pan: PanConfig,
    pub ptz: PtzSettings,
    pub pipeline: PipelineConfig,
    pub output: OutputConfig,
    pub simulate: SimulateConfig,
    pub service: ServiceConfig,
    // Issue 15: events, lens health, MQTT, hooks.
    pub events: EventsConfig,
    pub lens: LensConfig,
    pub mqtt: MqttConfig,
    pub hooks: HooksConfig,
    pub http: HttpConfig,
}

/// `[http]`: the read-only web view and Prometheus metrics (off unless
/// `listen` is set, or `--http`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HttpConfig {
    /// Address to serve on, e.g. `127.0.0.1:8780`; unset: no server.
    pub listen: Option<std::net::SocketAddr>,
    /// A file holding the token every request must carry (`Authorization:
    /// Bearer TOKEN` or `?token=TOKEN`); required to listen on anything
    /// but loopback.
    pub token_file: Option<PathBuf>,
    /// Connections served at once; more are closed on arrival.
    pub max_connections: usize,
}

impl Default for HttpConfig {
    fn default() -> Self {
        HttpConfig {
            listen: None,
            token_file: None,
            max_connections: 64,
        }
    }
}

/// `[service]`: the daemon process itself.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServiceConfig {
    /// After SIGTERM or SIGINT, how long the stages may take to write what
    /// they hold, seconds. Keep it below the unit's `TimeoutStopSec=`
    /// (15 s), which kills the process after that long.
    pub stop_timeout_s: f64,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig {
            stop_timeout_s: 10.0,
        }
    }
}

impl ServiceConfig {
    pub fn stop_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.stop_timeout_s)
    }
}

/// `[camera]`: the V4L2 capture settings and the lens model.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraConfig {
    /// The V4L2 device, e.g. `/dev/video0` (`--device`).
    pub device: Option<String>,
    /// Image distance f in pixels at the configured width.
    pub focal_px: f64,
    /// Radial distortion, OpenCV's normalised convention.
    pub k1: f64,
    /// Correct cos⁴ shading.
    pub shading: bool,
    /// width, height, fps, pixel_format, buffers, timeout_ms.
    pub capture: V4l2Settings,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            device: None,
            focal_px: 560.0,
            k1: 0.0,
            shading: true,
            capture: V4l2Settings::default(),
        }
    }
}

/// The `[camera]` keys that are not V4L2 settings.
#[derive(Debug, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct CameraLens {
    device: Option<String>,
    focal_px: f64,
    k1: f64,
    shading: bool,
}

impl Default for CameraLens {
    fn default() -> Self {
        let d = CameraConfig::default();
        CameraLens {
            device: d.device,
            focal_px: d.focal_px,
            k1: d.k1,
            shading: d.shading,
        }
    }
}

const LENS_KEYS: [&str; 4] = ["device", "focal_px", "k1", "shading"];

/// `[pan]`: where the pan unit is and how the cycle pans.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PanConfig {
    /// The pan unit: its serial port, e.g. `/dev/ttyUSB0`, or a URL
    /// (`visca-ip://HOST[:PORT]`, `visca-tcp://HOST:PORT`,
    /// `visca-udp://HOST:PORT`, `pelco-d-tcp://HOST:PORT`) whose scheme sets
    /// `ptz.protocol` (`--ptz`).
    pub device: Option<String>,
    /// The pan between the two frames of a pair, degrees (positive: left).
    pub angle_deg: f64,
    /// The first of the two positions, degrees.
    pub home_deg: f64,
    /// Shortest time from one capture to the next, milliseconds (0: as fast
    /// as the pan unit moves).
    pub interval_ms: u64,
}

impl Default for PanConfig {
    fn default() -> Self {
        PanConfig {
            device: None,
            angle_deg: 5.0,
            home_deg: 0.0,
            interval_ms: 0,
        }
    }
}

/// `[pipeline]`: restoration thresholds.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PipelineConfig {
    /// T1, RGB distance; unset: chosen from each pair.
    pub t1: Option<f32>,
    /// T2, existence-rate threshold; unset: chosen from each pair.
    pub t2: Option<f32>,
    /// Half-width of the angle search around the commanded angle, degrees.
    pub search_range_deg: f64,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        let p = Params::default();
        PipelineConfig {
            t1: p.t1,
            t2: p.t2,
            search_range_deg: p.search_range_deg,
        }
    }
}

impl PipelineConfig {
    pub fn params(&self) -> Params {
        Params {
            t1: self.t1,
            t2: self.t2,
            search_range_deg: self.search_range_deg,
        }
    }
}

/// `[output]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OutputConfig {
    /// Where frames and `frames.jsonl` go (`--output`).
    pub dir: PathBuf,
    pub format: ImageFormat,
    /// 1..=100, for `format = "jpeg"`.
    pub jpeg_quality: u8,
    /// Frames waiting to be written before new ones are dropped.
    pub queue_frames: usize,
    /// Also keep each captured frame, unaltered, as `…-raw.png` beside the
    /// restored one (named as `raw_file` in its `frames.jsonl` line).
    pub raw: bool,
    /// Which frames' images are saved: `all`, or `events` (the frames of
    /// events, with a pre-roll, and keyframes). Every frame keeps its
    /// `frames.jsonl` line.
    pub save: SaveMode,
    /// With `save = "events"`: one frame saved every this many seconds,
    /// events or not.
    pub keyframe_interval_s: f64,
    pub retention: RetentionConfig,
}

impl Default for OutputConfig {
    fn default() -> Self {
        OutputConfig {
            dir: PathBuf::from("/var/lib/wiperd"),
            // With save = "events", what keeps a week on a 32 GB card at
            // 1280x720 (deploy/README.md, "How much disk it takes").
            format: ImageFormat::Jpeg,
            jpeg_quality: 75,
            queue_frames: 16,
            raw: false,
            save: SaveMode::Events,
            keyframe_interval_s: 60.0,
            retention: RetentionConfig::default(),
        }
    }
}

impl OutputConfig {
    pub fn settings(&self) -> OutputSettings {
        OutputSettings {
            format: self.format,
            jpeg_quality: self.jpeg_quality,
            limits: self.retention.limits(),
            raw: self.raw,
            save: self.save,
            keyframe_interval: Duration::from_secs_f64(self.keyframe_interval_s),
        }
    }
}

/// `[output.retention]`; 0 turns a limit off.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RetentionConfig {
    /// Most bytes of frames kept.
    pub max_bytes: u64,
    /// Free bytes left on the file system.
    pub min_free_bytes: u64,
    /// Oldest frame kept, days.
    pub max_age_days: f64,
}

impl Default for RetentionConfig {
    fn default() -> Self {
        RetentionConfig {
            max_bytes: 0,
            min_free_bytes: 256 * 1024 * 1024,
            max_age_days: 30.0,
        }
    }
}

impl RetentionConfig {
    pub fn limits(&self) -> Limits {
        let nonzero = |b: u64| (b > 0).then_some(b);
        Limits {
            max_bytes: nonzero(self.max_bytes),
            min_free_bytes: nonzero(self.min_free_bytes),
            max_age: (self.max_age_days > 0.0)
                .then(|| Duration::from_secs_f64(self.max_age_days * 86_400.0)),
            // A pass deletes 1 % below a crossed limit, so that it (and the
            // rewrite of frames.jsonl) comes once per 1 % of turnover.
            hysteresis: RETENTION_HYSTERESIS,
        }
    }
}

/// How far below a crossed limit retention deletes, as a fraction.
const RETENTION_HYSTERESIS: f64 = 0.01;

/// `[simulate]`: the simulated rig of `--simulate`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimulateConfig {
    /// Simulated camera frame rate.
    pub fps: f64,
    /// Mechanical offset of the simulated pan unit, degrees: the true
    /// angle differs from the commanded one by this.
    pub pan_error_deg: f64,
    /// The scene: photo, size, lens, drops, mud, walkers, seed.
    pub scene: SceneConfig,
}

impl Default for SimulateConfig {
    fn default() -> Self {
        SimulateConfig {
            fps: 30.0,
            pan_error_deg: 0.0,
            scene: SceneConfig::default(),
        }
    }
}

/// The file without `[camera]`, which is split by hand (see [`parse`]).
#[derive(Debug, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct FileRest {
    pan: PanConfig,
    ptz: PtzSettings,
    pipeline: PipelineConfig,
    output: OutputConfig,
    simulate: SimulateConfig,
    service: ServiceConfig,
    events: EventsConfig,
    lens: LensConfig,
    mqtt: MqttConfig,
    hooks: HooksConfig,
    http: HttpConfig,
}

impl Default for FileRest {
    fn default() -> Self {
        let c = Config::default();
        FileRest {
            pan: c.pan,
            ptz: c.ptz,
            pipeline: c.pipeline,
            output: c.output,
            simulate: c.simulate,
            service: c.service,
            events: c.events,
            lens: c.lens,
            mqtt: c.mqtt,
            hooks: c.hooks,
            http: c.http,
        }
    }
}

/// The largest config file read, bytes: the shipped one, every option
/// commented, is under 10 KB.
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// Parses a config file's text. The error is `key: problem`, the key found
/// from where toml says the problem is (its span) in the parsed document;
/// `line N: problem` where no key holds it (a syntax error).
pub fn parse(text: &str) -> Result<Config, String> {
    let document = DeTable::parse(text).map_err(|e| locate(text, None, &e))?;
    let whole = document.get_ref().clone();
    let fail = |e: toml::de::Error| locate(text, Some(&whole), &e);
    let span = document.span();
    // `[camera]` mixes the lens keys with the V4L2 driver's own settings
    // struct; serde cannot flatten a struct that denies unknown keys, so
    // split it, keeping every value's place in the text.
    let (mut lens, mut capture, mut rest) = (DeTable::new(), DeTable::new(), DeTable::new());
    let mut camera_span = span.clone();
    for (key, value) in document.into_inner() {
        if key.get_ref() != "camera" {
            rest.insert(key, value);
            continue;
        }
        camera_span = value.span();
        let DeValue::Table(table) = value.into_inner() else {
            return Err(format!(
                "camera: must be a table, on line {}",
                line_of(text, camera_span.start)
            ));
        };
        for (k, v) in table {
            if LENS_KEYS.contains(&k.get_ref().as_ref()) {
                lens.insert(k, v);
            } else {
                capture.insert(k, v);
            }
        }
    }
    let rest: FileRest = from_table(rest, span).map_err(fail)?;
    let lens: CameraLens = from_table(lens, camera_span.clone()).map_err(fail)?;
    let capture: V4l2Settings = from_table(capture, camera_span).map_err(|e| {
        let message = fail(e);
        // The driver's struct does not know the lens keys; list them too.
        if message.contains("unknown field") {
            format!(
                "{message} (or one of the lens keys {})",
                LENS_KEYS.join(", ")
            )
        } else {
            message
        }
    })?;
    let mut ptz = rest.ptz;
    if !has_key(&whole, "ptz", "protocol")
        && let Some(scheme) = rest
            .pan
            .device
            .as_deref()
            .and_then(|device| wiperd_hal::transport::Endpoint::parse(device).ok())
            .and_then(|endpoint| endpoint.protocol())
    {
        // No protocol written: the URL's scheme says it.
        ptz.protocol = scheme;
    }
    Ok(Config {
        camera: CameraConfig {
            device: lens.device,
            focal_px: lens.focal_px,
            k1: lens.k1,
            shading: lens.shading,
            capture,
        },
        pan: rest.pan,
        ptz,
        pipeline: rest.pipeline,
        output: rest.output,
        simulate: rest.simulate,
        service: rest.service,
        events: rest.events,
        lens: rest.lens,
        mqtt: rest.mqtt,
        hooks: rest.hooks,
        http: rest.http,
    })
}

/// Whether the document sets `section.key`.
fn has_key(document: &DeTable<'_>, section: &str, key: &str) -> bool {
    match document.get(section).map(|v| v.get_ref()) {
        Some(DeValue::Table(table)) => table.contains_key(key),
        _ => false,
    }
}

fn from_table<T: serde::de::DeserializeOwned>(
    table: DeTable<'_>,
    span: std::ops::Range<usize>,
) -> Result<T, toml::de::Error> {
    T::deserialize(ValueDeserializer::from(Spanned::new(
        span,
        DeValue::Table(table),
    )))
}

/// Reads, parses and validates a config file. The error is the whole
/// one-line message, e.g. `config /etc/wiperd/wiperd.toml: pan.angle_deg: ...`.
pub fn load(path: &Path) -> Result<Config, String> {
    let fail = |m: String| format!("config {}: {m}", path.display());
    let mut text = String::new();
    std::fs::File::open(path)
        .and_then(|f| f.take(MAX_CONFIG_BYTES + 1).read_to_string(&mut text))
        .map_err(|e| fail(format!("cannot read it: {e}; check --config")))?;
    if text.len() as u64 > MAX_CONFIG_BYTES {
        return Err(fail(format!(
            "larger than {MAX_CONFIG_BYTES} bytes, the largest config file read; check --config"
        )));
    }
    let config = parse(&text).map_err(fail)?;
    config.validate().map_err(fail)?;
    Ok(config)
}

/// The 1-based line of byte `offset` in `text`.
fn line_of(text: &str, offset: usize) -> usize {
    text.as_bytes()[..offset.min(text.len())]
        .iter()
        .filter(|&&b| b == b'\n')
        .count()
        + 1
}

/// `section.key: problem` for an error whose span lies in a key or value of
/// `document`, else `line N: problem`.
fn locate(text: &str, document: Option<&DeTable<'_>>, e: &toml::de::Error) -> String {
    let message = e.message().trim().replace('\n', " ");
    let Some(span) = e.span() else {
        return message;
    };
    match document.and_then(|d| key_path(d, &span)) {
        Some(path) => format!("{}: {message}", path.join(".")),
        None => format!("line {}: {message}", line_of(text, span.start)),
    }
}

/// The dotted path of the innermost key whose name or value covers `span`.
fn key_path(table: &DeTable<'_>, span: &std::ops::Range<usize>) -> Option<Vec<String>> {
    let covers = |s: std::ops::Range<usize>| s.start <= span.start && span.end <= s.end;
    for (key, value) in table {
        let name = key.get_ref().to_string();
        let inner = match value.get_ref() {
            DeValue::Table(t) => key_path(t, span),
            DeValue::Array(items) => items.iter().find_map(|item| match item.get_ref() {
                DeValue::Table(t) => key_path(t, span),
                _ => None,
            }),
            _ => None,
        };
        if let Some(mut rest) = inner {
            rest.insert(0, name);
            return Some(rest);
        }
        if covers(key.span()) || covers(value.span()) {
            return Some(vec![name]);
        }
    }
    None
}

impl Config {
    /// Checks every value; the error names the key.
    pub fn validate(&self) -> Result<(), String> {
        let c = &self.camera;
        c.capture.validate().map_err(|m| format!("camera.{m}"))?;
        // Size, focal length and k1 as every command checks them.
        self.camera_model()
            .validate()
            .map_err(|e| e.named(&format!("camera.{}", e.param.key())))?;
        let p = &self.pan;
        if !(p.angle_deg.is_finite() && (0.5..=20.0).contains(&p.angle_deg.abs())) {
            return Err(format!(
                "pan.angle_deg: must be between 0.5 and 20 degrees (negative pans right), got {}",
                p.angle_deg
            ));
        }
        if !(p.home_deg.is_finite() && p.home_deg.abs() <= 360.0) {
            return Err(format!(
                "pan.home_deg: must be between -360 and 360 degrees, got {}",
                p.home_deg
            ));
        }
        if p.interval_ms > 3_600_000 {
            return Err(format!(
                "pan.interval_ms: must be at most 3600000 (an hour), got {}",
                p.interval_ms
            ));
        }
        self.ptz.validate().map_err(|m| format!("ptz.{m}"))?;
        if let Some(device) = &self.pan.device {
            wiperd_hal::transport::Endpoint::parse(device)
                .and_then(|endpoint| endpoint.check_protocol(self.ptz.protocol))
                .map_err(|m| format!("pan.device: {m}"))?;
        }
        self.pipeline
            .params()
            .validate()
            .map_err(|e| e.named(&format!("pipeline.{}", e.param.key())))?;
        let o = &self.output;
        if o.dir.as_os_str().is_empty() {
            return Err("output.dir: must not be empty".to_string());
        }
        if !(1..=100).contains(&o.jpeg_quality) {
            return Err(format!(
                "output.jpeg_quality: must be 1..=100, got {}",
                o.jpeg_quality
            ));
        }
        if !(o.keyframe_interval_s.is_finite() && (0.1..=86_400.0).contains(&o.keyframe_interval_s))
        {
            return Err(format!(
                "output.keyframe_interval_s: must be between 0.1 and 86400 seconds, got {}",
                o.keyframe_interval_s
            ));
        }
        if !(1..=1024).contains(&o.queue_frames) {
            return Err(format!(
                "output.queue_frames: must be 1..=1024, got {}",
                o.queue_frames
            ));
        }
        let r = &o.retention;
        if !(r.max_age_days.is_finite() && (0.0..=36_500.0).contains(&r.max_age_days)) {
            return Err(format!(
                "output.retention.max_age_days: must be 0 (keep forever) to 36500, got {}",
                r.max_age_days
            ));
        }
        let t = self.service.stop_timeout_s;
        if !(t.is_finite() && (0.0..=3600.0).contains(&t)) {
            return Err(format!(
                "service.stop_timeout_s: must be 0 to 3600 seconds (below the unit's TimeoutStopSec=), got {t}"
            ));
        }
        let h = &self.http;
        if let Some(addr) = h.listen
            && !addr.ip().is_loopback()
            && h.token_file.is_none()
        {
            return Err(format!(
                "http.token_file: required to listen on {addr}, which is not loopback; set [http] token_file or listen on 127.0.0.1"
            ));
        }
        if !(1..=4096).contains(&h.max_connections) {
            return Err(format!(
                "http.max_connections: must be 1..=4096, got {}",
                h.max_connections
            ));
        }
        let s = &self.simulate;
        if !(s.fps.is_finite() && s.fps >= 1.0 && s.fps <= 240.0) {
            return Err(format!("simulate.fps: must be 1 to 240, got {}", s.fps));
        }
        if !(s.pan_error_deg.is_finite() && s.pan_error_deg.abs() <= 5.0) {
            return Err(format!(
                "simulate.pan_error_deg: must be between -5 and 5 degrees, got {}",
                s.pan_error_deg
            ));
        }
        s.scene
            .validate()
            .map_err(|e| format!("simulate.scene: {e}"))?;
        // Before the scene is built, so that a focal length too short for
        // the frame is named as such, not as the k1 it then cannot use.
        self.simulated_camera_model()
            .validate()
            .map_err(|e| e.named(&format!("simulate.scene.{}", e.param.key())))?;
        if s.scene.max_pan_deg < (p.home_deg.abs() + p.angle_deg.abs()) {
            return Err(format!(
                "simulate.scene.max_pan_deg: must cover pan.home_deg + pan.angle_deg ({}), got {}",
                p.home_deg.abs() + p.angle_deg.abs(),
                s.scene.max_pan_deg
            ));
        }
        super::events_stage::config::validate(&self.events, &self.lens, &self.mqtt, &self.hooks)?;
        Ok(())
    }

    /// The camera model the pipeline uses for the real camera.
    pub fn camera_model(&self) -> CameraModel {
        CameraModel {
            width: self.camera.capture.width,
            height: self.camera.capture.height,
            focal_px: self.camera.focal_px,
            k1: self.camera.k1,
            shading: self.camera.shading,
        }
    }

    /// The camera model of the simulated camera.
    pub fn simulated_camera_model(&self) -> CameraModel {
        let s = &self.simulate.scene;
        CameraModel {
            width: s.width,
            height: s.height,
            focal_px: s.focal_px,
            k1: s.k1,
            shading: s.shading,
        }
    }

    /// The keys that differ between `self` and `new` and only take effect
    /// after a restart.
    pub fn needs_restart(&self, new: &Config) -> Vec<&'static str> {
        let mut keys = Vec::new();
        if self.camera != new.camera {
            keys.push("camera");
        }
        if self.pan.device != new.pan.device || self.pan.home_deg != new.pan.home_deg {
            keys.push("pan.device/pan.home_deg");
        }
        if self.ptz != new.ptz {
            keys.push("ptz");
        }
        if self.output.dir != new.output.dir || self.output.queue_frames != new.output.queue_frames
        {
            keys.push("output.dir/output.queue_frames");
        }
        if self.simulate != new.simulate {
            keys.push("simulate");
        }
        if self.service != new.service {
            keys.push("service");
        }
        if self.events != new.events
            || self.lens != new.lens
            || self.mqtt != new.mqtt
            || self.hooks != new.hooks
        {
            keys.push("events/lens/mqtt/hooks");
        }
        if self.http != new.http {
            keys.push("http");
        }
        keys
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn http_is_off_by_default_and_a_non_loopback_listen_needs_a_token_file() {
        assert_eq!(Config::default().http.listen, None);
        let local = parse("[http]\nlisten = \"127.0.0.1:8780\"").unwrap();
        local.validate().unwrap();
        let open = parse("[http]\nlisten = \"0.0.0.0:8780\"").unwrap();
        let err = open.validate().unwrap_err();
        assert!(err.starts_with("http.token_file: required"), "{err}");
        let with_token =
            parse("[http]\nlisten = \"0.0.0.0:8780\"\ntoken_file = \"/etc/wiperd/token\"").unwrap();
        with_token.validate().unwrap();
        let err = parse("[http]\nlisten = \"nowhere\"").unwrap_err();
        assert!(err.starts_with("http.listen:"), "{err}");
    }

    #[test]
    fn empty_file_is_the_defaults() {
        assert_eq!(parse("").unwrap(), Config::default());
        Config::default().validate().unwrap();
    }

    #[test]
    fn reads_every_section() {
        let c = parse(
            r#"
            [camera]
            device = "/dev/video2"
            width = 320
            height = 240
            focal_px = 300.5
            k1 = -0.1
            [pan]
            angle_deg = -4
            [ptz]
            protocol = "visca"
            baud = 38400
            [pipeline]
            t1 = 30.0
            [output]
            format = "jpeg"
            [output.retention]
            max_bytes = 1000000
            [simulate.scene]
            photo = "rocket"
            walkers = 2
            "#,
        )
        .unwrap();
        assert_eq!(c.camera.device.as_deref(), Some("/dev/video2"));
        assert_eq!(
            (c.camera.capture.width, c.camera.capture.height),
            (320, 240)
        );
        assert_eq!(c.camera.focal_px, 300.5);
        assert_eq!(c.pan.angle_deg, -4.0);
        assert_eq!(c.ptz.baud, 38400);
        assert_eq!(c.ptz.protocol, wiperd_hal::ptz::Protocol::Visca);
        assert_eq!(c.pipeline.t1, Some(30.0));
        assert_eq!(c.output.format, ImageFormat::Jpeg);
        assert_eq!(c.output.retention.limits().max_bytes, Some(1_000_000));
        assert_eq!(c.simulate.scene.walkers, 2);
        c.validate().unwrap();
    }

    fn error(text: &str) -> String {
        match parse(text) {
            Ok(c) => c.validate().unwrap_err(),
            Err(e) => e,
        }
    }

    #[test]
    fn a_pan_unit_url_sets_the_protocol_unless_it_is_written() {
        use wiperd_hal::ptz::Protocol;
        let c = parse("[pan]\ndevice = \"visca-ip://cam.local\"\n").unwrap();
        c.validate().unwrap();
        assert_eq!(c.ptz.protocol, Protocol::Visca);
        let c = parse("[pan]\ndevice = \"pelco-d-tcp://10.0.0.9:4001\"\n").unwrap();
        assert_eq!(c.ptz.protocol, Protocol::PelcoD);
        let agreeing = "[pan]\ndevice = \"visca-tcp://cam:5678\"\n[ptz]\nprotocol = \"visca\"\n";
        parse(agreeing).unwrap().validate().unwrap();
        let contradicting =
            error("[pan]\ndevice = \"visca-ip://cam\"\n[ptz]\nprotocol = \"pelco-d\"\n");
        assert!(
            contradicting.starts_with("pan.device: visca-ip://cam:52381 speaks visca"),
            "{contradicting}"
        );
        assert!(error("[pan]\ndevice = \"visca-tcp://cam\"\n").starts_with("pan.device: "));
        // A tty path leaves the protocol as written, or the default.
        let c = parse("[pan]\ndevice = \"/dev/ttyUSB0\"\n").unwrap();
        assert_eq!(c.ptz.protocol, Protocol::PelcoD);
    }

    #[test]
    fn errors_name_the_key() {
        assert!(
            error("[pan]\nangle_deg = 90\n")
                .starts_with("pan.angle_deg: must be between 0.5 and 20")
        );
        assert!(error("[pan]\nangel_deg = 5\n").starts_with("pan.angel_deg: unknown field"));
        assert!(error("[pan]\nangle_deg = \"five\"\n").starts_with("pan.angle_deg: invalid type"));
        assert!(error("[camera]\nwidht = 640\n").starts_with("camera.widht: unknown field"));
        assert!(error("[camera]\nk1 = \"x\"\n").starts_with("camera.k1: invalid type"));
        assert!(error("[camera]\nwidth = 0\n").starts_with("camera.width"));
        assert!(error("[ptz]\nbaud = 1234\n").starts_with("ptz.baud:"));
        assert!(error("[output]\njpeg_quality = 300\n").starts_with("output.jpeg_quality:"));
        for bad in ["0.0", "-5.0", "nan", "100000.0"] {
            let e = error(&format!("[output]\nkeyframe_interval_s = {bad}\n"));
            assert!(e.starts_with("output.keyframe_interval_s:"), "{e}");
            assert!(!e.contains('\n'), "{e}");
        }
        let e = error("[output]\nsave = \"some\"\n");
        assert!(e.contains("output.save"), "{e}");
        assert!(e.contains("events"), "{e}");
        assert!(
            error("[output.retention]\nmax_age_days = -1\n")
                .starts_with("output.retention.max_age_days:")
        );
        assert!(error("[pipeline]\nt2 = 3\n").starts_with("pipeline.t2:"));
        assert!(error("[simulat]\n").starts_with("simulat: unknown field"));
        assert!(error("[simulate.scene]\nwidth = 10\n").starts_with("simulate.scene:"));
        assert!(error("[pan\n").starts_with("line 1:"));
    }

    #[test]
    fn key_paths_come_from_where_the_problem_is() {
        let cases = [
            ("[simulate.scene]\nphoto = 5\n", "simulate.scene.photo: "),
            (
                "[output.retention]\nmax_bytes = \"x\"\n",
                "output.retention.max_bytes: ",
            ),
            ("pan = { angle_deg = \"x\" }\n", "pan.angle_deg: "),
            ("pan = 5\n", "pan: "),
            ("[camera]\nshading = 1\n", "camera.shading: "),
            ("[camera]\nbuffers = \"many\"\n", "camera.buffers: "),
            ("[ptz]\nprotocol = \"morse\"\n", "ptz.protocol: "),
            ("camera = 3\n", "camera: must be a table"),
            ("\n\n[pan]\nangle_deg = = 5\n", "line 4: "),
        ];
        for (text, want) in cases {
            let got = error(text);
            assert!(got.starts_with(want), "{text:?}: {got}");
            assert_eq!(got.lines().count(), 1, "{got}");
        }
    }

    #[test]
    fn calibration_ranges_are_the_pipelines() {
        let e = error("[camera]\nfocal_px = 1\n");
        assert!(
            e.starts_with("camera.focal_px: must be 85.7 to 36668 pixels"),
            "{e}"
        );
        let e = error("[camera]\nk1 = 1e308\n");
        assert_eq!(e, "camera.k1: must be between -1 and 1, got 1e308");
        let e = error("[camera]\nwidth = 8192\nheight = 8192\nfocal_px = 5000\n");
        assert!(e.starts_with("camera.height: a 8192x8192 frame has"), "{e}");
        assert!(error("[pipeline]\nt1 = 0\n").starts_with("pipeline.t1: must be an RGB distance"));
        // The same wording as the flags (`--t2: must be ...`).
        let flag = crate::pipeline::Params {
            t2: Some(3.0),
            ..Default::default()
        }
        .validate()
        .unwrap_err();
        assert_eq!(error("[pipeline]\nt2 = 3\n"), flag.named("pipeline.t2"));
    }

    #[test]
    fn a_scene_focal_length_too_short_is_reported_as_itself() {
        // At 50 px the scene's default k1 (-0.06) folds inside the frame;
        // the focal length is what is wrong, and is named.
        let e = error("[simulate.scene]\nfocal_px = 50\n");
        assert!(e.starts_with("simulate.scene.focal_px: must be"), "{e}");
        assert!(!e.contains("k1"), "{e}");
    }

    #[test]
    fn huge_and_endless_config_files_are_refused_in_one_line() {
        let e = load(Path::new("/dev/zero")).unwrap_err();
        assert_eq!(
            e,
            "config /dev/zero: larger than 1048576 bytes, the largest config file read; check --config"
        );
        let dir = tempfile::tempdir().unwrap();
        let big = dir.path().join("big.toml");
        // Valid TOML, all comments, one byte over the limit.
        let mut text = "# wiperd\n".repeat((MAX_CONFIG_BYTES / 9) as usize + 1);
        text.truncate(MAX_CONFIG_BYTES as usize + 1);
        std::fs::write(&big, &text).unwrap();
        assert!(
            load(&big)
                .unwrap_err()
                .contains("larger than 1048576 bytes")
        );
        text.truncate(MAX_CONFIG_BYTES as usize - 9);
        std::fs::write(&big, &text).unwrap();
        assert_eq!(load(&big).unwrap(), Config::default());
    }

    /// The shape every parse or validation error has: `a.b.c: problem` or
    /// `line N: problem`, on one line.
    fn well_formed(e: &str) -> bool {
        let Some((head, problem)) = e.split_once(": ") else {
            return false;
        };
        let keyed = !head.is_empty()
            && head
                .split('.')
                .all(|k| !k.is_empty() && !k.contains(char::is_whitespace));
        let lined = head
            .strip_prefix("line ")
            .is_some_and(|n| n.parse::<usize>().is_ok());
        (keyed || lined) && !problem.is_empty() && !e.contains('\n')
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(400))]

        /// Any text: parsed or refused with a key or a line, never a panic.
        #[test]
        fn random_text_never_panics(text in "(\\PC|\n|\\[|\\]|=|\"|\\.){0,200}") {
            if let Err(e) = parse(&text).and_then(|c| c.validate()) {
                proptest::prop_assert!(well_formed(&e), "{e:?}");
            }
        }

        /// The shipped file with a byte replaced, a line dropped or a value
        /// swapped for another of a different type.
        #[test]
        fn mutated_configs_never_panic(
            at in 0usize..SHIPPED.len(),
            byte in proptest::prelude::any::<u8>(),
            line in 0usize..200,
            value in proptest::prop_oneof![
                proptest::prelude::Just("-1"), proptest::prelude::Just("1e308"),
                proptest::prelude::Just("\"x\""), proptest::prelude::Just("nan"),
                proptest::prelude::Just("[1, 2]"), proptest::prelude::Just("{ a = 1 }"),
                proptest::prelude::Just("true"), proptest::prelude::Just("18446744073709551615"),
            ],
        ) {
            let mut bytes = SHIPPED.as_bytes().to_vec();
            bytes[at] = byte;
            let replaced = String::from_utf8_lossy(&bytes).into_owned();
            // Uncomment a line and give its key a strange value.
            let swapped: String = SHIPPED
                .lines()
                .enumerate()
                .map(|(k, l)| {
                    let l = if k == line { l.trim_start_matches(['#', ' ']) } else { l };
                    match l.split_once('=') {
                        Some((key, _)) if k == line => format!("{key}= {value}\n"),
                        _ => format!("{l}\n"),
                    }
                })
                .collect();
            for text in [replaced, swapped] {
                if let Err(e) = parse(&text).and_then(|c| c.validate()) {
                    proptest::prop_assert!(well_formed(&e), "{e:?}");
                }
            }
        }
    }

    #[test]
    fn restart_keys_are_reported() {
        let old = Config::default();
        let mut new = old.clone();
        new.pan.angle_deg = 3.0;
        new.output.format = ImageFormat::Jpeg;
        assert!(old.needs_restart(&new).is_empty());
        new.camera.capture.width = 320;
        new.ptz.baud = 4800;
        assert_eq!(old.needs_restart(&new), vec!["camera", "ptz"]);
    }

    /// The field names a struct that denies unknown keys accepts, from
    /// serde's own "expected one of" message.
    fn fields_of<T: serde::de::DeserializeOwned>() -> Vec<String> {
        let mut probe = toml::Table::new();
        probe.insert("__probe__".into(), toml::Value::Integer(0));
        let message = match toml::Value::Table(probe).try_into::<T>() {
            Ok(_) => panic!("probe accepted"),
            Err(e) => e.message().to_string(),
        };
        let expected = message.split("expected").nth(1).expect("an expected list");
        expected
            .split('`')
            .skip(1)
            .step_by(2)
            .map(str::to_string)
            .collect()
    }

    /// The keys of the shipped file, commented-out ones included, as
    /// `section.key`.
    fn documented_keys(text: &str) -> Vec<String> {
        let mut section = String::new();
        let mut keys = Vec::new();
        for line in text.lines() {
            let line = line.trim();
            let body = line.strip_prefix('#').map(str::trim).unwrap_or(line);
            if let Some(header) = body.strip_prefix('[').and_then(|b| b.strip_suffix(']')) {
                if !line.starts_with('#') {
                    section = header.to_string();
                }
                continue;
            }
            if let Some((key, _)) = body.split_once('=') {
                let key = key.trim();
                if !key.is_empty()
                    && key
                        .chars()
                        .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
                {
                    keys.push(format!("{section}.{key}"));
                }
            }
        }
        keys
    }

    const SHIPPED: &str = include_str!("../../deploy/wiperd.toml");

    /// The drain after SIGTERM must end before systemd kills the process.
    #[test]
    fn stop_timeout_is_below_the_units_timeout_stop_sec() {
        for unit in [
            include_str!("../../systemd/wiperd.service"),
            include_str!("../../systemd/wiperd@.service"),
        ] {
            let secs: f64 = unit
                .lines()
                .find_map(|l| l.strip_prefix("TimeoutStopSec="))
                .and_then(|v| v.trim().strip_suffix('s'))
                .and_then(|v| v.parse().ok())
                .expect("TimeoutStopSec=<n>s in the unit");
            let drain = ServiceConfig::default().stop_timeout_s;
            // The drain, the stages' one second of grace, and a margin.
            assert!(
                drain + 3.0 <= secs,
                "stop_timeout_s {drain} vs TimeoutStopSec={secs}s"
            );
        }
    }

    #[test]
    fn shipped_config_is_the_defaults() {
        assert_eq!(parse(SHIPPED).unwrap(), Config::default());
    }

    #[test]
    fn shipped_config_documents_every_key() {
        let documented = documented_keys(SHIPPED);
        let mut expected = Vec::new();
        let sections: Vec<(&str, Vec<String>)> = vec![
            (
                "camera",
                LENS_KEYS
                    .iter()
                    .map(|s| s.to_string())
                    .chain(fields_of::<V4l2Settings>())
                    .collect(),
            ),
            ("pan", fields_of::<PanConfig>()),
            ("ptz", fields_of::<PtzSettings>()),
            ("pipeline", fields_of::<PipelineConfig>()),
            (
                "output",
                fields_of::<OutputConfig>()
                    .into_iter()
                    .filter(|k| k != "retention")
                    .collect(),
            ),
            ("output.retention", fields_of::<RetentionConfig>()),
            ("service", fields_of::<ServiceConfig>()),
            ("http", fields_of::<HttpConfig>()),
            (
                "simulate",
                fields_of::<SimulateConfig>()
                    .into_iter()
                    .filter(|k| k != "scene")
                    .collect(),
            ),
            ("simulate.scene", fields_of::<SceneConfig>()),
            ("events", fields_of::<EventsConfig>()),
            ("lens", fields_of::<LensConfig>()),
            ("mqtt", fields_of::<MqttConfig>()),
            ("hooks", fields_of::<HooksConfig>()),
        ];
        for (section, fields) in sections {
            expected.extend(fields.into_iter().map(|f| format!("{section}.{f}")));
        }
        for key in &expected {
            assert!(
                documented.contains(key),
                "deploy/wiperd.toml does not document {key}"
            );
        }
        for key in &documented {
            assert!(
                expected.contains(key),
                "deploy/wiperd.toml documents {key}, which is not an option"
            );
        }
    }
}
