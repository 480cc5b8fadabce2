//! Retention: which stored frames to delete so the output stays within its
//! byte budget, leaves the file system its minimum free space and holds
//! nothing older than the maximum age. Oldest first.
//!
//! [`plan`] is pure; [`free_bytes`] asks the file system (statvfs).

use std::ffi::CString;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

/// A frame file the daemon wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StoredFile {
    pub path: PathBuf,
    pub bytes: u64,
    /// Capture time of the frame (file names sort by it).
    pub captured: SystemTime,
}

/// The limits; `None` or zero means "no limit" for each.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Limits {
    /// Total bytes of frame files allowed.
    pub max_bytes: Option<u64>,
    /// Bytes that must stay free on the file system.
    pub min_free_bytes: Option<u64>,
    /// Frames older than this are deleted.
    pub max_age: Option<Duration>,
}

/// The indices into `files` (which must be sorted oldest first) to delete,
/// oldest first. `free_bytes` is the file system's current free space, `None`
/// when unknown (then the free-space limit is not applied).
pub fn plan(
    files: &[StoredFile],
    limits: &Limits,
    free_bytes: Option<u64>,
    now: SystemTime,
) -> Vec<usize> {
    let mut total: u64 = files.iter().map(|f| f.bytes).sum();
    let mut free = free_bytes;
    let mut doomed = Vec::new();
    for (i, file) in files.iter().enumerate() {
        let too_old = limits
            .max_age
            .filter(|a| !a.is_zero())
            .is_some_and(|age| now.duration_since(file.captured).is_ok_and(|d| d > age));
        let over_budget = limits
            .max_bytes
            .filter(|&b| b > 0)
            .is_some_and(|budget| total > budget);
        let short_of_space = match (limits.min_free_bytes.filter(|&b| b > 0), free) {
            (Some(min), Some(free)) => free < min,
            _ => false,
        };
        if !(too_old || over_budget || short_of_space) {
            // Every limit is monotone along the oldest-first list: once one
            // file may stay, every later one may too.
            break;
        }
        doomed.push(i);
        total = total.saturating_sub(file.bytes);
        free = free.map(|f| f.saturating_add(file.bytes));
    }
    doomed
}

/// Free bytes available to an unprivileged writer on the file system holding
/// `path`.
pub fn free_bytes(path: &Path) -> std::io::Result<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c_path = CString::new(path.as_os_str().as_bytes()).map_err(|_| {
        std::io::Error::new(std::io::ErrorKind::InvalidInput, "path contains a NUL byte")
    })?;
    // SAFETY: statvfs is a plain C struct for which all-zero bytes are valid.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: `c_path` is a valid NUL-terminated string and `st` is writable.
    let rc = unsafe { libc::statvfs(c_path.as_ptr(), &mut st) };
    if rc != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok((st.f_bavail as u64).saturating_mul(st.f_frsize as u64))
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
        // Not enough to delete: everything goes, no panic.
        assert_eq!(plan(&f, &limits, Some(0), now), vec![0, 1, 2]);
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

    proptest! {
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
