//! What happened during a run: one [`Summary`] of counts, which the stages
//! bump through a shared [`Counters`] and `serve` returns at the end.

use std::sync::Mutex;

/// The counts of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Summary {
    pub captured: u64,
    pub pairs: u64,
    pub written_restored: u64,
    pub written_unrestored: u64,
    pub dropped: u64,
    pub write_failures: u64,
    pub restore_failures: u64,
    pub camera_lost: u64,
    pub camera_found: u64,
    pub ptz_lost: u64,
    pub ptz_found: u64,
    pub calibration_warnings: u64,
}

/// A [`Summary`] the stages share. A lock, not atomics: a handful of
/// updates per frame do not contend, and one type is kept, not two.
#[derive(Debug, Default)]
pub struct Counters(Mutex<Summary>);

impl Counters {
    /// Adds `n` to the count `which` picks; returns the new value.
    pub fn add(&self, n: u64, which: impl FnOnce(&mut Summary) -> &mut u64) -> u64 {
        let mut summary = self.0.lock().unwrap_or_else(|p| p.into_inner());
        let count = which(&mut summary);
        *count += n;
        *count
    }

    /// Adds one; returns the new value.
    pub fn bump(&self, which: impl FnOnce(&mut Summary) -> &mut u64) -> u64 {
        self.add(1, which)
    }

    pub fn summary(&self) -> Summary {
        *self.0.lock().unwrap_or_else(|p| p.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bumps_the_picked_count_only() {
        let c = Counters::default();
        assert_eq!(c.bump(|s| &mut s.captured), 1);
        assert_eq!(c.add(3, |s| &mut s.dropped), 3);
        assert_eq!(c.bump(|s| &mut s.captured), 2);
        let want = Summary {
            captured: 2,
            dropped: 3,
            ..Summary::default()
        };
        assert_eq!(c.summary(), want);
    }
}
