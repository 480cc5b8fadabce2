//! `/metrics` in Prometheus' text exposition format (version 0.0.4),
//! written by hand: a few families do not need a metrics library. Pure:
//! [`render`] turns a [`MetricsSnapshot`] into text.

use crate::daemon::counters::{Distributions, Histogram, Summary};
use std::fmt::Write;

/// The media type of the text format.
pub const CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";

/// Everything `/metrics` shows, read at one moment.
#[derive(Debug, Clone)]
pub struct MetricsSnapshot {
    pub summary: Summary,
    pub distributions: Distributions,
    /// Fraction of the glass covered; `None` until measured.
    pub lens_coverage: Option<f64>,
    pub needs_cleaning: Option<bool>,
    pub events_total: u64,
    pub jpeg_encodes: u64,
}

/// A number as the format spells it (`+Inf`, `-Inf`, `NaN`).
fn value(v: f64) -> String {
    if v.is_nan() {
        "NaN".to_string()
    } else if v == f64::INFINITY {
        "+Inf".to_string()
    } else if v == f64::NEG_INFINITY {
        "-Inf".to_string()
    } else {
        format!("{v}")
    }
}

fn header(out: &mut String, name: &str, kind: &str, help: &str) {
    let _ = writeln!(out, "# HELP {name} {help}");
    let _ = writeln!(out, "# TYPE {name} {kind}");
}

fn counter(out: &mut String, name: &str, help: &str, v: u64) {
    header(out, name, "counter", help);
    let _ = writeln!(out, "{name} {v}");
}

/// A gauge; left out while it has no value (as Prometheus prefers to NaN).
fn gauge(out: &mut String, name: &str, help: &str, v: Option<f64>) {
    if let Some(v) = v {
        header(out, name, "gauge", help);
        let _ = writeln!(out, "{name} {}", value(v));
    }
}

fn histogram(out: &mut String, name: &str, help: &str, h: &Histogram) {
    header(out, name, "histogram", help);
    for (bound, n) in h.bounds.iter().zip(&h.cumulative) {
        let _ = writeln!(out, "{name}_bucket{{le=\"{}\"}} {n}", value(*bound));
    }
    let _ = writeln!(out, "{name}_bucket{{le=\"+Inf\"}} {}", h.count);
    let _ = writeln!(out, "{name}_sum {}", value(h.sum));
    let _ = writeln!(out, "{name}_count {}", h.count);
}

fn flag(b: bool) -> f64 {
    if b { 1.0 } else { 0.0 }
}

