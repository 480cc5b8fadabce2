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

use super::retention::{self, FreeSpace, Limits, StatVfs, StoredFile};
use crate::pipeline::FrameSide;
use image::{GrayImage, RgbImage};
use serde::{Deserialize, Serialize};
use std::collections::{HashSet, VecDeque};
use std::fs::{self, File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{SystemTime, UNIX_EPOCH};
use time::format_description::FormatItem;
use time::macros::format_description;
use time::{Date, OffsetDateTime, PrimitiveDateTime};
use wiperd_hal::Frame;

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

/// Which frames' images are saved (`output.save`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SaveMode {
    /// Every frame.
    All,
    /// The frames of events (with a pre-roll) and keyframes.
    Events,
}

/// Why a frame's image was saved with `output.save = "events"` (its
/// line's `saved`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Saved {
    /// An event was followed in it, or it came after an event's first
    /// sighting and before the event was confirmed (the pre-roll).
    Event,
    /// The one frame of its `output.keyframe_interval_s`.
    Keyframe,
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
    /// The image file, relative to the output directory; absent when the
    /// image was not saved (`output.save = "events"`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub file: Option<String>,
    /// With `output.save = "events"`, why the image was saved; absent
    /// with `save = "all"` and for a frame whose image was not saved.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub saved: Option<Saved>,
    /// The frame as captured, unaltered (PNG), relative to the output
    /// directory; written with `output.raw = true`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub raw_file: Option<String>,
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
    /// Shared with the watchers, which see it without a copy.
    pub image: Arc<RgbImage>,
    pub wall_time: SystemTime,
    /// The record, whose `time`, `file` and `raw_file` the writer fills in.
    pub record: FrameRecord,
    /// The frame as captured, kept beside the written one with
    /// `output.raw = true`.
    pub raw: Option<Arc<Frame>>,
    /// Glass noise in `image`'s pixels (255 = noise), for the watchers;
    /// `None` when the frame was not restored. Not written.
    pub noise: Option<Arc<GrayImage>>,
}

/// How frames are encoded and what is kept.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OutputSettings {
    pub format: ImageFormat,
    pub jpeg_quality: u8,
    pub limits: Limits,
    /// Also keep each frame as captured, as `…-raw.png` (`output.raw`),
    /// for the frames whose image is saved.
    pub raw: bool,
    pub save: SaveMode,
    pub keyframe_interval: std::time::Duration,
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
    free_space: Box<dyn FreeSpace>,
    /// The free-space floor was found unreachable (and that was said).
    floor_unreachable: bool,
    /// Event snapshots under `events/`, oldest first, and when they were
    /// last indexed.
    event_files: VecDeque<StoredFile>,
    events_scanned: Option<std::time::Instant>,
}

/// How often the writer lists `events/` again for retention: the events
/// stage adds snapshots there, a few per event.
const EVENTS_RESCAN: std::time::Duration = std::time::Duration::from_secs(30);

impl Writer {
    /// Opens (creating it if needed) the output directory: removes
    /// temporaries left by a crash, cuts a torn last log line, and indexes
    /// existing frames for retention.
    pub fn open(dir: &Path, settings: OutputSettings) -> Result<Self, WriteError> {
        Self::open_with(dir, settings, Box::new(StatVfs))
    }

