//! `[events]`, `[lens]`, `[mqtt]` and `[hooks]` of the config file.

use crate::events::lens::LensSettings;
use crate::events::tracker::TrackerSettings;
use serde::Deserialize;
use std::path::PathBuf;

/// `[events]`: movers tracked into events.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EventsConfig {
    /// The camera's name in events, topics and Home Assistant (letters,
    /// digits, `_` and `-`).
    pub camera: String,
    /// An event ends once its mover has been unseen this long, seconds.
    pub end_after_s: f64,
    /// Frames a mover must be seen in before it is an event.
    pub confirm_frames: u32,
    /// With no frame written for this long the camera counts as lost
    /// (state `camera_lost`, hook `on_camera_lost`), seconds.
    pub camera_lost_after_s: f64,
}

impl Default for EventsConfig {
    fn default() -> Self {
        EventsConfig {
            camera: "camera".to_string(),
            end_after_s: 10.0,
            // Three: the first pair's two frames alone never make an event
            // (the restorer's first judgment has no history to go on).
            confirm_frames: 3,
            camera_lost_after_s: 15.0,
        }
    }
}

impl EventsConfig {
    pub fn tracker(&self, focal_px: f64) -> TrackerSettings {
        TrackerSettings {
            focal_px,
            end_after_s: self.end_after_s,
            confirm_frames: self.confirm_frames,
            ..TrackerSettings::default()
        }
    }
}

/// `[lens]`: when the glass needs cleaning.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LensConfig {
    /// Fraction of the view covered by glass noise above which the glass
    /// is dirty.
    pub dirty_fraction: f64,
    /// How long the coverage must stay above it before `needs_cleaning`
    /// turns on (and below 60 % of it before it turns off), seconds.
    pub dirty_after_s: f64,
}

impl Default for LensConfig {
    fn default() -> Self {
        LensConfig {
            dirty_fraction: 0.05,
            dirty_after_s: 60.0,
        }
    }
}

impl LensConfig {
    pub fn settings(&self) -> LensSettings {
        LensSettings {
            dirty_fraction: self.dirty_fraction,
            dirty_after_s: self.dirty_after_s,
            ..LensSettings::default()
        }
    }
}

/// `[mqtt]`: events, lens health and Home Assistant discovery over MQTT.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MqttConfig {
    /// Off by default.
    pub enabled: bool,
    pub host: String,
    pub port: u16,
    pub client_id: String,
    pub username: Option<String>,
    /// A file holding the password (its first line); never the password
    /// itself in this file.
    pub password_file: Option<PathBuf>,
    /// TLS, trusting the CA certificates (PEM) of `ca_file`.
    pub tls: bool,
    pub ca_file: Option<PathBuf>,
    /// Topics are `<prefix>/available` and `<prefix>/<camera>/...`.
    pub prefix: String,
    /// 0, 1 or 2.
    pub qos: u8,
    /// Messages waiting for the broker before new ones are dropped.
    pub queue: usize,
    /// Publish Home Assistant discovery under `discovery_prefix`.
    pub discovery: bool,
    pub discovery_prefix: String,
}

impl Default for MqttConfig {
    fn default() -> Self {
        MqttConfig {
            enabled: false,
            host: "localhost".to_string(),
            port: 1883,
            client_id: "wiperd".to_string(),
            username: None,
            password_file: None,
            tls: false,
            ca_file: None,
            prefix: "wiperd".to_string(),
            qos: 1,
            queue: 64,
            discovery: true,
            discovery_prefix: "homeassistant".to_string(),
        }
    }
}

/// `[hooks]`: programs run on events, Motion-style. Each is a program and
/// its arguments (no shell); the event's fields are in `WIPERD_*`
/// environment variables.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HooksConfig {
    pub on_event_start: Vec<String>,
    pub on_event_end: Vec<String>,
    pub on_lens_dirty: Vec<String>,
    pub on_lens_clean: Vec<String>,
    pub on_camera_lost: Vec<String>,
    pub on_camera_found: Vec<String>,
    /// A hook still running after this long is killed, seconds.
    pub timeout_s: f64,
    /// Hooks waiting to run before new ones are dropped.
    pub queue: usize,
}

