//! Protocol-independent pan-unit settings and driver selection.
//!
//! The daemon and `wiperd ptz` configure a pan unit with [`PtzSettings`] and
//! get a [`PanDriver`] from [`open_pan`]; both drivers report [`crate::Error`].

use crate::error::{Error, ErrorKind, Result};
use crate::pan::{MoveDone, PanAxis};
use crate::{pelco_d, visca};
use std::fmt;
use std::str::FromStr;
use std::time::Duration;

/// The serial protocol a pan unit speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Protocol {
    /// Pelco-D: 7-byte frames, usually on RS-485 domes.
    PelcoD,
    /// Sony VISCA: `8x ... FF` packets, RS-232 or RS-422.
    Visca,
}

impl Protocol {
    /// The name used on the command line and in the config.
    pub fn as_str(self) -> &'static str {
        match self {
            Protocol::PelcoD => "pelco-d",
            Protocol::Visca => "visca",
        }
    }
}

impl fmt::Display for Protocol {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Protocol {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "pelco-d" | "pelcod" | "pelco_d" => Ok(Protocol::PelcoD),
            "visca" => Ok(Protocol::Visca),
            other => Err(format!("unknown protocol {other:?}: use pelco-d or visca")),
        }
    }
}

/// Baud rates the drivers accept (the rates Pelco domes and Sony VISCA
/// cameras offer).
pub const BAUD_RATES: [u32; 6] = [2400, 4800, 9600, 19200, 38400, 115200];

/// How to talk to a pan unit.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PtzSettings {
    /// The serial protocol.
    pub protocol: Protocol,
    /// Serial line speed; one of [`BAUD_RATES`].
    pub baud: u32,
    /// Device address: Pelco-D 1..=255, VISCA 1..=7.
    pub address: u8,
    /// VISCA position counts per degree; `None` takes it from `model`, or
    /// the default model's value.
    pub units_per_degree: Option<f64>,
    /// VISCA camera model, for the counts-per-degree table
    /// ([`visca::units_per_degree_for_model`]).
    pub model: Option<String>,
    /// +1: the device's positive pan is the paper's positive
    /// (counter-clockwise seen from above); -1: its mirror. Domes that count
    /// pan like a compass bearing (growing to the right) need -1; check with
    /// `wiperd ptz move 5`: the camera should turn left.
    pub direction_sign: i8,
    /// Pan speed for moves, degrees per second; also the settle-time
    /// estimate where the device does not report.
    pub speed_deg_s: f64,
    /// Pelco-D: the dome answers pan position queries (0x51).
    pub position_feedback: bool,
    /// Longest wait for one reply, milliseconds.
    pub reply_timeout_ms: u64,
    /// Longest wait for a whole move, milliseconds.
    pub move_timeout_ms: u64,
    /// Extra mechanical settle time after a move, milliseconds.
    pub settle_ms: u64,
}

impl Default for PtzSettings {
    fn default() -> Self {
        PtzSettings {
            protocol: Protocol::PelcoD,
            baud: 9600,
            address: 1,
            units_per_degree: None,
            model: None,
            direction_sign: 1,
            speed_deg_s: 30.0,
            position_feedback: false,
            reply_timeout_ms: 500,
            move_timeout_ms: 5000,
            settle_ms: 100,
        }
    }
}