    /// [`open`](Self::open), asking `free_space` for the volume's free
    /// space (tests simulate a small volume).
    pub fn open_with(
        dir: &Path,
        settings: OutputSettings,
        free_space: Box<dyn FreeSpace>,
    ) -> Result<Self, WriteError> {
        fs::create_dir_all(dir).map_err(|e| WriteError::Io(dir.to_path_buf(), e))?;
        let mut writer = Writer {
            dir: dir.to_path_buf(),
            settings,
            stored: VecDeque::new(),
            free_space,
            floor_unreachable: false,
            event_files: VecDeque::new(),
            events_scanned: None,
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

    pub fn settings(&self) -> OutputSettings {
        self.settings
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
                    found.push((name, entry.path(), bytes, captured));
                }
            }
        }
        found.sort_by(|a, b| a.0.cmp(&b.0));
        // A raw companion (`<stamp>-c<cycle>-raw.png`) sorts just before
        // its frame (`-ref`, `-rot`): it joins that frame. An unrestored
        // frame's file is its own raw one.
        let mut stored: VecDeque<StoredFile> = VecDeque::new();
        let mut companion: Option<(String, PathBuf, u64)> = None;
        for (name, path, bytes, captured) in found {
            let frame_key = name.rsplit_once('-').map(|(k, _)| k.to_string());
            if let Some((key, raw_path, raw_bytes)) = companion.take() {
                if frame_key.as_deref() == Some(key.as_str()) {
                    stored.push_back(StoredFile {
                        path,
                        bytes: bytes + raw_bytes,
                        captured,
                        raw: Some(raw_path),
                    });
                    continue;
                }
                // A raw file on its own: an unrestored frame.
                let raw_captured = parse_stamp(&key).unwrap_or(captured);
                stored.push_back(StoredFile {
                    path: raw_path,
                    bytes: raw_bytes,
                    captured: raw_captured,
                    raw: None,
                });
            }
            if name.ends_with("-raw.png") {
                companion = frame_key.map(|k| (k, path, bytes));
                continue;
            }
            stored.push_back(StoredFile {
                path,
                bytes,
                captured,
                raw: None,
            });
        }
        if let Some((key, path, bytes)) = companion {
            if let Some(captured) = parse_stamp(&key) {
                stored.push_back(StoredFile {
                    path,
                    bytes,
                    captured,
                    raw: None,
                });
            }
        }
        self.stored = stored;
        Ok(())
    }

    /// Encodes and writes one frame (and, with `raw`, the frame as
    /// captured), then its log line, then applies retention. On error
    /// nothing of this frame is left behind.
    pub fn write(&mut self, frame: OutFrame) -> Result<FrameRecord, WriteError> {
        let OutFrame {
            image,
            wall_time,
            mut record,
            raw,
            noise: _,
        } = frame;
        let day = day_name(wall_time);
        let base = format!("{}-c{:06}", compact_stamp(wall_time), record.cycle);
        let name = self.file_name(&record, wall_time);
        let raw_name = format!("{base}-{}.png", Role::Raw.tag());
        record.time = rfc3339(wall_time);
        let file = format!("{day}/{name}");
        record.file = Some(file.clone());

        let bytes = encode(&image, self.settings.format, self.settings.jpeg_quality)
            .map_err(|e| WriteError::Encode(file.clone(), e))?;
        let day_dir = self.dir.join(&day);
        fs::create_dir_all(&day_dir).map_err(|e| WriteError::Io(day_dir.clone(), e))?;
        let path = day_dir.join(&name);
        let raw = raw.filter(|_| self.settings.raw);
        let mut raw_path = None;
        let mut total = bytes.len() as u64;
        if let Some(frame) = raw {
            record.raw_file = Some(format!("{day}/{raw_name}"));
            // An unrestored PNG frame is its own raw file.
            if raw_name != name {
                let raw_bytes = encode(&frame.image, ImageFormat::Png, 0)
                    .map_err(|e| WriteError::Encode(raw_name.clone(), e))?;
                let p = day_dir.join(&raw_name);
                self.write_with_room(&p, &raw_bytes)?;
                total += raw_bytes.len() as u64;
                raw_path = Some(p);
            }
        }
        let take_back = |raw_path: &Option<PathBuf>| {
            if let Some(p) = raw_path {
                let _ = fs::remove_file(p);
            }
        };
        if let Err(e) = self.write_with_room(&path, &bytes) {
            take_back(&raw_path);
            return Err(e);
        }

        let mut line = serde_json::to_string(&record).expect("records serialise");
        line.push('\n');
        let log = self.dir.join(LOG_NAME);
        if let Err(e) = append_to_log(&log, line.as_bytes()) {
            // An image without its log line would be an orphan: take it back.
            let _ = fs::remove_file(&path);
            take_back(&raw_path);
            return Err(WriteError::Io(log, e));
        }
        self.stored.push_back(StoredFile {
            path,
            bytes: total,
            captured: wall_time,
            raw: raw_path,
        });
        // Not apply_retention: that lists events/ again every time.
        self.retention_pass(SystemTime::now(), 0);
        Ok(record)
    }

    /// The file name (no directory) a frame's image gets.
    fn file_name(&self, record: &FrameRecord, wall_time: SystemTime) -> String {
        format!(
            "{}-c{:06}-{}.{}",
            compact_stamp(wall_time),
            record.cycle,
            record.role.tag(),
            self.settings.format.extension()
        )
    }

    /// Where [`write`](Self::write) puts a frame's image, relative to the
    /// output directory: known before it is written, so that an event
    /// can name the frame it was seen in.
    pub fn planned_file(&self, record: &FrameRecord, wall_time: SystemTime) -> String {
        format!(
            "{}/{}",
            day_name(wall_time),
            self.file_name(record, wall_time)
        )
    }

    /// Writes the log line of a frame whose image is not saved (no `file`,
    /// no `raw_file`, no `saved`).
    pub fn log_unsaved(
        &mut self,
        mut record: FrameRecord,
        wall_time: SystemTime,
    ) -> Result<FrameRecord, WriteError> {
        record.time = rfc3339(wall_time);
        record.file = None;
        record.raw_file = None;
        record.saved = None;
        let mut line = serde_json::to_string(&record).expect("records serialise");
        line.push('\n');
        let log = self.dir.join(LOG_NAME);
        append_to_log(&log, line.as_bytes()).map_err(|e| WriteError::Io(log, e))?;
        Ok(record)
    }

    /// Writes a file; when the disk is full, lets retention make room for
    /// it and tries once more.
    fn write_with_room(&mut self, path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
        let mut written = write_atomically(path, bytes);
        if written
            .as_ref()
            .is_err_and(|e| e.raw_os_error() == Some(libc::ENOSPC))
            && self.retention_pass(SystemTime::now(), bytes.len() as u64) > 0
        {
            written = write_atomically(path, bytes);
        }
        written.map_err(|e| WriteError::Io(path.to_path_buf(), e))
    }

    /// Deletes what the retention limits say, oldest first, and the log
    /// lines of what it deleted. Returns how many files were deleted
    /// (frames and event snapshots).
    pub fn apply_retention(&mut self, now: SystemTime) -> usize {
        self.events_scanned = None;
        self.retention_pass(now, 0)
    }

    /// Indexes the event snapshots (written by the events stage) again if
    /// the index is older than [`EVENTS_RESCAN`]: they count toward the
    /// limits like the frames.
    /// Returns whether it did.
    fn refresh_event_files(&mut self) -> bool {
        if self
            .events_scanned
            .is_some_and(|t| t.elapsed() < EVENTS_RESCAN)
        {
            return false;
        }
        self.events_scanned = Some(std::time::Instant::now());
        let dir = self.dir.join(crate::events::tracker::SNAPSHOT_DIR);
        let mut found: Vec<StoredFile> = fs::read_dir(&dir)
            .into_iter()
            .flatten()
            .flatten()
            .filter(|e| !e.file_name().to_string_lossy().starts_with('.'))
            .filter_map(|e| {
                let meta = e.metadata().ok()?;
                meta.is_file().then(|| StoredFile {
                    path: e.path(),
                    bytes: meta.len(),
                    captured: meta.modified().unwrap_or(UNIX_EPOCH),
                    raw: None,
                })
            })
            .collect();
        found.sort_by_key(|f| f.captured);
        self.event_files = found.into();
        true
    }

    /// Bytes of the two logs, which count toward `max_bytes`.
    fn log_bytes(&self) -> u64 {
        [LOG_NAME, crate::daemon::events_stage::EVENTS_LOG]
            .iter()
            .filter_map(|name| fs::metadata(self.dir.join(name)).ok())
            .map(|m| m.len())
            .sum()
    }

    fn retention_pass(&mut self, now: SystemTime, need: u64) -> usize {
        let mut limits = self.settings.limits;
        if limits.max_bytes.is_none() && limits.min_free_bytes.is_none() && limits.max_age.is_none()
        {
            return 0;
        }
        let rescanned = self.refresh_event_files();
        // The logs take their share of the byte budget first (they shrink
        // as the files they name go).
        let logs = self.log_bytes();
        limits.max_bytes = limits
            .max_bytes
            .filter(|&b| b > 0)
            .map(|b| b.saturating_sub(logs).max(1));
        let free = limits
            .min_free_bytes
            .and_then(|_| self.free_space.free_bytes(&self.dir).ok());
        // Frames and event snapshots, oldest first (each list is).
        let mut files: Vec<(bool, StoredFile)> = self
            .stored
            .iter()
            .map(|f| (true, f.clone()))
            .chain(self.event_files.iter().map(|f| (false, f.clone())))
            .collect();
        files.sort_by_key(|(_, f)| f.captured);
        let (kinds, files): (Vec<bool>, Vec<StoredFile>) = files.into_iter().unzip();
        let pass = retention::plan_pass(&files, &limits, free, need, now);
        self.say_floor(pass.floor_unreachable, limits.min_free_bytes);
        let mut deleted = HashSet::new();
        let mut newest_deleted = None;
        for &is_frame in &kinds[..pass.delete] {
            let queue = if is_frame {
                &mut self.stored
            } else {
                &mut self.event_files
            };
            let Some(file) = queue.pop_front() else {
                break;
            };
            newest_deleted = newest_deleted.max(Some(file.captured));
            for path in std::iter::once(&file.path).chain(&file.raw) {
                match fs::remove_file(path) {
                    Ok(()) => {}
                    Err(e) if e.kind() == io::ErrorKind::NotFound => {}
                    Err(e) => {
                        tracing::warn!(error = %e, "retention: cannot delete {}", path.display())
                    }
                }
            }
            if !is_frame {
                continue;
            }
            if let Some(parent) = file.path.parent() {
                // Fails while the day still holds frames, as intended.
                let _ = fs::remove_dir(parent);
            }
            if let Ok(relative) = file.path.strip_prefix(&self.dir) {
                deleted.insert(relative.to_string_lossy().into_owned());
            }
        }
        if let Some(until) = newest_deleted {
            tracing::debug!(deleted = pass.delete, "retention");
            let log = self.dir.join(LOG_NAME);
            if let Err(e) = trim_log(&log, &deleted, Some(&rfc3339(until))) {
                tracing::warn!(error = %e, "retention: cannot trim {}", log.display());
            }
        }
        // Events last seen before what went are trimmed with it, and those
        // older than max_age whether or not a file of that age was left to
        // delete (checked with the snapshot index, not on every write).
        let aged = limits
            .max_age
            .filter(|a| rescanned && !a.is_zero())
            .and_then(|a| now.checked_sub(a));
        if let Some(until) = newest_deleted.max(aged) {
            let oldest = until
                .duration_since(UNIX_EPOCH)
                .map_or(0.0, |d| d.as_secs_f64());
            if let Err(e) = crate::daemon::events_stage::trim_events(&self.dir, oldest) {
                tracing::warn!(error = %e, "retention: cannot trim the events log");
            }
        }
        pass.delete
    }

    /// Warns once when the free-space floor becomes unreachable.
    fn say_floor(&mut self, unreachable: Option<u64>, min_free: Option<u64>) {
        match (unreachable, self.floor_unreachable) {
            (Some(usable), false) => {
                self.floor_unreachable = true;
                tracing::warn!(
                    event = "retention_floor_unreachable",
                    "output.retention.min_free_bytes = {} cannot be met: the volume holding {} \
                     has {usable} bytes for frames in all; keeping the newest frames in all but a \
                     twentieth of that. Lower output.retention.min_free_bytes (0 turns it off) \
                     or give the output a larger volume",
                    min_free.unwrap_or(0),
                    self.dir.display(),
                );
            }
            (None, true) => self.floor_unreachable = false,
            _ => {}
        }
    }
}