impl Default for HooksConfig {
    fn default() -> Self {
        HooksConfig {
            on_event_start: Vec::new(),
            on_event_end: Vec::new(),
            on_lens_dirty: Vec::new(),
            on_lens_clean: Vec::new(),
            on_camera_lost: Vec::new(),
            on_camera_found: Vec::new(),
            timeout_s: 10.0,
            queue: 16,
        }
    }
}

/// Checks the four sections; the error names the key.
pub fn validate(
    events: &EventsConfig,
    lens: &LensConfig,
    mqtt: &MqttConfig,
    hooks: &HooksConfig,
) -> Result<(), String> {
    let name_ok = |s: &str| {
        !s.is_empty()
            && s.len() <= 64
            && s.chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
    };
    if !name_ok(&events.camera) {
        return Err(format!(
            "events.camera: must be 1 to 64 letters, digits, '_' or '-', got {:?}",
            events.camera
        ));
    }
    let seconds = |key: &str, v: f64, max: f64| {
        if v.is_finite() && v > 0.0 && v <= max {
            Ok(())
        } else {
            Err(format!(
                "{key}: must be above 0 and at most {max} seconds, got {v}"
            ))
        }
    };
    seconds("events.end_after_s", events.end_after_s, 3600.0)?;
    seconds(
        "events.camera_lost_after_s",
        events.camera_lost_after_s,
        3600.0,
    )?;
    if !(1..=100).contains(&events.confirm_frames) {
        return Err(format!(
            "events.confirm_frames: must be 1..=100, got {}",
            events.confirm_frames
        ));
    }
    if !(lens.dirty_fraction.is_finite() && lens.dirty_fraction > 0.0 && lens.dirty_fraction < 1.0)
    {
        return Err(format!(
            "lens.dirty_fraction: must be between 0 and 1, got {}",
            lens.dirty_fraction
        ));
    }
    seconds("lens.dirty_after_s", lens.dirty_after_s, 86_400.0)?;
    if mqtt.qos > 2 {
        return Err(format!("mqtt.qos: must be 0, 1 or 2, got {}", mqtt.qos));
    }
    if !(1..=10_000).contains(&mqtt.queue) {
        return Err(format!("mqtt.queue: must be 1..=10000, got {}", mqtt.queue));
    }
    let topic_ok = |s: &str| !s.is_empty() && !s.contains(['#', '+']) && !s.ends_with('/');
    if !topic_ok(&mqtt.prefix) {
        return Err(format!(
            "mqtt.prefix: must be a topic without '#', '+' or a trailing '/', got {:?}",
            mqtt.prefix
        ));
    }
    if !topic_ok(&mqtt.discovery_prefix) {
        return Err(format!(
            "mqtt.discovery_prefix: must be a topic without '#', '+' or a trailing '/', got {:?}",
            mqtt.discovery_prefix
        ));
    }
    if mqtt.enabled && mqtt.host.is_empty() {
        return Err("mqtt.host: must not be empty with mqtt.enabled = true".to_string());
    }
    if mqtt.client_id.is_empty() || mqtt.client_id.len() > 23 {
        return Err(format!(
            "mqtt.client_id: must be 1 to 23 characters, got {:?}",
            mqtt.client_id
        ));
    }
    if mqtt.password_file.is_some() && mqtt.username.is_none() {
        return Err("mqtt.password_file: needs mqtt.username".to_string());
    }
    seconds("hooks.timeout_s", hooks.timeout_s, 3600.0)?;
    if !(1..=1000).contains(&hooks.queue) {
        return Err(format!(
            "hooks.queue: must be 1..=1000, got {}",
            hooks.queue
        ));
    }
    Ok(())
}