impl PtzSettings {
    /// Checks every field; the message names the bad one.
    pub fn validate(&self) -> Result<(), String> {
        if !BAUD_RATES.contains(&self.baud) {
            return Err(format!(
                "baud: must be one of {BAUD_RATES:?}, got {}",
                self.baud
            ));
        }
        match self.protocol {
            Protocol::PelcoD if self.address == 0 => {
                return Err("address: Pelco-D address must be 1..=255, got 0".to_string());
            }
            Protocol::Visca if !(1..=7).contains(&self.address) => {
                return Err(format!(
                    "address: VISCA address must be 1..=7, got {}",
                    self.address
                ));
            }
            _ => {}
        }
        if let Some(upd) = self.units_per_degree
            && !(upd.is_finite() && upd > 0.0 && upd <= 1000.0)
        {
            return Err(format!(
                "units_per_degree: must be a positive number of position counts per degree (at most 1000), got {}",
                show(upd)
            ));
        }
        if let Some(model) = &self.model
            && self.units_per_degree.is_none()
            && visca::units_per_degree_for_model(model).is_none()
        {
            return Err(format!(
                "model: unknown VISCA model {model:?}; known: {}; or set units_per_degree",
                visca::known_models().join(", ")
            ));
        }
        if self.direction_sign != 1 && self.direction_sign != -1 {
            return Err(format!(
                "direction_sign: must be 1 or -1, got {}",
                self.direction_sign
            ));
        }
        if !(self.speed_deg_s.is_finite() && (MIN_SPEED_DEG_S..=1000.0).contains(&self.speed_deg_s))
        {
            return Err(format!(
                "speed_deg_s: must be a pan speed in degrees per second, {MIN_SPEED_DEG_S} to 1000, got {}",
                show(self.speed_deg_s)
            ));
        }
        if !(1..=60_000).contains(&self.reply_timeout_ms) {
            return Err(format!(
                "reply_timeout_ms: must be 1..=60000, got {}",
                self.reply_timeout_ms
            ));
        }
        if !(1..=600_000).contains(&self.move_timeout_ms) {
            return Err(format!(
                "move_timeout_ms: must be 1..=600000, got {}",
                self.move_timeout_ms
            ));
        }
        if self.settle_ms > 60_000 {
            return Err(format!(
                "settle_ms: must be at most 60000, got {}",
                self.settle_ms
            ));
        }
        Ok(())
    }

    /// [`PtzSettings::validate`] as an error of kind `InvalidInput`.
    pub fn check(&self) -> Result<()> {
        self.validate()
            .map_err(|m| Error::new(ErrorKind::InvalidInput, m))
    }

    /// The VISCA counts per degree these settings mean: the explicit value,
    /// else the model's, else the default of the link: Sony's EVI-D70 on a
    /// serial line, the common network cameras' table over the network
    /// (`over_network`, a URL endpoint).
    pub fn visca_units_per_degree(&self, over_network: bool) -> f64 {
        self.units_per_degree
            .or_else(|| {
                self.model
                    .as_deref()
                    .and_then(visca::units_per_degree_for_model)
            })
            .unwrap_or(if over_network {
                visca::NETWORK_DEFAULT_UNITS_PER_DEGREE
            } else {
                visca::DEFAULT_UNITS_PER_DEGREE
            })
    }

    /// `reply_timeout_ms` as a duration.
    pub fn reply_timeout(&self) -> Duration {
        Duration::from_millis(self.reply_timeout_ms)
    }

    /// `move_timeout_ms` as a duration.
    pub fn move_timeout(&self) -> Duration {
        Duration::from_millis(self.move_timeout_ms)
    }

    /// `settle_ms` as a duration.
    pub fn settle(&self) -> Duration {
        Duration::from_millis(self.settle_ms)
    }

    /// `direction_sign` as a multiplier.
    pub fn sign(&self) -> f64 {
        if self.direction_sign < 0 { -1.0 } else { 1.0 }
    }
}

/// The protocol for the unit at `path`: the URL scheme's, or `given` for a
/// tty (Pelco-D where none is given). A `given` protocol that contradicts
/// the scheme is refused with one line saying so.
pub fn resolve_protocol(path: &str, given: Option<Protocol>) -> Result<Protocol, String> {
    let endpoint = crate::transport::Endpoint::parse(path)?;
    match (endpoint.protocol(), given) {
        (Some(scheme), Some(given)) => endpoint.check_protocol(given).map(|()| scheme),
        (Some(scheme), None) => Ok(scheme),
        (None, given) => Ok(given.unwrap_or(Protocol::PelcoD)),
    }
}

