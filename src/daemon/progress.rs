//! The one-line summary of a restored pair: printed on stdout on a
//! terminal and sent to systemd as `STATUS=`.

/// What a restored pair found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairReport {
    /// The cycle of the pair's newer frame.
    pub cycle: u64,
    /// Rotated minus reference position, as commanded, degrees.
    pub commanded_deg: f64,
    /// Where the angle search started, degrees.
    pub seed_deg: f64,
    /// The pan estimated from the images, degrees.
    pub estimated_deg: f64,
    /// Fraction of the newer frame's pixels that are glass noise.
    pub noise_fraction: f64,
    /// Moving objects found.
    pub movers: usize,
    /// Restoration time, milliseconds.
    pub ms: f64,
}

/// `cycle 7: pan +5.02° (cmd +5.00), noise 1.3%, 2 movers, wrote 1 frame`.
pub fn progress_line(report: &PairReport, wrote: usize) -> String {
    let plural = |n: usize| if n == 1 { "" } else { "s" };
    format!(
        "cycle {}: pan {:+.2}° (cmd {:+.2}), noise {:.1}%, {} mover{}, wrote {} frame{}",
        report.cycle,
        report.estimated_deg,
        report.commanded_deg,
        100.0 * report.noise_fraction,
        report.movers,
        plural(report.movers),
        wrote,
        plural(wrote),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats_signs_percent_and_plurals() {
        let r = PairReport {
            cycle: 7,
            commanded_deg: -5.0,
            seed_deg: -5.0,
            estimated_deg: -4.987,
            noise_fraction: 0.0134,
            movers: 1,
            ms: 40.0,
        };
        assert_eq!(
            progress_line(&r, 2),
            "cycle 7: pan -4.99° (cmd -5.00), noise 1.3%, 1 mover, wrote 2 frames"
        );
        let r = PairReport { movers: 0, ..r };
        assert!(progress_line(&r, 1).ends_with("0 movers, wrote 1 frame"));
    }
}
