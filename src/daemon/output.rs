//! Writing restored frames and the JSON Lines log.
//!
//! Layout under the output directory:
//! `YYYY-MM-DD/20261213T001530.123Z-c000042-ref.png` (UTC capture time, cycle,
//! role) and one log `frames.jsonl` with a record per written frame. Every
//! file is written to a hidden temporary name in its final directory, synced
//! and renamed, so a reader never sees half a file. A log line is built whole
//! and written with one `write_all` to a file opened `O_APPEND`; a failed or
//! short write is cut back to the previous length, so the log only ever holds
//! whole lines.

use super::retention::{self, Limits, StoredFile};
use crate::pipeline::FrameSide;
use image::RgbImage;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::fs::{self, File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// The log's file name under the output directory.
pub const LOG_NAME: &str = "frames.jsonl";

/// Image encoding of written frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageFormat {
    Png,
    Jpeg,
}

impl ImageFormat {
    pub fn extension(self) -> &'static str {
        match self {
            ImageFormat::Png => "png",
            ImageFormat::Jpeg => "jpg",
        }
    }
}

/// Which image of its pair a written frame is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// The pair's reference (earlier) frame, restored.
    Reference,
    /// The pair's rotated (later) frame, restored.
    Rotated,
    /// Written as captured, not restored.
    Raw,
}

impl Role {
    fn tag(self) -> &'static str {
        match self {
            Role::Reference => "ref",
            Role::Rotated => "rot",
            Role::Raw => "raw",
        }
    }
}

/// A moving object in one frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Mover {
    /// `[x, y, w, h]` in this frame's pixels.
    pub bbox: [u32; 4],
    pub pixels: u32,
    /// The frame of the pair the object was seen in.
    pub frame: MoverFrame,
}

/// [`FrameSide`], in the log.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MoverFrame {
    Reference,
    Rotated,
    Unknown,
}

impl From<FrameSide> for MoverFrame {
    fn from(side: FrameSide) -> Self {
        match side {
            FrameSide::Reference => MoverFrame::Reference,
            FrameSide::Rotated => MoverFrame::Rotated,
            FrameSide::Unknown => MoverFrame::Unknown,
        }
    }
}

/// One line of `frames.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    /// Capture time, RFC 3339 UTC with milliseconds.
    pub time: String,
    pub cycle: u64,
    /// The camera driver's frame sequence number.
    pub sequence: u64,
    pub role: Role,
    /// The image file, relative to the output directory.
    pub file: String,
    pub restored: bool,
    /// Why the frame is not restored.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// The commanded pan position the frame was taken at, degrees.
    pub position_deg: Option<f64>,
    /// The pair's commanded pan (rotated minus reference), degrees.
    pub commanded_pan_deg: Option<f64>,
    /// The pair's pan as estimated from the images, degrees.
    pub estimated_pan_deg: Option<f64>,
    /// Fraction of this frame's pixels found to be adherent noise.
    pub noise_fraction: Option<f64>,
    pub movers: Vec<Mover>,
}

/// A frame to write.
#[derive(Debug, Clone)]
pub struct OutFrame {
    pub image: RgbImage,
    pub wall_time: SystemTime,
    /// The record, whose `time` and `file` the writer fills in.
    pub record: FrameRecord,
}

/// How frames are encoded and what is kept.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OutputSettings {
    pub format: ImageFormat,
    pub jpeg_quality: u8,
    pub limits: Limits,
}

/// Why a frame was not written.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    #[error("cannot encode {0}: {1}")]
    Encode(String, image::ImageError),
    #[error("cannot write {0}: {1}")]
    Io(PathBuf, io::Error),
}

/// Writes frames and log lines under one directory and applies retention.
#[derive(Debug)]
pub struct Writer {
    dir: PathBuf,
    settings: OutputSettings,
    /// Frame files written (and found at start), oldest first.
    stored: VecDeque<StoredFile>,
}

