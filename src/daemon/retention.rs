//! Retention: which stored frames to delete so the output stays within its
//! byte budget, leaves the file system its minimum free space and holds
//! nothing older than the maximum age. Oldest first.
//!
//! [`plan_pass`] is pure; [`FreeSpace`] asks the file system (statvfs, or a
//! simulated volume in tests).
//!
//! A free-space floor the volume can never meet (a 3 MB volume and a
//! 256 MiB `output.retention.min_free_bytes`) is not chased by deleting
//! every frame: the pass keeps the newest frames in all but a twentieth of
//! the space the frames can use, and says the floor is unreachable, so the
//! writer warns.

use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

/// A frame file the daemon wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StoredFile {
    pub path: PathBuf,
    /// Its bytes, with its raw companion's.
    pub bytes: u64,
    /// Capture time of the frame (file names sort by it).
    pub captured: SystemTime,
    /// The raw frame kept beside it (`output.raw`), deleted with it.
    pub raw: Option<PathBuf>,
}

/// The limits; `None` or zero means "no limit" for each.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Limits {
    /// Total bytes of frame files allowed.
    pub max_bytes: Option<u64>,
    /// Bytes that must stay free on the file system.
    pub min_free_bytes: Option<u64>,
    /// Frames older than this are deleted.
    pub max_age: Option<Duration>,
    /// Once a limit is crossed, a pass deletes down to this fraction below
    /// it (0: exactly to it). Passes, each of which rewrites
    /// `frames.jsonl`, then come once per that fraction of turnover
    /// instead of at every frame.
    pub hysteresis: f64,
}

/// What one retention pass decided.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Pass {
    /// How many of the oldest files to delete.
    pub delete: usize,
    /// `Some(bytes the frames can use at most: free space plus their own)`
    /// when the free-space floor cannot be met on this volume at all.
    pub floor_unreachable: Option<u64>,
}

/// The share of the usable space kept free when the floor is unreachable.
const FALLBACK_FREE_DIVISOR: u64 = 20;

/// The indices into `files` (sorted oldest first) to delete, oldest first;
/// see [`plan_pass`].
pub fn plan(
    files: &[StoredFile],
    limits: &Limits,
    free_bytes: Option<u64>,
    now: SystemTime,
) -> Vec<usize> {
    (0..plan_pass(files, limits, free_bytes, 0, now).delete).collect()
}

/// Plans a pass over `files` (sorted oldest first). `free_bytes`: the file
/// system's free space, `None` when unknown (then the free-space limit is
/// not applied); `need`: bytes a write about to happen needs on top.
pub fn plan_pass(
    files: &[StoredFile],
    limits: &Limits,
    free_bytes: Option<u64>,
    need: u64,
    now: SystemTime,
) -> Pass {
    let ours: u64 = files.iter().map(|f| f.bytes).sum();
    let mut floor = limits
        .min_free_bytes
        .filter(|&b| b > 0)
        .map(|b| b.saturating_add(need));
    let mut floor_unreachable = None;
    if let (Some(min), Some(free)) = (floor, free_bytes) {
        let usable = free.saturating_add(ours);
        if min > usable {
            floor_unreachable = Some(usable);
            floor = Some(usable / FALLBACK_FREE_DIVISOR + need);
        }
    }
    let budget = limits.max_bytes.filter(|&b| b > 0);
    let max_age = limits.max_age.filter(|a| !a.is_zero());
    // Which files break a limit at `scale` (1: the limit itself; below 1:
    // the low-water mark a started pass deletes down to).
    let breaks = |file: &StoredFile, total: u64, free: Option<u64>, scale: f64| {
        let too_old = max_age.is_some_and(|age| {
            now.duration_since(file.captured)
                .is_ok_and(|d| d > age.mul_f64(scale))
        });
        let over_budget = budget.is_some_and(|b| total as f64 > b as f64 * scale);
        let short_of_space = match (floor, free) {
            (Some(min), Some(free)) => (free as f64) < min as f64 * (2.0 - scale),
            _ => false,
        };
        too_old || over_budget || short_of_space
    };
    let low_water = 1.0 - limits.hysteresis.clamp(0.0, 0.5);
    let mut total = ours;
    let mut free = free_bytes;
    let mut delete = 0;
    for (i, file) in files.iter().enumerate() {
        let scale = if i == 0 { 1.0 } else { low_water };
        if !breaks(file, total, free, scale) {
            // Every limit is monotone along the oldest-first list: once one
            // file may stay, every later one may too.
            break;
        }
        delete += 1;
        total = total.saturating_sub(file.bytes);
        free = free.map(|f| f.saturating_add(file.bytes));
    }
    Pass {
        delete,
        floor_unreachable,
    }
}