/// The fields of a log line a trim needs.
#[derive(Deserialize)]
struct TrimKey {
    file: Option<String>,
    time: Option<String>,
}

/// Rewrites the log without the lines of `deleted` files (paths relative
/// to the output directory) and, when `unsaved_until` is given, without
/// the lines of unsaved frames (no `file`) captured at or before it (an
/// RFC 3339 time as the lines have it: such strings sort by time). The
/// rewrite is atomic: a reader sees the old log or the new one. Lines it
/// cannot read are kept.
pub fn trim_log(
    log: &Path,
    deleted: &HashSet<String>,
    unsaved_until: Option<&str>,
) -> io::Result<()> {
    use std::io::BufRead;
    let file = match File::open(log) {
        Ok(file) => file,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(e),
    };
    // Streams into the temporary: the log may be far larger than memory
    // should hold.
    let mut dropped = 0usize;
    write_atomically_with(log, |out| {
        let mut out = io::BufWriter::new(out);
        for line in io::BufReader::new(file).split(b'\n') {
            let line = line?;
            let gone = serde_json::from_slice::<TrimKey>(&line).is_ok_and(|r| match r.file {
                Some(file) => deleted.contains(&file),
                None => r
                    .time
                    .zip(unsaved_until)
                    .is_some_and(|(time, until)| time.as_str() <= until),
            });
            if gone {
                dropped += 1;
            } else {
                out.write_all(&line)?;
                out.write_all(b"\n")?;
            }
        }
        out.flush()
    })?;
    tracing::debug!(lines = dropped, "trimmed {}", log.display());
    Ok(())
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
    write_atomically_with(path, |file| Write::write_all(file, bytes))
}