impl Writer {
    /// Opens (creating it if needed) the output directory: removes
    /// temporaries left by a crash, cuts a torn last log line, and indexes
    /// existing frames for retention.
    pub fn open(dir: &Path, settings: OutputSettings) -> Result<Self, WriteError> {
        fs::create_dir_all(dir).map_err(|e| WriteError::Io(dir.to_path_buf(), e))?;
        let mut writer = Writer {
            dir: dir.to_path_buf(),
            settings,
            stored: VecDeque::new(),
        };
        writer
            .scan()
            .map_err(|e| WriteError::Io(dir.to_path_buf(), e))?;
        let log = dir.join(LOG_NAME);
        repair_log(&log).map_err(|e| WriteError::Io(log, e))?;
        Ok(writer)
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Applies changed settings (config reload).
    pub fn set_settings(&mut self, settings: OutputSettings) {
        self.settings = settings;
    }

    /// Frames currently kept.
    pub fn stored(&self) -> impl Iterator<Item = &StoredFile> {
        self.stored.iter()
    }

    fn scan(&mut self) -> io::Result<()> {
        remove_temporaries(&self.dir)?;
        let mut found = Vec::new();
        for day in fs::read_dir(&self.dir)? {
            let day = day?;
            if !day.file_type()?.is_dir() || !is_day_name(&day.file_name().to_string_lossy()) {
                continue;
            }
            remove_temporaries(&day.path())?;
            for entry in fs::read_dir(day.path())? {
                let entry = entry?;
                let name = entry.file_name().to_string_lossy().into_owned();
                if let Some(captured) = parse_stamp(&name) {
                    let bytes = entry.metadata()?.len();
                    found.push((
                        name,
                        StoredFile {
                            path: entry.path(),
                            bytes,
                            captured,
                        },
                    ));
                }
            }
        }
        found.sort_by(|a, b| a.0.cmp(&b.0));
        self.stored = found.into_iter().map(|(_, f)| f).collect();
        Ok(())
    }

    /// Encodes and writes one frame, then its log line, then applies
    /// retention. On error nothing of this frame is left behind.
    pub fn write(&mut self, frame: OutFrame) -> Result<FrameRecord, WriteError> {
        let OutFrame {
            image,
            wall_time,
            mut record,
        } = frame;
        let day = day_name(wall_time);
        let name = format!(
            "{}-c{:06}-{}.{}",
            compact_stamp(wall_time),
            record.cycle,
            record.role.tag(),
            self.settings.format.extension()
        );
        record.time = rfc3339(wall_time);
        record.file = format!("{day}/{name}");

        let bytes = encode(&image, self.settings.format, self.settings.jpeg_quality)
            .map_err(|e| WriteError::Encode(record.file.clone(), e))?;
        let day_dir = self.dir.join(&day);
        fs::create_dir_all(&day_dir).map_err(|e| WriteError::Io(day_dir.clone(), e))?;
        let path = day_dir.join(&name);
        let mut written = write_atomically(&path, &bytes);
        if written
            .as_ref()
            .is_err_and(|e| e.raw_os_error() == Some(libc::ENOSPC))
            && self.apply_retention(SystemTime::now()) > 0
        {
            // Disk full, and retention made room: try once more.
            written = write_atomically(&path, &bytes);
        }
        written.map_err(|e| WriteError::Io(path.clone(), e))?;

        let mut line = serde_json::to_string(&record).expect("records serialise");
        line.push('\n');
        let log = self.dir.join(LOG_NAME);
        if let Err(e) = append_to_log(&log, line.as_bytes()) {
            // An image without its log line would be an orphan: take it back.
            let _ = fs::remove_file(&path);
            return Err(WriteError::Io(log, e));
        }
        self.stored.push_back(StoredFile {
            path,
            bytes: bytes.len() as u64,
            captured: wall_time,
        });
        self.apply_retention(SystemTime::now());
        Ok(record)
    }

    /// Deletes what the retention limits say, oldest first. Returns how many
    /// files were deleted.
    pub fn apply_retention(&mut self, now: SystemTime) -> usize {
        let limits = self.settings.limits;
        if limits.max_bytes.is_none() && limits.min_free_bytes.is_none() && limits.max_age.is_none()
        {
            return 0;
        }
        let free = limits
            .min_free_bytes
            .and_then(|_| retention::free_bytes(&self.dir).ok());
        let files: Vec<StoredFile> = self.stored.iter().cloned().collect();
        let doomed = retention::plan(&files, &limits, free, now);
        let count = doomed.len();
        for _ in 0..count {
            let Some(file) = self.stored.pop_front() else {
                break;
            };
            match fs::remove_file(&file.path) {
                Ok(()) => {}
                Err(e) if e.kind() == io::ErrorKind::NotFound => {}
                Err(e) => {
                    tracing::warn!(error = %e, "retention: cannot delete {}", file.path.display())
                }
            }
            if let Some(parent) = file.path.parent() {
                // Fails while the day still holds frames, as intended.
                let _ = fs::remove_dir(parent);
            }
        }
        if count > 0 {
            tracing::debug!(deleted = count, "retention");
        }
        count
    }
}

/// Encodes an image in memory.
pub fn encode(
    image: &RgbImage,
    format: ImageFormat,
    jpeg_quality: u8,
) -> Result<Vec<u8>, image::ImageError> {
    use image::ImageEncoder;
    let mut bytes = Vec::with_capacity(image.as_raw().len() / 2);
    match format {
        ImageFormat::Png => image::codecs::png::PngEncoder::new_with_quality(
            &mut bytes,
            image::codecs::png::CompressionType::Fast,
            image::codecs::png::FilterType::Adaptive,
        )
        .write_image(
            image.as_raw(),
            image.width(),
            image.height(),
            image::ExtendedColorType::Rgb8,
        )?,
        ImageFormat::Jpeg => {
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, jpeg_quality)
                .write_image(
                    image.as_raw(),
                    image.width(),
                    image.height(),
                    image::ExtendedColorType::Rgb8,
                )?
        }
    }
    Ok(bytes)
}