/// Either driver, chosen by [`PtzSettings::protocol`].
#[derive(Debug)]
pub enum PanDriver {
    /// A Pelco-D dome.
    PelcoD(pelco_d::PelcoD),
    /// A VISCA camera.
    Visca(visca::Visca),
}

impl PanDriver {
    /// The protocol of this driver.
    pub fn protocol(&self) -> Protocol {
        match self {
            PanDriver::PelcoD(_) => Protocol::PelcoD,
            PanDriver::Visca(_) => Protocol::Visca,
        }
    }

    /// Whether [`PanAxis::position`] can return a reading.
    pub fn reports_position(&self) -> bool {
        match self {
            PanDriver::PelcoD(d) => d.has_position_feedback(),
            PanDriver::Visca(_) => true,
        }
    }

    /// The angle the driver last commanded (paper convention), where known.
    pub fn commanded_deg(&self) -> Option<f64> {
        match self {
            PanDriver::PelcoD(d) => d.commanded_deg(),
            PanDriver::Visca(d) => d.commanded_deg(),
        }
    }
}

/// Opens the link at `path` (a tty path, or a URL such as
/// `visca-ip://camera`, see [`crate::transport::Endpoint`]) and the driver
/// for `settings.protocol`, which must agree with a URL's scheme
/// ([`resolve_protocol`] picks it from the scheme).
///
/// VISCA assigns addresses, clears the interface and reads the position
/// here, so a silent or miswired camera fails now; Pelco-D with position
/// feedback queries the position once for the same reason.
pub fn open_pan(path: &str, settings: &PtzSettings) -> Result<PanDriver> {
    settings.check()?;
    crate::transport::Endpoint::parse(path)
        .and_then(|endpoint| endpoint.check_protocol(settings.protocol))
        .map_err(|m| Error::new(ErrorKind::InvalidInput, m))?;
    match settings.protocol {
        Protocol::PelcoD => pelco_d::PelcoD::open_checked(path, settings).map(PanDriver::PelcoD),
        Protocol::Visca => visca::Visca::open_checked(path, settings).map(PanDriver::Visca),
    }
}

impl PanAxis for PanDriver {
    fn move_to(&mut self, deg: f64) -> Result<()> {
        match self {
            PanDriver::PelcoD(d) => d.move_to(deg),
            PanDriver::Visca(d) => d.move_to(deg),
        }
    }

    fn move_by(&mut self, delta_deg: f64) -> Result<()> {
        match self {
            PanDriver::PelcoD(d) => d.move_by(delta_deg),
            PanDriver::Visca(d) => d.move_by(delta_deg),
        }
    }

    fn stop(&mut self) -> Result<()> {
        match self {
            PanDriver::PelcoD(d) => d.stop(),
            PanDriver::Visca(d) => d.stop(),
        }
    }

    fn home(&mut self) -> Result<()> {
        match self {
            PanDriver::PelcoD(d) => d.home(),
            PanDriver::Visca(d) => d.home(),
        }
    }

    fn position(&mut self) -> Result<Option<f64>> {
        match self {
            PanDriver::PelcoD(d) => d.position(),
            PanDriver::Visca(d) => d.position(),
        }
    }

    fn move_wait(&self) -> Duration {
        match self {
            PanDriver::PelcoD(d) => d.move_wait(),
            PanDriver::Visca(d) => d.move_wait(),
        }
    }

    fn wait_done(&mut self, timeout: Duration) -> Result<MoveDone> {
        match self {
            PanDriver::PelcoD(d) => d.wait_done(timeout),
            PanDriver::Visca(d) => d.wait_done(timeout),
        }
    }

    fn reopen(&mut self) -> Result<()> {
        match self {
            PanDriver::PelcoD(d) => d.reopen(),
            PanDriver::Visca(d) => d.reopen(),
        }
    }
}