/// The free space of the file system holding a directory.
pub trait FreeSpace: Send + std::fmt::Debug {
    /// Bytes available to an unprivileged writer.
    fn free_bytes(&self, dir: &Path) -> std::io::Result<u64>;
}

/// The real file system's figure, from statvfs.
#[derive(Debug, Clone, Copy, Default)]
pub struct StatVfs;

impl FreeSpace for StatVfs {
    fn free_bytes(&self, dir: &Path) -> std::io::Result<u64> {
        free_bytes(dir)
    }
}

/// Free bytes available to an unprivileged writer on the file system holding
/// `path`.
pub fn free_bytes(path: &Path) -> std::io::Result<u64> {
    let st = rustix::fs::statvfs(path)?;
    Ok(st.f_bavail.saturating_mul(st.f_frsize))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const DAY: Duration = Duration::from_secs(86_400);

    fn files(sizes: &[u64], start: SystemTime) -> Vec<StoredFile> {
        sizes
            .iter()
            .enumerate()
            .map(|(i, &bytes)| StoredFile {
                path: PathBuf::from(format!("f{i}")),
                bytes,
                captured: start + Duration::from_secs(i as u64 * 60),
                raw: None,
            })
            .collect()
    }

    #[test]
    fn no_limits_keeps_everything() {
        let now = SystemTime::UNIX_EPOCH + DAY * 100;
        let f = files(&[10, 20, 30], SystemTime::UNIX_EPOCH);
        assert!(plan(&f, &Limits::default(), Some(0), now).is_empty());
    }

    #[test]
    fn byte_budget_deletes_oldest_until_within() {
        let now = SystemTime::UNIX_EPOCH + DAY;
        let f = files(&[100, 100, 100, 100], SystemTime::UNIX_EPOCH);
        let limits = Limits {
            max_bytes: Some(250),
            ..Limits::default()
        };
        assert_eq!(plan(&f, &limits, None, now), vec![0, 1]);
        let limits = Limits {
            max_bytes: Some(400),
            ..Limits::default()
        };
        assert!(plan(&f, &limits, None, now).is_empty());
    }

    #[test]
    fn free_space_minimum_counts_freed_bytes() {
        let now = SystemTime::UNIX_EPOCH + DAY;
        let f = files(&[100, 100, 100], SystemTime::UNIX_EPOCH);
        let limits = Limits {
            min_free_bytes: Some(1_000),
            ..Limits::default()
        };
        // 850 free: deleting the oldest frees 100 → 950 still short, a second → 1050.
        assert_eq!(plan(&f, &limits, Some(850), now), vec![0, 1]);
        // Unknown free space: the limit is not applied.
        assert!(plan(&f, &limits, None, now).is_empty());
        // A floor the volume cannot meet (300 bytes of frames, none free,
        // 1000 wanted): not everything goes (that was issue 14's defect),
        // only enough to keep a twentieth of the usable space free.
        assert_eq!(plan(&f, &limits, Some(0), now), vec![0]);
    }

    #[test]
    fn max_age_deletes_only_older_files() {
        let start = SystemTime::UNIX_EPOCH;
        let f = files(&[1, 1, 1, 1], start);
        // now = start + 1 day + 90 s: f0 (age 1d+90s) and f1 (1d+30s) too old.
        let now = start + DAY + Duration::from_secs(90);
        let limits = Limits {
            max_age: Some(DAY),
            ..Limits::default()
        };
        assert_eq!(plan(&f, &limits, None, now), vec![0, 1]);
    }

    #[test]
    fn free_bytes_of_tmp_is_known() {
        let dir = tempfile::tempdir().unwrap();
        assert!(free_bytes(dir.path()).is_ok());
        assert!(free_bytes(Path::new("/nonexistent/wiperd")).is_err());
    }

    #[test]
    fn unreachable_floor_is_reported_and_keeps_the_newest_frames() {
        let now = SystemTime::UNIX_EPOCH + DAY;
        // A 3 MB volume: ten 250 kB frames, 400 kB free, a 256 MiB floor.
        let f = files(&[250_000; 10], SystemTime::UNIX_EPOCH);
        let limits = Limits {
            min_free_bytes: Some(256 << 20),
            ..Limits::default()
        };
        let pass = plan_pass(&f, &limits, Some(400_000), 0, now);
        assert_eq!(pass.floor_unreachable, Some(2_900_000));
        // A twentieth of 2.9 MB (145 kB) is free already: nothing goes.
        assert_eq!(pass.delete, 0);
        // The disk is full and the next frame needs 250 kB: the oldest
        // frames go until it fits with the twentieth to spare.
        let pass = plan_pass(&f, &limits, Some(0), 250_000, now);
        assert_eq!(pass.delete, 2);
        // A floor the volume can meet is not reported.
        let limits = Limits {
            min_free_bytes: Some(1_000_000),
            ..limits
        };
        let pass = plan_pass(&f, &limits, Some(400_000), 0, now);
        assert_eq!(pass.floor_unreachable, None);
        assert_eq!(pass.delete, 3);
    }

    #[test]
    fn hysteresis_deletes_below_the_limit_once_crossed() {
        let now = SystemTime::UNIX_EPOCH + DAY;
        let f = files(&[100; 20], SystemTime::UNIX_EPOCH);
        let limits = Limits {
            max_bytes: Some(1_500),
            hysteresis: 0.2,
            ..Limits::default()
        };
        // 2000 > 1500: delete down to 1200 (eight files).
        assert_eq!(plan(&f, &limits, None, now).len(), 8);
        // Within the limit: nothing, even though above the low-water mark.
        assert!(plan(&f[..15], &limits, None, now).is_empty());
    }

    proptest! {
        /// Whatever the volume: a pass never deletes the newest frame
        /// unless the next write cannot fit otherwise, and an unreachable
        /// floor is reported exactly when free plus ours is below it.
        #[test]
        fn small_volumes_keep_their_newest_frames(
            sizes in proptest::collection::vec(1u64..100_000, 1..40),
            free in 0u64..1_000_000,
            min_free in 1u64..10_000_000,
            need in 0u64..100_000,
        ) {
            let now = SystemTime::UNIX_EPOCH + DAY;
            let f = files(&sizes, SystemTime::UNIX_EPOCH);
            let limits = Limits { min_free_bytes: Some(min_free), ..Limits::default() };
            let pass = plan_pass(&f, &limits, Some(free), need, now);
            let ours: u64 = sizes.iter().sum();
            prop_assert_eq!(pass.floor_unreachable.is_some(), min_free + need > free + ours);
            if pass.floor_unreachable.is_some() && need + (free + ours) / 20 <= free + ours - sizes[sizes.len() - 1] {
                prop_assert!(pass.delete < sizes.len());
            }
        }

        #[test]
        fn plan_is_an_oldest_prefix_and_satisfies_the_budget(
            sizes in proptest::collection::vec(0u64..10_000, 0..40),
            budget in 0u64..200_000,
        ) {
            let now = SystemTime::UNIX_EPOCH + DAY;
            let f = files(&sizes, SystemTime::UNIX_EPOCH);
            let limits = Limits { max_bytes: Some(budget), ..Limits::default() };
            let doomed = plan(&f, &limits, None, now);
            prop_assert!(doomed.iter().enumerate().all(|(k, &i)| k == i));
            let kept: u64 = sizes[doomed.len()..].iter().sum();
            prop_assert!(budget == 0 || kept <= budget);
            // Minimal: keeping one more (the newest deleted) would break the budget.
            if let Some(&last) = doomed.last() {
                prop_assert!(budget > 0 && kept + sizes[last] > budget);
            }
        }
    }
}