/// Removes a temporary file unless the write completed.
struct TempGuard<'a> {
    path: &'a Path,
    armed: bool,
}

impl Drop for TempGuard<'_> {
    fn drop(&mut self) {
        if self.armed {
            let _ = fs::remove_file(self.path);
        }
    }
}

/// The temporary name for `path`: hidden, same directory, `.tmp` suffix.
pub fn temp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp"))
}

/// Writes `bytes` to `path` through a temporary in the same directory:
/// write, fsync, rename, fsync the directory.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let temp = temp_path(path);
    let mut guard = TempGuard {
        path: &temp,
        armed: true,
    };
    {
        let mut file = OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .open(&temp)?;
        Write::write_all(&mut file, bytes)?;
        file.sync_all()?;
    }
    fs::rename(&temp, path)?;
    guard.armed = false;
    if let Some(parent) = path.parent() {
        // Makes the rename durable; not all file systems allow it.
        if let Ok(dir) = File::open(parent) {
            let _ = dir.sync_all();
        }
    }
    Ok(())
}

/// What the log append needs of a file; [`File`] in the daemon, a fake that
/// fails midway in tests.
#[allow(clippy::len_without_is_empty)]
pub trait LogTarget {
    fn len(&mut self) -> io::Result<u64>;
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()>;
    fn truncate(&mut self, len: u64) -> io::Result<()>;
}

impl LogTarget for File {
    fn len(&mut self) -> io::Result<u64> {
        Ok(self.metadata()?.len())
    }
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        Write::write_all(self, bytes)
    }
    fn truncate(&mut self, len: u64) -> io::Result<()> {
        self.set_len(len)
    }
}

/// Appends one whole line; on failure cuts the target back to its previous
/// length so no partial line stays.
pub fn append_line(target: &mut impl LogTarget, line: &[u8]) -> io::Result<()> {
    let before = target.len()?;
    if let Err(e) = target.write_all(line) {
        let _ = target.truncate(before);
        return Err(e);
    }
    Ok(())
}

fn append_to_log(log: &Path, line: &[u8]) -> io::Result<()> {
    let mut file = OpenOptions::new().append(true).create(true).open(log)?;
    append_line(&mut file, line)
}

/// Cuts a torn last line (from a power loss mid-append) off the log.
pub fn repair_log(log: &Path) -> io::Result<()> {
    let bytes = match fs::read(log) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(e),
    };
    if bytes.is_empty() || bytes.ends_with(b"\n") {
        return Ok(());
    }
    let keep = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
    tracing::warn!(
        "{}: removing a torn last line ({} bytes)",
        log.display(),
        bytes.len() - keep
    );
    OpenOptions::new()
        .write(true)
        .open(log)?
        .set_len(keep as u64)
}

/// Removes our temporaries (`.*.tmp`) from one directory.
fn remove_temporaries(dir: &Path) -> io::Result<()> {
    for entry in fs::read_dir(dir)? {
        let entry = entry?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') && name.ends_with(".tmp") && entry.file_type()?.is_file() {
            fs::remove_file(entry.path())?;
        }
    }
    Ok(())
}

/// UTC civil date and time of a wall-clock instant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Civil {
    year: i64,
    month: u32,
    day: u32,
    hour: u32,
    minute: u32,
    second: u32,
    millis: u32,
}