/// Wraps an angle into (-180, 180].
pub fn normalize_deg(deg: f64) -> f64 {
    let r = deg.rem_euclid(360.0);
    if r > 180.0 { r - 360.0 } else { r }
}

/// Longest wait any call accepts; a larger timeout is cut to it, so that
/// adding it to a time cannot overflow.
pub(crate) const MAX_WAIT: Duration = Duration::from_secs(86_400);

/// The slowest pan speed accepted, degrees per second: slower, a half turn
/// would take minutes and every wait would be that long.
pub const MIN_SPEED_DEG_S: f64 = 1.0;

/// The longest wait for one move derived from speed and distance, unless
/// `move_timeout_ms` is longer.
pub const MAX_MOVE_WAIT: Duration = Duration::from_secs(60);

/// The largest pan target or step accepted, degrees: one turn either way.
pub const MAX_ANGLE_DEG: f64 = 360.0;

/// The longest a move of `distance_deg` may take and settle at the
/// configured speed (a half turn where the start is unknown), with a second
/// of margin: at least `move_timeout_ms`, and at most [`MAX_MOVE_WAIT`]
/// unless `move_timeout_ms` is longer.
pub fn move_wait(settings: &PtzSettings, distance_deg: Option<f64>) -> Duration {
    let distance = distance_deg.unwrap_or(180.0);
    let distance = if distance.is_finite() {
        distance.clamp(0.0, 180.0)
    } else {
        180.0
    };
    let speed = settings.speed_deg_s.max(MIN_SPEED_DEG_S);
    let travel = Duration::from_secs_f64(distance / speed);
    let derived = (travel + settings.settle() + Duration::from_secs(1)).min(MAX_MOVE_WAIT);
    settings.move_timeout().max(derived)
}

/// The error of a driver whose port is closed after a failed reopen.
pub(crate) fn not_open(device: &str, path: &str) -> Error {
    Error::new(
        ErrorKind::Disconnected,
        format!("{device} on {path}: port not open; reopen it"),
    )
}

/// Rejects NaN, infinities and angles beyond one turn, with a message
/// naming the value.
pub(crate) fn check_angle(what: &str, deg: f64) -> Result<()> {
    if deg.is_finite() && deg.abs() <= MAX_ANGLE_DEG {
        Ok(())
    } else {
        Err(Error::new(
            ErrorKind::InvalidInput,
            format!(
                "{what} must be an angle in degrees within ±{MAX_ANGLE_DEG}, got {}",
                show(deg)
            ),
        ))
    }
}

