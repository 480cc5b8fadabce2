//! The daemon's configuration: a TOML file, command-line flags over it,
//! defaults under both. Every error names the key, e.g.
//! `pan.angle_deg: must be between 0.5 and 20 degrees, got 90`.
//!
//! `deploy/wiperd.toml` lists every option with its default; a test loads it.

use super::output::{ImageFormat, OutputSettings};
use super::retention::Limits;
use crate::pipeline::{CameraModel, Params};
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::time::Duration;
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
    /// The pan unit's serial port, e.g. `/dev/ttyUSB0` (`--ptz`).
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
    pub retention: RetentionConfig,
}

impl Default for OutputConfig {
    fn default() -> Self {
        OutputConfig {
            dir: PathBuf::from("/var/lib/wiperd"),
            format: ImageFormat::Png,
            jpeg_quality: 90,
            queue_frames: 16,
            raw: false,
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
    camera: toml::Table,
    pan: PanConfig,
    ptz: PtzSettings,
    pipeline: PipelineConfig,
    output: OutputConfig,
    simulate: SimulateConfig,
    service: ServiceConfig,
}

impl Default for FileRest {
    fn default() -> Self {
        let c = Config::default();
        FileRest {
            camera: toml::Table::new(),
            pan: c.pan,
            ptz: c.ptz,
            pipeline: c.pipeline,
            output: c.output,
            simulate: c.simulate,
            service: c.service,
        }
    }
}

/// Parses a config file's text. The error is `key: problem`.
pub fn parse(text: &str) -> Result<Config, String> {
    let table: toml::Table = toml::from_str(text).map_err(|e| syntax_error(text, &e))?;
    let rest: FileRest = toml::Value::Table(table)
        .try_into()
        .map_err(|e| describe(&e, ""))?;
    // `[camera]` mixes the lens keys with the V4L2 driver's own settings
    // struct; serde cannot flatten a struct that denies unknown keys, so split.
    let mut capture_table = rest.camera;
    let mut lens_table = toml::Table::new();
    for key in LENS_KEYS {
        if let Some(value) = capture_table.remove(key) {
            lens_table.insert(key.to_string(), value);
        }
    }
    let lens: CameraLens = toml::Value::Table(lens_table)
        .try_into()
        .map_err(|e| describe(&e, "camera"))?;
    let capture: V4l2Settings = toml::Value::Table(capture_table).try_into().map_err(|e| {
        let message = describe(&e, "camera");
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
    Ok(Config {
        camera: CameraConfig {
            device: lens.device,
            focal_px: lens.focal_px,
            k1: lens.k1,
            shading: lens.shading,
            capture,
        },
        pan: rest.pan,
        ptz: rest.ptz,
        pipeline: rest.pipeline,
        output: rest.output,
        simulate: rest.simulate,
        service: rest.service,
    })
}

/// Reads, parses and validates a config file. The error is the whole
/// one-line message, e.g. `config /etc/wiperd/wiperd.toml: pan.angle_deg: ...`.
pub fn load(path: &Path) -> Result<Config, String> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        format!(
            "config {}: cannot read it: {e}; check --config",
            path.display()
        )
    })?;
    let config = parse(&text).map_err(|m| format!("config {}: {m}", path.display()))?;
    config
        .validate()
        .map_err(|m| format!("config {}: {m}", path.display()))?;
    Ok(config)
}

/// `line N: problem` for a TOML syntax error.
fn syntax_error(text: &str, e: &toml::de::Error) -> String {
    let line = e
        .span()
        .map(|s| text[..s.start.min(text.len())].matches('\n').count() + 1);
    let message = e.message().replace('\n', " ");
    match line {
        Some(line) => format!("line {line}: {message}"),
        None => message,
    }
}

/// `section.key: problem` from a deserialisation error, whose text ends
/// with "in `path`" when the problem is inside a table.
fn describe(e: &toml::de::Error, section: &str) -> String {
    let text = e.to_string();
    let mut path = String::new();
    let mut message = Vec::new();
    for line in text.lines().map(str::trim).filter(|l| !l.is_empty()) {
        match line.strip_prefix("in `").and_then(|l| l.strip_suffix('`')) {
            Some(p) => path = p.to_string(),
            None => message.push(line),
        }
    }
    let message = message.join(" ");
    let mut key: Vec<&str> = [section, path.as_str()]
        .into_iter()
        .filter(|s| !s.is_empty())
        .collect();
    let unknown = message
        .strip_prefix("unknown field `")
        .and_then(|m| m.split('`').next());
    key.extend(unknown);
    if key.is_empty() {
        message
    } else {
        format!("{}: {message}", key.join("."))
    }
}

impl Config {
    /// Checks every value; the error names the key.
    pub fn validate(&self) -> Result<(), String> {
        let c = &self.camera;
        c.capture.validate().map_err(|m| format!("camera.{m}"))?;
        if !(c.focal_px.is_finite() && c.focal_px > 0.0 && c.focal_px <= 100_000.0) {
            return Err(format!(
                "camera.focal_px: must be a focal length in pixels above 0, got {}",
                c.focal_px
            ));
        }
        if !(c.k1.is_finite() && c.k1.abs() <= 1.0) {
            return Err(format!("camera.k1: must be between -1 and 1, got {}", c.k1));
        }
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
        let q = &self.pipeline;
        for (key, t) in [("t1", q.t1), ("t2", q.t2)] {
            if let Some(t) = t
                && !(t.is_finite() && t > 0.0)
            {
                return Err(format!(
                    "pipeline.{key}: must be a positive number (or left out for automatic), got {t}"
                ));
            }
        }
        if let Some(t2) = q.t2
            && t2 > 1.0
        {
            return Err(format!(
                "pipeline.t2: is an existence rate, at most 1, got {t2}"
            ));
        }
        if !(q.search_range_deg.is_finite()
            && q.search_range_deg > 0.0
            && q.search_range_deg <= 10.0)
        {
            return Err(format!(
                "pipeline.search_range_deg: must be above 0 and at most 10 degrees, got {}",
                q.search_range_deg
            ));
        }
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
        if s.scene.max_pan_deg < (p.home_deg.abs() + p.angle_deg.abs()) {
            return Err(format!(
                "simulate.scene.max_pan_deg: must cover pan.home_deg + pan.angle_deg ({}), got {}",
                p.home_deg.abs() + p.angle_deg.abs(),
                s.scene.max_pan_deg
            ));
        }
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
        keys
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
            (
                "simulate",
                fields_of::<SimulateConfig>()
                    .into_iter()
                    .filter(|k| k != "scene")
                    .collect(),
            ),
            ("simulate.scene", fields_of::<SceneConfig>()),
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