fn civil(t: SystemTime) -> Civil {
    // Times before 1970 do not occur on a running camera; clamp to the epoch.
    let since = t.duration_since(UNIX_EPOCH).unwrap_or(Duration::ZERO);
    let secs = since.as_secs() as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    let (year, month, day) = civil_from_days(days);
    Civil {
        year,
        month,
        day,
        hour: (rem / 3600) as u32,
        minute: (rem / 60 % 60) as u32,
        second: (rem % 60) as u32,
        millis: since.subsec_millis(),
    }
}

/// Days since 1970-01-01 to (year, month, day), proleptic Gregorian
/// (H. Hinnant's algorithm).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let month = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let year = yoe + era * 400 + i64::from(month <= 2);
    (year, month, day)
}

fn days_from_civil(year: i64, month: u32, day: u32) -> i64 {
    let year = if month <= 2 { year - 1 } else { year };
    let era = year.div_euclid(400);
    let yoe = year.rem_euclid(400);
    let m = i64::from(month);
    let doy = (153 * (if m > 2 { m - 3 } else { m + 9 }) + 2) / 5 + i64::from(day) - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

/// `2026-12-13T00:15:30.123Z`.
pub fn rfc3339(t: SystemTime) -> String {
    let c = civil(t);
    format!(
        "{:04}-{:02}-{:02}T{:02}:{:02}:{:02}.{:03}Z",
        c.year, c.month, c.day, c.hour, c.minute, c.second, c.millis
    )
}

/// `20261213T001530.123Z`: sorts by time as text.
pub fn compact_stamp(t: SystemTime) -> String {
    let c = civil(t);
    format!(
        "{:04}{:02}{:02}T{:02}{:02}{:02}.{:03}Z",
        c.year, c.month, c.day, c.hour, c.minute, c.second, c.millis
    )
}

/// `2026-12-13`: the folder a frame goes in.
pub fn day_name(t: SystemTime) -> String {
    let c = civil(t);
    format!("{:04}-{:02}-{:02}", c.year, c.month, c.day)
}

fn is_day_name(name: &str) -> bool {
    let b = name.as_bytes();
    b.len() == 10
        && b[4] == b'-'
        && b[7] == b'-'
        && b.iter()
            .enumerate()
            .all(|(i, c)| i == 4 || i == 7 || c.is_ascii_digit())
}

/// The capture time at the start of a frame file name, if it is one of ours.
pub fn parse_stamp(name: &str) -> Option<SystemTime> {
    let s = name.get(..20)?;
    let b = s.as_bytes();
    if b[8] != b'T' || b[15] != b'.' || b[19] != b'Z' {
        return None;
    }
    let num = |r: std::ops::Range<usize>| -> Option<u32> {
        let part = s.get(r)?;
        part.bytes()
            .all(|c| c.is_ascii_digit())
            .then(|| part.parse().ok())?
    };
    let (year, month, day) = (num(0..4)?, num(4..6)?, num(6..8)?);
    let (hour, minute, second, millis) = (num(9..11)?, num(11..13)?, num(13..15)?, num(16..19)?);
    if !(1..=12).contains(&month)
        || !(1..=31).contains(&day)
        || hour > 23
        || minute > 59
        || second > 60
    {
        return None;
    }
    let days = days_from_civil(i64::from(year), month, day);
    let secs = u64::try_from(days * 86_400 + i64::from(hour * 3600 + minute * 60 + second)).ok()?;
    Some(UNIX_EPOCH + Duration::from_secs(secs) + Duration::from_millis(u64::from(millis)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn at(secs: u64, millis: u64) -> SystemTime {
        UNIX_EPOCH + Duration::from_secs(secs) + Duration::from_millis(millis)
    }

    #[test]
    fn formats_utc_times() {
        // 2026-12-13T00:15:30.123Z = 1_797_120_930 s.
        let t = at(1_797_120_930, 123);
        assert_eq!(rfc3339(t), "2026-12-13T00:15:30.123Z");
        assert_eq!(compact_stamp(t), "20261213T001530.123Z");
        assert_eq!(day_name(t), "2026-12-13");
        assert_eq!(rfc3339(at(951_782_400, 0)), "2000-02-29T00:00:00.000Z");
        assert_eq!(rfc3339(UNIX_EPOCH), "1970-01-01T00:00:00.000Z");
    }

    proptest! {
        #[test]
        fn stamps_parse_back_and_sort_like_time(a in 0u64..8_000_000_000_000, b in 0u64..8_000_000_000_000) {
            let (ta, tb) = (UNIX_EPOCH + Duration::from_millis(a), UNIX_EPOCH + Duration::from_millis(b));
            let (sa, sb) = (compact_stamp(ta), compact_stamp(tb));
            prop_assert_eq!(parse_stamp(&format!("{sa}-c000001-ref.png")), Some(ta));
            prop_assert_eq!(sa.cmp(&sb), a.cmp(&b));
        }

        #[test]
        fn parse_stamp_never_panics(name in "\\PC{0,40}") {
            let _ = parse_stamp(&name);
        }
    }

    #[test]
    fn rejects_names_that_are_not_ours() {
        assert_eq!(parse_stamp("frames.jsonl"), None);
        assert_eq!(parse_stamp("20261313T001530.123Z-x.png"), None);
        assert_eq!(parse_stamp("2026121xT001530.123Z-x.png"), None);
    }

    /// A log file that accepts `room` more bytes, then fails (a short write).
    struct FailingLog {
        data: Vec<u8>,
        room: usize,
    }

    impl LogTarget for FailingLog {
        fn len(&mut self) -> io::Result<u64> {
            Ok(self.data.len() as u64)
        }
        fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
            let n = bytes.len().min(self.room);
            self.data.extend_from_slice(&bytes[..n]);
            self.room -= n;
            if n < bytes.len() {
                return Err(io::Error::from_raw_os_error(libc::ENOSPC));
            }
            Ok(())
        }
        fn truncate(&mut self, len: u64) -> io::Result<()> {
            self.data.truncate(len as usize);
            Ok(())
        }
    }

    proptest! {
        #[test]
        fn log_holds_only_whole_lines(room in 0usize..200, lines in proptest::collection::vec("[a-z]{1,30}", 1..10)) {
            let mut log = FailingLog { data: Vec::new(), room };
            for line in &lines {
                let _ = append_line(&mut log, format!("{line}\n").as_bytes());
            }
            let text = String::from_utf8(log.data).unwrap();
            prop_assert!(text.is_empty() || text.ends_with('\n'));
            let written: Vec<&str> = text.lines().collect();
            prop_assert_eq!(&written[..], &lines[..written.len()].iter().map(String::as_str).collect::<Vec<_>>()[..]);
        }
    }

    #[test]
    fn repair_cuts_a_torn_last_line() {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join(LOG_NAME);
        fs::write(&log, "{\"a\":1}\n{\"b\":").unwrap();
        repair_log(&log).unwrap();
        assert_eq!(fs::read_to_string(&log).unwrap(), "{\"a\":1}\n");
        repair_log(&log).unwrap();
        assert_eq!(fs::read_to_string(&log).unwrap(), "{\"a\":1}\n");
    }

    fn settings(limits: Limits) -> OutputSettings {
        OutputSettings {
            format: ImageFormat::Png,
            jpeg_quality: 90,
            limits,
        }
    }

    fn frame(cycle: u64, wall_time: SystemTime) -> OutFrame {
        OutFrame {
            image: RgbImage::from_fn(32, 24, |x, y| {
                image::Rgb([x as u8 * 8, y as u8 * 10, cycle as u8])
            }),
            wall_time,
            record: FrameRecord {
                time: String::new(),
                cycle,
                sequence: cycle,
                role: Role::Rotated,
                file: String::new(),
                restored: true,
                reason: None,
                position_deg: Some(5.0),
                commanded_pan_deg: Some(5.0),
                estimated_pan_deg: Some(5.02),
                noise_fraction: Some(0.01),
                movers: vec![Mover {
                    bbox: [1, 2, 3, 4],
                    pixels: 9,
                    frame: MoverFrame::Rotated,
                }],
            },
        }
    }

    #[test]
    fn writes_frames_and_matching_log_lines() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = Writer::open(dir.path(), settings(Limits::default())).unwrap();
        let t = at(1_797_120_930, 123);
        let rec = w.write(frame(42, t)).unwrap();
        assert_eq!(rec.file, "2026-12-13/20261213T001530.123Z-c000042-rot.png");
        let img = image::open(dir.path().join(&rec.file)).unwrap().to_rgb8();
        assert_eq!(img, frame(42, t).image);
        let log = fs::read_to_string(dir.path().join(LOG_NAME)).unwrap();
        let parsed: FrameRecord = serde_json::from_str(log.lines().next().unwrap()).unwrap();
        assert_eq!(parsed, rec);
        assert_eq!(parsed.time, "2026-12-13T00:15:30.123Z");
    }

    #[test]
    fn jpeg_frames_decode() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = settings(Limits::default());
        s.format = ImageFormat::Jpeg;
        let mut w = Writer::open(dir.path(), s).unwrap();
        let rec = w.write(frame(1, at(1_797_120_930, 0))).unwrap();
        assert!(rec.file.ends_with(".jpg"));
        assert_eq!(image::open(dir.path().join(&rec.file)).unwrap().width(), 32);
    }

    #[test]
    fn failed_write_leaves_no_trace_and_existing_files_intact() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = Writer::open(dir.path(), settings(Limits::default())).unwrap();
        let t = at(1_797_120_930, 0);
        let first = w.write(frame(1, t)).unwrap();
        let before = fs::read(dir.path().join(&first.file)).unwrap();
        // The day folder turned into a file: every write under it fails, even as root.
        let day = dir.path().join("2026-12-14");
        fs::write(&day, b"not a directory").unwrap();
        assert!(w.write(frame(2, t + Duration::from_secs(86_400))).is_err());
        let log = fs::read_to_string(dir.path().join(LOG_NAME)).unwrap();
        assert_eq!(log.lines().count(), 1);
        assert_eq!(fs::read(dir.path().join(&first.file)).unwrap(), before);
        fs::remove_file(&day).unwrap();
        w.write(frame(2, t + Duration::from_secs(86_400))).unwrap();
        assert_eq!(
            fs::read_to_string(dir.path().join(LOG_NAME))
                .unwrap()
                .lines()
                .count(),
            2
        );
    }

    #[test]
    fn open_removes_temporaries_and_indexes_frames() {
        let dir = tempfile::tempdir().unwrap();
        let t = at(1_797_120_930, 0);
        {
            let mut w = Writer::open(dir.path(), settings(Limits::default())).unwrap();
            w.write(frame(1, t)).unwrap();
            w.write(frame(2, t + Duration::from_secs(1))).unwrap();
        }
        let stale = dir
            .path()
            .join("2026-12-13/.20261213T001531.000Z-c000003-rot.png.tmp");
        fs::write(&stale, b"half").unwrap();
        let w = Writer::open(dir.path(), settings(Limits::default())).unwrap();
        assert!(!stale.exists());
        let times: Vec<_> = w.stored().map(|f| f.captured).collect();
        assert_eq!(times, vec![t, t + Duration::from_secs(1)]);
    }

    #[test]
    fn retention_keeps_the_byte_budget_oldest_first() {
        let dir = tempfile::tempdir().unwrap();
        let t = at(1_797_120_930, 0);
        let mut probe =
            Writer::open(&dir.path().join("probe"), settings(Limits::default())).unwrap();
        let size = {
            let rec = probe.write(frame(0, t)).unwrap();
            fs::metadata(dir.path().join("probe").join(rec.file))
                .unwrap()
                .len()
        };
        let limits = Limits {
            max_bytes: Some(size * 3),
            ..Limits::default()
        };
        let mut w = Writer::open(&dir.path().join("out"), settings(limits)).unwrap();
        let mut files = Vec::new();
        for i in 0..6 {
            files.push(w.write(frame(0, t + Duration::from_secs(i))).unwrap().file);
        }
        let exists: Vec<bool> = files
            .iter()
            .map(|f| dir.path().join("out").join(f).exists())
            .collect();
        assert_eq!(exists, vec![false, false, false, true, true, true]);
    }

    #[test]
    fn retention_by_age_removes_empty_day_folders() {
        let dir = tempfile::tempdir().unwrap();
        let limits = Limits {
            max_age: Some(Duration::from_secs(86_400)),
            ..Limits::default()
        };
        let mut w = Writer::open(dir.path(), settings(limits)).unwrap();
        let old = at(1_797_120_930, 0);
        // Written "now" is far later than `old`: the write itself triggers retention.
        w.settings.limits = Limits::default();
        w.write(frame(1, old)).unwrap();
        w.settings.limits = limits;
        assert_eq!(w.apply_retention(old + Duration::from_secs(2 * 86_400)), 1);
        assert!(!dir.path().join("2026-12-13").exists());
        assert!(dir.path().join(LOG_NAME).exists());
    }
}
