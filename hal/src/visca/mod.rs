//! Sony VISCA: a pure codec ([`codec`]), the move exchange as a state
//! machine with no I/O ([`exchange`]) and a pan driver over a serial port
//! ([`Visca`]).
//!
//! VISCA position units differ per camera model; [`units_per_degree_for_model`]
//! knows a few, and `units_per_degree` in the settings overrides it.

pub mod codec;
mod driver;
pub mod exchange;

pub use driver::Visca;

/// Pan position counts per degree of known models, from the pan ranges in
/// Sony's technical manuals:
/// - EVI-D30/D31: FC90h (-100°) to 0370h (+100°), 880 counts per 100°
///   (EVI-D70 manual, "D30/D31 mode" table).
/// - EVI-D70: F725h (-170°) to 08DBh (+170°), 2267 counts per 170°
///   (EVI-D80/D90 manual, "D70 mode" table).
/// - EVI-D80/D90: E1E5h (-170°) to 1E1Bh (+170°), 7707 counts per 170°
///   (same table).
/// - TLC-700: F670h (-170°) to 0990h (+170°), 2448 counts per 170°, 14.4 a
///   degree (Telycam TLC-700 manual, "VISCA pan tilt absolute position
///   value"; the Clevermic 4035UHS manual prints the same table).
const MODELS: [(&str, f64); 6] = [
    ("evi-d30", 880.0 / 100.0),
    ("evi-d31", 880.0 / 100.0),
    ("evi-d70", 2267.0 / 170.0),
    ("evi-d80", 7707.0 / 170.0),
    ("evi-d90", 7707.0 / 170.0),
    ("tlc-700", 2448.0 / 170.0),
];

/// Counts per degree used on a serial line when neither a model nor a
/// value is configured: the EVI-D70's (Sony's RS-232 cameras).
pub const DEFAULT_UNITS_PER_DEGREE: f64 = 2267.0 / 170.0;

/// Counts per degree used over the network when neither a model nor a
/// value is configured: the TLC-700's table, which the network PTZ cameras
/// sold under many names share (raw VISCA over TCP/UDP and VISCA over IP).
pub const NETWORK_DEFAULT_UNITS_PER_DEGREE: f64 = 2448.0 / 170.0;

/// The model names [`units_per_degree_for_model`] knows.
pub fn known_models() -> Vec<&'static str> {
    MODELS.iter().map(|(name, _)| *name).collect()
}

/// Pan counts per degree of a model, by name: case and a trailing `p` (the
/// PAL variant) do not matter, and `EVID70` equals `evi-d70`.
pub fn units_per_degree_for_model(model: &str) -> Option<f64> {
    let mut key: String = model
        .trim()
        .to_ascii_lowercase()
        .chars()
        .filter(|c| c.is_ascii_alphanumeric())
        .collect();
    if key.ends_with('p') && key.len() > 1 {
        key.pop();
    }
    MODELS
        .iter()
        .find(|(name, _)| name.replace('-', "") == key)
        .map(|(_, upd)| *upd)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn model_lookup_is_forgiving_about_spelling() {
        assert_eq!(units_per_degree_for_model("EVI-D70"), Some(2267.0 / 170.0));
        assert_eq!(units_per_degree_for_model("evid70p"), Some(2267.0 / 170.0));
        assert_eq!(units_per_degree_for_model(" EVI-D30 "), Some(8.8));
        assert_eq!(units_per_degree_for_model("EVI-D90P"), Some(7707.0 / 170.0));
        assert_eq!(units_per_degree_for_model("BRC-X1000"), None);
    }

    #[test]
    fn table_values_match_the_documented_ranges() {
        // The end stops of each manual's range land on its documented count.
        let d70 = units_per_degree_for_model("evi-d70").unwrap();
        assert_eq!((170.0 * d70).round() as i16, 0x08DB);
        assert_eq!((-170.0 * d70).round() as i16, 0xF725u16 as i16);
        let d30 = units_per_degree_for_model("evi-d30").unwrap();
        assert_eq!((-100.0 * d30).round() as i16, 0xFC90u16 as i16);
        let d90 = units_per_degree_for_model("evi-d90").unwrap();
        assert_eq!((170.0 * d90).round() as i16, 0x1E1B);
        // The TLC-700's table, which is also the network default: every
        // row of the manual's table, -170° to +170°.
        let tlc = units_per_degree_for_model("TLC-700").unwrap();
        assert_eq!(tlc, NETWORK_DEFAULT_UNITS_PER_DEGREE);
        for (deg, counts) in [
            (-170.0, 0xF670u16),
            (-135.0, 0xF868),
            (-90.0, 0xFAF0),
            (-45.0, 0xFD78),
            (0.0, 0x0000),
            (45.0, 0x0288),
            (90.0, 0x0510),
            (135.0, 0x0798),
            (170.0, 0x0990),
        ] {
            assert_eq!((deg * tlc).round() as i16, counts as i16, "{deg}°");
        }
    }
}