/// A number for a message: as written where it is of a sane size,
/// in scientific notation where plain digits would run to hundreds.
pub fn show(x: f64) -> String {
    let magnitude = x.abs();
    if x == 0.0 || !x.is_finite() || (1e-4..1e9).contains(&magnitude) {
        format!("{x}")
    } else {
        format!("{x:e}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn protocol_parses_and_prints() {
        assert_eq!("pelco-d".parse::<Protocol>().unwrap(), Protocol::PelcoD);
        assert_eq!("VISCA".parse::<Protocol>().unwrap(), Protocol::Visca);
        assert!("pelco-p".parse::<Protocol>().is_err());
        assert_eq!(Protocol::PelcoD.to_string(), "pelco-d");
        assert_eq!(Protocol::Visca.to_string(), "visca");
    }

    #[test]
    fn the_url_scheme_sets_the_protocol() {
        assert_eq!(
            resolve_protocol("visca-ip://cam", None),
            Ok(Protocol::Visca)
        );
        assert_eq!(
            resolve_protocol("pelco-d-tcp://cam:4001", Some(Protocol::PelcoD)),
            Ok(Protocol::PelcoD)
        );
        let e = resolve_protocol("visca-tcp://cam:5678", Some(Protocol::PelcoD)).unwrap_err();
        assert!(
            e.contains("speaks visca, but the protocol is set to pelco-d"),
            "{e}"
        );
        assert_eq!(resolve_protocol("/dev/ttyUSB0", None), Ok(Protocol::PelcoD));
        assert_eq!(
            resolve_protocol("/dev/ttyUSB0", Some(Protocol::Visca)),
            Ok(Protocol::Visca)
        );
        assert!(resolve_protocol("visca-tcp://cam", None).is_err());
    }

    #[test]
    fn defaults_are_valid() {
        PtzSettings::default().validate().unwrap();
    }

    #[test]
    fn validate_names_the_bad_field() {
        let visca = PtzSettings {
            protocol: Protocol::Visca,
            address: 9,
            ..Default::default()
        };
        assert_eq!(
            visca.validate().unwrap_err(),
            "address: VISCA address must be 1..=7, got 9"
        );
        let pelco = PtzSettings {
            address: 0,
            ..Default::default()
        };
        assert!(pelco.validate().unwrap_err().starts_with("address:"));
        let pelco = PtzSettings {
            address: 255,
            ..Default::default()
        };
        pelco.validate().unwrap();
        let baud = PtzSettings {
            baud: 1234,
            ..Default::default()
        };
        assert!(baud.validate().unwrap_err().starts_with("baud:"));
        for ok in BAUD_RATES {
            PtzSettings {
                baud: ok,
                ..Default::default()
            }
            .validate()
            .unwrap();
        }
        let sign = PtzSettings {
            direction_sign: 0,
            ..Default::default()
        };
        assert!(sign.validate().unwrap_err().starts_with("direction_sign:"));
        let speed = PtzSettings {
            speed_deg_s: f64::NAN,
            ..Default::default()
        };
        assert!(speed.validate().unwrap_err().starts_with("speed_deg_s:"));
        let upd = PtzSettings {
            units_per_degree: Some(-3.0),
            ..Default::default()
        };
        assert!(upd.validate().unwrap_err().starts_with("units_per_degree:"));
        let model = PtzSettings {
            model: Some("evi-x999".into()),
            ..Default::default()
        };
        assert!(model.validate().unwrap_err().starts_with("model:"));
        let timeout = PtzSettings {
            reply_timeout_ms: 0,
            ..Default::default()
        };
        assert!(
            timeout
                .validate()
                .unwrap_err()
                .starts_with("reply_timeout_ms:")
        );
    }

    #[test]
    fn units_per_degree_precedence() {
        let explicit = PtzSettings {
            units_per_degree: Some(10.0),
            model: Some("evi-d70".into()),
            ..Default::default()
        };
        for over_network in [false, true] {
            assert_eq!(explicit.visca_units_per_degree(over_network), 10.0);
        }
        let by_model = PtzSettings {
            model: Some("EVI-D30".into()),
            ..Default::default()
        };
        for over_network in [false, true] {
            assert_eq!(by_model.visca_units_per_degree(over_network), 8.8);
        }
        // Nothing set: the serial default is Sony's EVI-D70, the network
        // default the common network cameras' table, where 5° is a whole
        // 72 counts.
        assert_eq!(
            PtzSettings::default().visca_units_per_degree(false),
            visca::DEFAULT_UNITS_PER_DEGREE
        );
        let network = PtzSettings::default().visca_units_per_degree(true);
        assert_eq!(network, visca::NETWORK_DEFAULT_UNITS_PER_DEGREE);
        assert!((network * 5.0 - 72.0).abs() < 1e-9);
        assert!((network * 170.0 - f64::from(0x0990)).abs() < 1e-9);
    }

    #[test]
    fn normalize_wraps_into_half_open_range() {
        assert_eq!(normalize_deg(0.0), 0.0);
        assert_eq!(normalize_deg(180.0), 180.0);
        assert_eq!(normalize_deg(-180.0), 180.0);
        assert_eq!(normalize_deg(190.0), -170.0);
        assert_eq!(normalize_deg(-190.0), 170.0);
        assert_eq!(normalize_deg(725.0), 5.0);
    }
}