/// [`write_atomically`], with `fill` writing the contents.
pub fn write_atomically_with(
    path: &Path,
    fill: impl FnOnce(&mut File) -> io::Result<()>,
) -> io::Result<()> {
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
        fill(&mut file)?;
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

pub fn append_to_log(log: &Path, line: &[u8]) -> io::Result<()> {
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

/// `2026-12-13T00:15:30.123Z`.
const RFC3339_MILLIS: &[FormatItem<'static>] =
    format_description!("[year]-[month]-[day]T[hour]:[minute]:[second].[subsecond digits:3]Z");
/// `20261213T001530.123Z`.
const COMPACT: &[FormatItem<'static>] =
    format_description!("[year][month][day]T[hour][minute][second].[subsecond digits:3]Z");
/// `2026-12-13`.
const DAY: &[FormatItem<'static>] = format_description!("[year]-[month]-[day]");

/// A wall-clock instant in UTC. Times before 1970 do not occur on a running
/// camera; they are clamped to the epoch.
fn utc(t: SystemTime) -> OffsetDateTime {
    OffsetDateTime::from(t.max(UNIX_EPOCH))
}

fn format(t: SystemTime, description: &[FormatItem<'static>]) -> String {
    utc(t)
        .format(description)
        .expect("a 4-digit UTC year formats")
}

/// `2026-12-13T00:15:30.123Z`.
pub fn rfc3339(t: SystemTime) -> String {
    format(t, RFC3339_MILLIS)
}

/// `20261213T001530.123Z`: sorts by time as text.
pub fn compact_stamp(t: SystemTime) -> String {
    format(t, COMPACT)
}

/// `2026-12-13`: the folder a frame goes in.
pub fn day_name(t: SystemTime) -> String {
    format(t, DAY)
}

fn is_day_name(name: &str) -> bool {
    Date::parse(name, DAY).is_ok()
}

/// The capture time at the start of a frame file name, if it is one of ours.
pub fn parse_stamp(name: &str) -> Option<SystemTime> {
    let stamp = PrimitiveDateTime::parse(name.get(..20)?, COMPACT).ok()?;
    let t = SystemTime::from(stamp.assume_utc());
    (t >= UNIX_EPOCH).then_some(t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::time::Duration;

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
            raw: false,
            save: SaveMode::All,
            keyframe_interval: Duration::from_secs(60),
        }
    }

    fn frame(cycle: u64, wall_time: SystemTime) -> OutFrame {
        OutFrame {
            image: Arc::new(RgbImage::from_fn(32, 24, |x, y| {
                image::Rgb([x as u8 * 8, y as u8 * 10, cycle as u8])
            })),
            wall_time,
            record: FrameRecord {
                time: String::new(),
                cycle,
                sequence: cycle,
                role: Role::Rotated,
                file: None,
                saved: None,
                raw_file: None,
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
            raw: None,
            noise: None,
        }
    }

    #[test]
    fn writes_frames_and_matching_log_lines() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = Writer::open(dir.path(), settings(Limits::default())).unwrap();
        let t = at(1_797_120_930, 123);
        let rec = w.write(frame(42, t)).unwrap();
        assert_eq!(
            rec.file.as_deref().unwrap(),
            "2026-12-13/20261213T001530.123Z-c000042-rot.png"
        );
        let img = image::open(dir.path().join(rec.file.as_deref().unwrap()))
            .unwrap()
            .to_rgb8();
        assert_eq!(img, *frame(42, t).image);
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
        assert!(rec.file.as_deref().unwrap().ends_with(".jpg"));
        assert_eq!(
            image::open(dir.path().join(rec.file.as_deref().unwrap()))
                .unwrap()
                .width(),
            32
        );
    }

    #[test]
    fn failed_write_leaves_no_trace_and_existing_files_intact() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = Writer::open(dir.path(), settings(Limits::default())).unwrap();
        let t = at(1_797_120_930, 0);
        let first = w.write(frame(1, t)).unwrap();
        let before = fs::read(dir.path().join(first.file.as_deref().unwrap())).unwrap();
        // The day folder turned into a file: every write under it fails, even as root.
        let day = dir.path().join("2026-12-14");
        fs::write(&day, b"not a directory").unwrap();
        assert!(w.write(frame(2, t + Duration::from_secs(86_400))).is_err());
        let log = fs::read_to_string(dir.path().join(LOG_NAME)).unwrap();
        assert_eq!(log.lines().count(), 1);
        assert_eq!(
            fs::read(dir.path().join(first.file.as_deref().unwrap())).unwrap(),
            before
        );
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
            fs::metadata(dir.path().join("probe").join(rec.file.unwrap()))
                .unwrap()
                .len()
        };
        let line = fs::metadata(dir.path().join("probe").join(LOG_NAME))
            .unwrap()
            .len();
        // The log counts too: a pass sees the lines of four frames.
        let limits = Limits {
            max_bytes: Some(size * 3 + line * 4),
            ..Limits::default()
        };
        let mut w = Writer::open(&dir.path().join("out"), settings(limits)).unwrap();
        let mut files = Vec::new();
        for i in 0..6 {
            files.push(
                w.write(frame(0, t + Duration::from_secs(i)))
                    .unwrap()
                    .file
                    .unwrap(),
            );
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

    /// A frame of `w`×`h` pixels of noise (PNG cannot shrink it), with
    /// its raw original attached.
    fn big_frame(cycle: u64, wall_time: SystemTime, w: u32, h: u32) -> OutFrame {
        let mut state = 0x9e37_79b9_u32.wrapping_mul(cycle as u32 + 1);
        let mut noise = move || {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            state as u8
        };
        let image = RgbImage::from_fn(w, h, |_, _| image::Rgb([noise(), noise(), noise()]));
        let mut f = frame(cycle, wall_time);
        f.record.cycle = cycle;
        f.raw = Some(Arc::new(Frame {
            image: image.clone(),
            timestamp: wiperd_hal::Timestamp::now(),
            wall_time,
            sequence: cycle,
        }));
        f.image = Arc::new(image);
        f
    }

    /// The log's lines, and whether each points at existing files.
    fn log_points_at_existing_files(dir: &Path) -> Vec<FrameRecord> {
        let log = fs::read_to_string(dir.join(LOG_NAME)).unwrap_or_default();
        let records: Vec<FrameRecord> = log
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        for r in &records {
            assert!(
                dir.join(r.file.as_deref().unwrap()).exists(),
                "{:?} is gone",
                r.file
            );
            if let Some(raw) = &r.raw_file {
                assert!(dir.join(raw).exists(), "{raw} is gone");
            }
        }
        records
    }

    #[test]
    fn raw_frames_are_kept_beside_and_deleted_with_their_frame() {
        let dir = tempfile::tempdir().unwrap();
        let t = at(1_797_120_930, 0);
        let mut s = settings(Limits::default());
        s.raw = true;
        s.format = ImageFormat::Jpeg;
        let mut w = Writer::open(dir.path(), s).unwrap();
        let f = big_frame(7, t, 40, 30);
        let raw_image = f.raw.as_ref().unwrap().image.clone();
        let rec = w.write(f).unwrap();
        assert_eq!(
            rec.raw_file.as_deref(),
            Some("2026-12-13/20261213T001530.000Z-c000007-raw.png")
        );
        // Unaltered: PNG, bit for bit what the camera gave.
        let raw = image::open(dir.path().join(rec.raw_file.as_ref().unwrap())).unwrap();
        assert_eq!(raw.to_rgb8(), raw_image);
        let line: FrameRecord = serde_json::from_str(
            fs::read_to_string(dir.path().join(LOG_NAME))
                .unwrap()
                .lines()
                .next()
                .unwrap(),
        )
        .unwrap();
        assert_eq!(line.raw_file, rec.raw_file);

        // An unrestored PNG frame is its own raw file: not written twice.
        let mut s = settings(Limits::default());
        s.raw = true;
        w.set_settings(s);
        let mut f = big_frame(8, t + Duration::from_secs(1), 40, 30);
        f.record.role = Role::Raw;
        let rec = w.write(f).unwrap();
        assert_eq!(rec.raw_file.as_deref(), rec.file.as_deref());

        // A restart finds the pairs again, and retention deletes both.
        drop(w);
        let mut s = settings(Limits {
            max_age: Some(Duration::from_secs(60)),
            ..Limits::default()
        });
        s.raw = true;
        let mut w = Writer::open(dir.path(), s).unwrap();
        let stored: Vec<_> = w.stored().cloned().collect();
        assert_eq!(stored.len(), 2, "{stored:?}");
        assert!(stored[0].raw.is_some() && stored[1].raw.is_none());
        assert_eq!(w.apply_retention(t + Duration::from_secs(61)), 1);
        assert!(!dir.path().join(line.file.as_deref().unwrap()).exists());
        assert!(!dir.path().join(line.raw_file.unwrap()).exists());
        let left = log_points_at_existing_files(dir.path());
        assert_eq!(left.len(), 1);
        assert_eq!(left[0].cycle, 8);
    }

    #[test]
    fn retention_trims_the_log_in_the_same_pass() {
        let dir = tempfile::tempdir().unwrap();
        let t = at(1_797_120_930, 0);
        let size = {
            let mut probe =
                Writer::open(&dir.path().join("probe"), settings(Limits::default())).unwrap();
            let rec = probe.write(frame(0, t)).unwrap();
            fs::metadata(dir.path().join("probe").join(rec.file.unwrap()))
                .unwrap()
                .len()
        };
        let line = fs::metadata(dir.path().join("probe").join(LOG_NAME))
            .unwrap()
            .len();
        let out = dir.path().join("out");
        // The log counts too: a pass sees the lines of four frames.
        let limits = Limits {
            max_bytes: Some(size * 3 + line * 4),
            ..Limits::default()
        };
        let mut w = Writer::open(&out, settings(limits)).unwrap();
        for i in 0..8 {
            // The same picture each time: the same size.
            w.write(frame(0, t + Duration::from_secs(i))).unwrap();
            // After every write (and its retention pass), every line
            // points at a file that exists.
            let records = log_points_at_existing_files(&out);
            assert_eq!(records.len() as u64, (i + 1).min(3));
        }
        // A line that is not ours stays.
        let log = out.join(LOG_NAME);
        let mut text = fs::read_to_string(&log).unwrap();
        text.insert_str(0, "not json\n");
        fs::write(&log, text).unwrap();
        w.write(frame(8, t + Duration::from_secs(8))).unwrap();
        assert!(fs::read_to_string(&log).unwrap().starts_with("not json\n"));
    }

    /// Issue 15: the event snapshots and events.jsonl count toward
    /// max_bytes and go oldest first with the frames.
    #[test]
    fn retention_bounds_event_snapshots_and_the_events_log_too() {
        use crate::daemon::events_stage::EVENTS_LOG;
        let dir = tempfile::tempdir().unwrap();
        let t = at(1_797_120_930, 0);
        let snapshots = dir.path().join("events");
        fs::create_dir_all(&snapshots).unwrap();
        // Two events, an hour before the frames and just after the first.
        let mut lines = String::new();
        for (id, when) in [
            ("old", t - Duration::from_secs(3600)),
            ("new", t + Duration::from_millis(1500)),
        ] {
            for part in ["crop", "frame"] {
                let path = snapshots.join(format!("{id}-{part}.jpg"));
                fs::write(&path, vec![0u8; 20_000]).unwrap();
                File::options()
                    .write(true)
                    .open(&path)
                    .unwrap()
                    .set_modified(when)
                    .unwrap();
            }
            let secs = when.duration_since(UNIX_EPOCH).unwrap().as_secs_f64();
            lines.push_str(&format!(
                "{{\"type\":\"end\",\"before\":null,\"after\":{{\"id\":\"{id}\",\"frame_time\":{secs},\
                 \"snapshot\":{{\"crop\":\"events/{id}-crop.jpg\",\"frame\":\"events/{id}-frame.jpg\",\
                 \"frame_time\":{secs},\"box\":[0,0,1,1],\"score\":1.0}}}}}}\n"
            ));
        }
        fs::write(dir.path().join(EVENTS_LOG), &lines).unwrap();
        let mut w = Writer::open(dir.path(), settings(Limits::default())).unwrap();
        let mut files = Vec::new();
        for i in 0..3 {
            let rec = w.write(frame(i, t + Duration::from_secs(i))).unwrap();
            files.push(rec.file.unwrap());
        }
        // Room for the newer event's snapshots, the logs and two frames at
        // most: the old event's snapshots go first, then the oldest frame.
        let frame_bytes = fs::metadata(dir.path().join(&files[0])).unwrap().len();
        w.set_settings(settings(Limits {
            max_bytes: Some(40_000 + 2 * frame_bytes + w.log_bytes()),
            ..Limits::default()
        }));
        assert_eq!(w.apply_retention(t + Duration::from_secs(3)), 3);
        assert!(!snapshots.join("old-crop.jpg").exists());
        assert!(!snapshots.join("old-frame.jpg").exists());
        assert!(snapshots.join("new-crop.jpg").exists());
        assert!(!dir.path().join(&files[0]).exists());
        assert!(dir.path().join(&files[1]).exists() && dir.path().join(&files[2]).exists());
        // The old event's line went with its snapshots; the new one stays.
        let log = fs::read_to_string(dir.path().join(EVENTS_LOG)).unwrap();
        assert_eq!(log.lines().count(), 1, "{log}");
        assert!(log.contains("\"id\":\"new\""));
        assert_eq!(log_points_at_existing_files(dir.path()).len(), 2);
    }

    /// One policy bounds events.jsonl: the writer's retention. Past
    /// max_age its events go even when no frame of theirs is left to
    /// delete (the events stage keeps no clock of its own for it).
    #[test]
    fn retention_trims_events_past_max_age_with_no_frame_to_delete() {
        use crate::daemon::events_stage::EVENTS_LOG;
        let dir = tempfile::tempdir().unwrap();
        // Now: a write applies retention at the real time.
        let t = SystemTime::now();
        let day = Duration::from_secs(86_400);
        let mut lines = String::new();
        for (id, when) in [("old", t - 2 * day), ("recent", t - day / 2)] {
            let secs = when.duration_since(UNIX_EPOCH).unwrap().as_secs_f64();
            lines.push_str(&format!(
                "{{\"type\":\"end\",\"before\":null,\"after\":{{\"id\":\"{id}\",\"frame_time\":{secs},\"snapshot\":null}}}}\n"
            ));
        }
        fs::write(dir.path().join(EVENTS_LOG), &lines).unwrap();
        let mut w = Writer::open(
            dir.path(),
            settings(Limits {
                max_age: Some(day),
                ..Limits::default()
            }),
        )
        .unwrap();
        let rec = w.write(frame(0, t)).unwrap();
        // Nothing of the old event's age is on disk: no file is deleted.
        assert_eq!(w.apply_retention(t), 0);
        assert!(dir.path().join(rec.file.unwrap()).exists());
        let log = fs::read_to_string(dir.path().join(EVENTS_LOG)).unwrap();
        assert_eq!(log.lines().count(), 1, "{log}");
        assert!(log.contains("\"id\":\"recent\""), "{log}");
        // Half a day later the recent one is past the age too.
        assert_eq!(w.apply_retention(t + day / 2 + Duration::from_secs(1)), 0);
        let log = fs::read_to_string(dir.path().join(EVENTS_LOG)).unwrap();
        assert_eq!(log, "");
    }

    /// A volume of `capacity` bytes holding only the output directory.
    #[derive(Debug)]
    struct SmallVolume {
        dir: PathBuf,
        capacity: u64,
    }

    fn bytes_under(path: &Path) -> u64 {
        fs::read_dir(path)
            .map(|entries| {
                entries
                    .flatten()
                    .map(|e| match e.file_type() {
                        Ok(t) if t.is_dir() => bytes_under(&e.path()),
                        _ => e.metadata().map_or(0, |m| m.len()),
                    })
                    .sum()
            })
            .unwrap_or(0)
    }

    impl FreeSpace for SmallVolume {
        fn free_bytes(&self, _dir: &Path) -> io::Result<u64> {
            Ok(self.capacity.saturating_sub(bytes_under(&self.dir)))
        }
    }

    /// Captures what is logged while `f` runs.
    fn logged(f: impl FnOnce()) -> String {
        #[derive(Clone, Default)]
        struct Buffer(Arc<std::sync::Mutex<Vec<u8>>>);
        impl Write for Buffer {
            fn write(&mut self, b: &[u8]) -> io::Result<usize> {
                self.0.lock().unwrap().extend_from_slice(b);
                Ok(b.len())
            }
            fn flush(&mut self) -> io::Result<()> {
                Ok(())
            }
        }
        let buffer = Buffer::default();
        let writer = buffer.clone();
        let subscriber = tracing_subscriber::fmt()
            .with_writer(move || writer.clone())
            .with_ansi(false)
            .finish();
        // Another test thread may have cached "nobody listens" for these
        // callsites while no subscriber was set: ask them again.
        tracing::subscriber::with_default(subscriber, || {
            tracing::callsite::rebuild_interest_cache();
            f()
        });
        let bytes = buffer.0.lock().unwrap().clone();
        String::from_utf8(bytes).unwrap()
    }

    /// Issue 14: on a 3 MB volume the default 256 MiB floor deleted every
    /// frame, silently. Now the newest frames stay, with one warning.
    #[test]
    fn small_volume_keeps_the_newest_frames_and_warns_once() {
        let dir = tempfile::tempdir().unwrap();
        let volume = SmallVolume {
            dir: dir.path().to_path_buf(),
            capacity: 3 << 20,
        };
        let limits = crate::daemon::config::RetentionConfig::default().limits();
        let t = at(1_797_120_930, 0);
        let mut files = Vec::new();
        let log = logged(|| {
            let mut w = Writer::open_with(dir.path(), settings(limits), Box::new(volume)).unwrap();
            for i in 0..40 {
                let rec = w
                    .write(big_frame(i, t + Duration::from_secs(i), 160, 120))
                    .unwrap();
                files.push(rec.file.unwrap());
            }
        });
        let exists: Vec<bool> = files.iter().map(|f| dir.path().join(f).exists()).collect();
        let kept = exists.iter().filter(|&&e| e).count();
        // 160x120 noise is about 58 kB: a 3 MB volume holds about 50; the
        // twentieth kept free leaves room for more than 30 of the 40.
        assert!(kept > 30, "{kept} kept: {exists:?}");
        assert!(exists[39], "the newest frame was deleted");
        // The kept ones are the newest.
        assert!(exists.windows(2).all(|w| w[0] <= w[1]), "{exists:?}");
        let records = log_points_at_existing_files(dir.path());
        assert_eq!(records.len(), kept);
        assert_eq!(log.matches("cannot be met").count(), 1, "{log}");
        assert!(log.contains("output.retention.min_free_bytes = 268435456 cannot be met"));
    }

    /// The same on a real 3 MB tmpfs, where the machine lets us mount one.
    #[test]
    fn small_tmpfs_keeps_the_newest_frames() {
        let dir = tempfile::tempdir().unwrap();
        let mounted = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", "size=3m", "tmpfs"])
            .arg(dir.path())
            .stderr(std::process::Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        if !mounted {
            eprintln!("skipped: cannot mount a tmpfs here (needs root)");
            return;
        }
        struct Unmount<'a>(&'a Path);
        impl Drop for Unmount<'_> {
            fn drop(&mut self) {
                let _ = std::process::Command::new("umount").arg(self.0).status();
            }
        }
        let _unmount = Unmount(dir.path());
        let limits = crate::daemon::config::RetentionConfig::default().limits();
        let mut w = Writer::open(dir.path(), settings(limits)).unwrap();
        let t = at(1_797_120_930, 0);
        let mut files = Vec::new();
        for i in 0..40 {
            // 58 kB each, 2.3 MB in all, and raw copies as much again.
            let mut s = settings(limits);
            s.raw = true;
            w.set_settings(s);
            let rec = w
                .write(big_frame(i, t + Duration::from_secs(i), 160, 120))
                .unwrap_or_else(|e| panic!("frame {i}: {e}"));
            files.push(rec.file.unwrap());
        }
        let exists: Vec<bool> = files.iter().map(|f| dir.path().join(f).exists()).collect();
        let kept = exists.iter().filter(|&&e| e).count();
        assert!(exists[39] && kept >= 15, "{kept} kept: {exists:?}");
        assert!(exists.windows(2).all(|w| w[0] <= w[1]), "{exists:?}");
        assert_eq!(log_points_at_existing_files(dir.path()).len(), kept);
    }
}