pub fn render(m: &MetricsSnapshot) -> String {
    let s = &m.summary;
    let d = &m.distributions;
    let mut out = String::with_capacity(4096);
    counter(
        &mut out,
        "wiperd_frames_captured_total",
        "Frames captured.",
        s.captured,
    );
    counter(
        &mut out,
        "wiperd_pairs_total",
        "Pairs (cycles) captured.",
        s.pairs,
    );
    counter(
        &mut out,
        "wiperd_frames_restored_total",
        "Frames written restored.",
        s.written_restored,
    );
    counter(
        &mut out,
        "wiperd_frames_unrestored_total",
        "Frames written as captured (not restored).",
        s.written_unrestored,
    );
    counter(
        &mut out,
        "wiperd_frames_dropped_total",
        "Frames dropped because a stage was behind.",
        s.dropped,
    );
    counter(
        &mut out,
        "wiperd_write_failures_total",
        "Frames that could not be written.",
        s.write_failures,
    );
    counter(
        &mut out,
        "wiperd_restore_failures_total",
        "Pairs whose restoration failed.",
        s.restore_failures,
    );
    counter(
        &mut out,
        "wiperd_camera_lost_total",
        "Times the camera was lost.",
        s.camera_lost,
    );
    counter(
        &mut out,
        "wiperd_pan_unit_lost_total",
        "Times the pan unit stopped answering.",
        s.ptz_lost,
    );
    counter(
        &mut out,
        "wiperd_calibration_warnings_total",
        "Calibration warnings.",
        s.calibration_warnings,
    );
    gauge(
        &mut out,
        "wiperd_camera_up",
        "1 while the camera delivers frames.",
        Some(flag(s.camera_up())),
    );
    gauge(
        &mut out,
        "wiperd_pan_unit_up",
        "1 while the pan unit answers.",
        Some(flag(s.ptz_up())),
    );
    histogram(
        &mut out,
        "wiperd_restore_duration_seconds",
        "Time to restore a pair.",
        &d.restore_seconds,
    );
    histogram(
        &mut out,
        "wiperd_pan_angle_abs_error_degrees",
        "|estimated - commanded| pan of each pair.",
        &d.angle_error_deg,
    );
    gauge(
        &mut out,
        "wiperd_pan_angle_error_degrees",
        "Estimated minus commanded pan of the last pair.",
        d.last_angle_error_deg,
    );
    gauge(
        &mut out,
        "wiperd_lens_coverage_ratio",
        "Fraction of the glass covered by drops or mud.",
        m.lens_coverage,
    );
    gauge(
        &mut out,
        "wiperd_lens_needs_cleaning",
        "1 when the glass needs cleaning.",
        m.needs_cleaning.map(flag),
    );
    counter(
        &mut out,
        "wiperd_events_total",
        "Moving-object events started.",
        m.events_total,
    );
    counter(
        &mut out,
        "wiperd_http_jpeg_encodes_total",
        "JPEGs the web view encoded.",
        m.jpeg_encodes,
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::daemon::counters::Counters;

    #[test]
    fn writes_counters_gauges_and_cumulative_histograms() {
        let c = Counters::default();
        c.bump(|s| &mut s.captured);
        c.bump(|s| &mut s.camera_lost);
        c.observe_pair(0.03, 5.0, 5.5);
        c.observe_pair(20.0, 5.0, 5.0);
        let text = render(&MetricsSnapshot {
            summary: c.summary(),
            distributions: c.distributions(),
            lens_coverage: Some(0.25),
            needs_cleaning: Some(true),
            events_total: 3,
            jpeg_encodes: 0,
        });
        let has = |line: &str| text.lines().any(|l| l == line);
        assert!(has("wiperd_frames_captured_total 1"), "{text}");
        assert!(has("wiperd_camera_up 0"));
        assert!(has("wiperd_pan_unit_up 1"));
        assert!(has(
            "wiperd_restore_duration_seconds_bucket{le=\"0.025\"} 0"
        ));
        assert!(has("wiperd_restore_duration_seconds_bucket{le=\"0.05\"} 1"));
        assert!(has("wiperd_restore_duration_seconds_bucket{le=\"10\"} 1"));
        assert!(has("wiperd_restore_duration_seconds_bucket{le=\"+Inf\"} 2"));
        assert!(has("wiperd_restore_duration_seconds_sum 20.03"));
        assert!(has("wiperd_pan_angle_error_degrees 0"));
        assert!(has(
            "wiperd_pan_angle_abs_error_degrees_bucket{le=\"0.5\"} 2"
        ));
        assert!(has("wiperd_lens_coverage_ratio 0.25"));
        assert!(has("wiperd_lens_needs_cleaning 1"));
        assert!(has("wiperd_events_total 3"));
        assert!(text.ends_with('\n'));
    }

    #[test]
    fn an_unmeasured_gauge_is_left_out() {
        let text = render(&MetricsSnapshot {
            summary: Summary::default(),
            distributions: Distributions::default(),
            lens_coverage: None,
            needs_cleaning: None,
            events_total: 0,
            jpeg_encodes: 0,
        });
        assert!(!text.contains("wiperd_lens_coverage_ratio"));
        assert!(!text.contains("wiperd_pan_angle_error_degrees "));
        assert_eq!(value(f64::INFINITY), "+Inf");
        assert_eq!(value(f64::NAN), "NaN");
    }
}
