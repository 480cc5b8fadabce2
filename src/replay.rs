//! `wiperd replay`: the stream restorer on a recorded stream, from files to
//! files, exactly as the daemon runs it.
//!
//! `DIR/frames.jsonl` lists the frames in capture order, one JSON object a
//! line: `file` (relative to DIR), optionally `raw_file` (then that is the
//! frame read: the daemon's own output directory, recorded with
//! `output.raw = true`, replays as it is) and `position_deg` (the commanded
//! pan position; `null` or missing: unknown). Other fields are ignored.
//!
//! The whole manifest is checked first (paths stay inside DIR, files exist,
//! one frame size), then the frames are restored one by one into a staging
//! folder inside OUT, and moved into place only when every output exists: a
//! failure leaves no partial output.

use crate::Failure;
use crate::stream::{FrameOutput, FrameStatus, MoverBox, StreamFrame, StreamRestorer};
use serde::Serialize;
use std::fs;
use std::io::{IsTerminal, Write};
use std::path::{Component, Path, PathBuf};

/// The manifest's name inside DIR.
pub const MANIFEST: &str = "frames.jsonl";
/// The report's name inside OUT.
pub const REPORT: &str = "report.jsonl";
/// A manifest line longer than this is not a frame record.
const MAX_LINE_BYTES: usize = 64 * 1024;
/// At most this many frames per replay (a day of frames every second).
const MAX_FRAMES: usize = 100_000;

#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    /// The recording: a directory holding frames.jsonl and the frames.
    pub dir: PathBuf,
    #[command(flatten)]
    pub calibration: crate::restore::CalibrationArgs,
    /// Output directory (created if missing): STEM.restored.png,
    /// STEM.noise.png, STEM.moving.png per frame and report.jsonl.
    #[arg(long)]
    pub out: PathBuf,
}

/// One frame of the manifest, checked.
#[derive(Debug, Clone, PartialEq)]
pub struct ManifestFrame {
    /// 1-based line number in frames.jsonl.
    pub line: usize,
    /// `file` as written.
    pub file: String,
    /// The frame to read (from `raw_file` where present), inside DIR.
    pub source: PathBuf,
    /// Output names start with this: `file`'s name without folder and extension.
    pub stem: String,
    pub position_deg: Option<f64>,
}

/// A manifest line that cannot be replayed: which line, and why.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{manifest} line {line}: {message}")]
pub struct ManifestError {
    pub manifest: String,
    pub line: usize,
    pub message: String,
}

#[derive(Debug, serde::Deserialize)]
struct Line {
    file: Option<serde_json::Value>,
    raw_file: Option<serde_json::Value>,
    position_deg: Option<serde_json::Value>,
    /// Written by `output.save = "events"`, which saves only some frames.
    saved: Option<serde_json::Value>,
}

/// Why a recording made with `output.save = "events"` is refused: the
/// restoration pairs consecutive frames, and most of them were not kept.
const EVERY_FRAME: &str = "replay needs every frame: record with output.save = \"all\"";

/// Parses and checks `frames.jsonl` text of the recording in `dir`: every
/// path relative and inside `dir` (symbolic links resolved), every file
/// present, positions finite. Blank lines are skipped.
pub fn parse_manifest(dir: &Path, text: &str) -> Result<Vec<ManifestFrame>, ManifestError> {
    let manifest = dir.join(MANIFEST).display().to_string();
    let fail = |line: usize, message: String| ManifestError {
        manifest: manifest.clone(),
        line,
        message,
    };
    let root = dir
        .canonicalize()
        .map_err(|e| fail(0, format!("cannot open the recording directory: {e}")))?;
    let mut frames: Vec<ManifestFrame> = Vec::new();
    let mut stems = std::collections::HashMap::new();
    for (i, raw_line) in text.lines().enumerate() {
        let line = i + 1;
        if raw_line.trim().is_empty() {
            continue;
        }
        if raw_line.len() > MAX_LINE_BYTES {
            return Err(fail(
                line,
                format!("longer than {MAX_LINE_BYTES} bytes: not a frame record"),
            ));
        }
        if frames.len() == MAX_FRAMES {
            return Err(fail(
                line,
                format!("more than {MAX_FRAMES} frames: replay the recording in parts"),
            ));
        }
        let record: Line = serde_json::from_str(raw_line).map_err(|e| {
            fail(
                line,
                format!("not a frame record (one JSON object with a \"file\"): {e}"),
            )
        })?;
        if record.saved.is_some() {
            return Err(fail(
                line,
                format!(
                    "recorded with output.save = \"events\" (only some frames kept); {EVERY_FRAME}"
                ),
            ));
        }
        let path_field =
            |name: &str, v: Option<serde_json::Value>| -> Result<Option<String>, ManifestError> {
                match v {
                    None | Some(serde_json::Value::Null) => Ok(None),
                    Some(serde_json::Value::String(s)) if !s.is_empty() => Ok(Some(s)),
                    Some(other) => Err(fail(
                        line,
                        format!("\"{name}\" must be a file name, got {other}"),
                    )),
                }
            };
        let file = path_field("file", record.file)?.ok_or_else(|| {
            fail(
                line,
                format!(
                    "no \"file\": every line names its frame (output.save = \"events\" leaves \
                     it out of frames not saved; {EVERY_FRAME})"
                ),
            )
        })?;
        let raw_file = path_field("raw_file", record.raw_file)?;
        let position_deg = match record.position_deg {
            None | Some(serde_json::Value::Null) => None,
            Some(serde_json::Value::Number(n)) => match n.as_f64() {
                Some(p) if p.is_finite() && p.abs() <= 360.0 => Some(p),
                _ => {
                    return Err(fail(
                        line,
                        format!(
                            "\"position_deg\" must be a finite angle within ±360 degrees, got {n}"
                        ),
                    ));
                }
            },
            Some(other) => {
                return Err(fail(
                    line,
                    format!("\"position_deg\" must be a number of degrees or null, got {other}"),
                ));
            }
        };
        let read = raw_file.as_deref().unwrap_or(&file);
        let source = inside(&root, read).map_err(|m| fail(line, m))?;
        // `file` names the outputs; it must stay inside too even when the
        // raw frame is read instead.
        let stem = Path::new(&file)
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .filter(|s| !s.is_empty() && !s.starts_with('.'))
            .ok_or_else(|| fail(line, format!("\"file\" {file:?} has no usable file name")))?;
        check_relative(&file).map_err(|m| fail(line, m))?;
        if let Some(first) = stems.insert(stem.clone(), line) {
            return Err(fail(
                line,
                format!(
                    "{file:?} has the same name as the frame of line {first}: the outputs would collide"
                ),
            ));
        }
        frames.push(ManifestFrame {
            line,
            file,
            source,
            stem,
            position_deg,
        });
    }
    if frames.is_empty() {
        return Err(fail(1, "no frames: the manifest is empty".into()));
    }
    Ok(frames)
}

/// A relative path of normal components only.
fn check_relative(rel: &str) -> Result<(), String> {
    let p = Path::new(rel);
    if p.is_absolute()
        || !p
            .components()
            .all(|c| matches!(c, Component::Normal(_) | Component::CurDir))
    {
        return Err(format!(
            "{rel:?} leaves the recording directory: paths must be relative, without \"..\""
        ));
    }
    Ok(())
}

/// `rel` resolved inside `root` (canonical), refusing anything that leaves it.
fn inside(root: &Path, rel: &str) -> Result<PathBuf, String> {
    check_relative(rel)?;
    let joined = root.join(rel);
    let real = joined
        .canonicalize()
        .map_err(|e| format!("cannot open {rel:?}: {e}"))?;
    if !real.starts_with(root) {
        return Err(format!(
            "{rel:?} leaves the recording directory (a symbolic link points outside)"
        ));
    }
    if !real.is_file() {
        return Err(format!("{rel:?} is not a file"));
    }
    Ok(real)
}

/// One line of `report.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct ReportLine {
    /// The frame's `file`, as in the manifest.
    pub file: String,
    /// The frame's manifest line.
    pub line: usize,
    /// "restored" or "passed_through".
    pub status: String,
    /// Why it passed through (a snake_case code), if it did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// Noise found but nothing replaced, and why (a snake_case code).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fills_withheld: Option<String>,
    pub restored_file: String,
    pub noise_file: String,
    pub moving_file: String,
    /// Pan from the previous frame, estimated from the images, degrees.
    pub estimated_pan_deg: Option<f64>,
    pub noise_fraction: f64,
    pub movers: Vec<ReportMover>,
    /// Frames of evidence in the glass model (0 = pair mode).
    pub model_age: u32,
    /// The models were dropped before this frame, and why.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reset: Option<String>,
}

/// A moving object in a report line: `[x, y, w, h]` in corrected pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct ReportMover {
    pub bbox: [u32; 4],
    pub pixels: u32,
}

impl From<&MoverBox> for ReportMover {
    fn from(m: &MoverBox) -> ReportMover {
        ReportMover {
            bbox: m.bbox,
            pixels: m.pixels,
        }
    }
}

/// The three image names of a frame.
pub fn output_names(stem: &str) -> [String; 3] {
    [
        format!("{stem}.restored.png"),
        format!("{stem}.noise.png"),
        format!("{stem}.moving.png"),
    ]
}

fn report_line(frame: &ManifestFrame, out: &FrameOutput) -> ReportLine {
    let (status, reason) = match out.status {
        FrameStatus::Restored => ("restored", None),
        FrameStatus::PassedThrough(why) => ("passed_through", Some(why.code().to_string())),
    };
    let [restored_file, noise_file, moving_file] = output_names(&frame.stem);
    ReportLine {
        file: frame.file.clone(),
        line: frame.line,
        status: status.into(),
        reason,
        fills_withheld: out.fills_withheld.map(|w| w.code().to_string()),
        restored_file,
        noise_file,
        moving_file,
        estimated_pan_deg: out.estimated_pan_deg,
        noise_fraction: out.noise_fraction,
        movers: out.movers.iter().map(ReportMover::from).collect(),
        model_age: out.model_age,
        reset: out.reset.map(|r| r.code().to_string()),
    }
}

pub fn run(args: ReplayArgs) -> Result<(), Failure> {
    let data = |m: String| Failure::new(Failure::DATA, m);
    let manifest_path = args.dir.join(MANIFEST);
    let text = read_manifest(&manifest_path)?;
    let frames = parse_manifest(&args.dir, &text).map_err(|e| data(e.to_string()))?;
    let at = |f: &ManifestFrame, m: String| {
        data(format!("{} line {}: {m}", manifest_path.display(), f.line))
    };

    // Every frame's size from its header, before decoding anything.
    let mut size = None;
    for f in &frames {
        let dims = image::ImageReader::open(&f.source)
            .and_then(|r| r.with_guessed_format())
            .map_err(|e| at(f, format!("cannot read {}: {e}", f.source.display())))?
            .into_dimensions()
            .map_err(|e| {
                at(
                    f,
                    format!("{} is not a readable image: {e}", f.source.display()),
                )
            })?;
        match size {
            None => size = Some(dims),
            Some(first) if first != dims => {
                return Err(at(
                    f,
                    format!(
                        "frame is {}x{} but the stream's frames are {}x{}: one recording holds one frame size",
                        dims.0, dims.1, first.0, first.1
                    ),
                ));
            }
            Some(_) => {}
        }
    }
    let (width, height) = size.unwrap_or_default();
    let model = args.calibration.camera_model(width, height);
    let params = args.calibration.params();
    let mut restorer = StreamRestorer::new(model, params)
        .map_err(|e| Failure::new(Failure::USAGE, e.to_string()))?;

    let staging = Staging::new(&args.out)?;
    let progress = std::io::stderr().is_terminal();
    let mut report = String::new();
    let mut written = 0usize;
    let mut write = |outs: Vec<FrameOutput>, report: &mut String| -> Result<(), Failure> {
        for out in outs {
            let f = &frames[out.index as usize];
            staging.write_frame(&f.stem, &out)?;
            let line = serde_json::to_string(&report_line(f, &out))
                .map_err(|e| Failure::generic(e.to_string()))?;
            report.push_str(&line);
            report.push('\n');
            written += 1;
        }
        Ok(())
    };
    for (i, f) in frames.iter().enumerate() {
        if progress {
            crate::eval::draw_progress(i, frames.len(), &f.stem);
        }
        let image = crate::restore::read_frame(&f.source).map_err(|e| at(f, e.message))?;
        let outs = restorer
            .push(StreamFrame {
                image: &image,
                position_deg: f.position_deg,
            })
            .map_err(|e| at(f, e.to_string()))?;
        write(outs, &mut report)?;
    }
    write(restorer.flush(), &mut report)?;
    if progress {
        crate::eval::draw_progress(frames.len(), frames.len(), "");
        eprintln!();
    }
    if written != frames.len() {
        return Err(Failure::generic(format!(
            "the restorer gave {written} outputs for {} frames (a bug): nothing written",
            frames.len()
        )));
    }
    staging.write_file(REPORT, report.as_bytes())?;
    let names: Vec<String> = frames
        .iter()
        .flat_map(|f| output_names(&f.stem))
        .chain([REPORT.to_string()])
        .collect();
    staging.publish(&names)?;
    eprintln!(
        "wiperd: replayed {} frames into {}",
        frames.len(),
        args.out.display()
    );
    Ok(())
}

/// Reads `frames.jsonl`, refusing what is too large or not text.
pub fn read_manifest(path: &Path) -> Result<String, Failure> {
    let data = |m: String| Failure::new(Failure::DATA, format!("{}: {m}", path.display()));
    let meta = fs::metadata(path).map_err(|e| data(format!("cannot read the manifest: {e}")))?;
    // 64 KiB a line at most, for at most MAX_FRAMES lines.
    if meta.len() > (MAX_LINE_BYTES * MAX_FRAMES) as u64 {
        return Err(data("too large to be a frame manifest".into()));
    }
    let bytes = fs::read(path).map_err(|e| data(format!("cannot read the manifest: {e}")))?;
    String::from_utf8(bytes)
        .map_err(|_| data("not UTF-8 text: expected one JSON object a line".into()))
}

/// A folder inside OUT that collects the outputs, moved into OUT at the end
/// and removed if anything fails before.
#[derive(Debug)]
struct Staging {
    out: PathBuf,
    dir: PathBuf,
    published: bool,
}

impl Staging {
    fn new(out: &Path) -> Result<Staging, Failure> {
        if out.exists() && !out.is_dir() {
            return Err(io_failure(out, &"exists and is not a directory"));
        }
        fs::create_dir_all(out).map_err(|e| io_failure(out, &e))?;
        let dir = out.join(format!(".replay-staging-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir(&dir).map_err(|e| io_failure(&dir, &e))?;
        Ok(Staging {
            out: out.to_path_buf(),
            dir,
            published: false,
        })
    }

    fn write_frame(&self, stem: &str, o: &FrameOutput) -> Result<(), Failure> {
        let [restored, noise, moving] = output_names(stem);
        let save = |name: &str, r: image::ImageResult<()>| {
            r.map_err(|e| io_failure(&self.dir.join(name), &e))
        };
        save(
            &restored,
            o.restored
                .save_with_format(self.dir.join(&restored), image::ImageFormat::Png),
        )?;
        save(
            &noise,
            o.noise
                .save_with_format(self.dir.join(&noise), image::ImageFormat::Png),
        )?;
        save(
            &moving,
            o.moving
                .save_with_format(self.dir.join(&moving), image::ImageFormat::Png),
        )
    }

    fn write_file(&self, name: &str, bytes: &[u8]) -> Result<(), Failure> {
        let p = self.dir.join(name);
        let mut f = fs::File::create(&p).map_err(|e| io_failure(&p, &e))?;
        f.write_all(bytes)
            .and_then(|()| f.sync_all())
            .map_err(|e| io_failure(&p, &e))
    }

    /// Moves the named files into OUT (the report last, so that a report
    /// never describes images that are not there).
    fn publish(mut self, names: &[String]) -> Result<(), Failure> {
        for name in names {
            let (from, to) = (self.dir.join(name), self.out.join(name));
            fs::rename(&from, &to).map_err(|e| io_failure(&to, &e))?;
        }
        self.published = true;
        let _ = fs::remove_dir(&self.dir);
        Ok(())
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.published {
            let _ = fs::remove_dir_all(&self.dir);
        }
    }
}

fn io_failure(path: &Path, e: &dyn std::fmt::Display) -> Failure {
    Failure::new(Failure::IO, format!("{}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn recording(files: &[&str]) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        for f in files {
            let p = dir.path().join(f);
            fs::create_dir_all(p.parent().unwrap()).unwrap();
            fs::write(p, b"x").unwrap();
        }
        dir
    }

    fn err(dir: &Path, text: &str) -> ManifestError {
        parse_manifest(dir, text).unwrap_err()
    }

    #[test]
    fn a_manifest_lists_frames_in_order_with_raw_files_preferred() {
        let dir = recording(&["000.png", "001.png", "a/002.png", "a/002-raw.png"]);
        let text = "{\"file\": \"000.png\", \"position_deg\": 0.0, \"cycle\": 3}\n\n\
                    {\"file\": \"001.png\", \"position_deg\": 5}\n\
                    {\"file\": \"a/002.png\", \"raw_file\": \"a/002-raw.png\", \"position_deg\": null}\n";
        let frames = parse_manifest(dir.path(), text).unwrap();
        let root = dir.path().canonicalize().unwrap();
        assert_eq!(frames.len(), 3);
        assert_eq!((frames[0].line, frames[1].line, frames[2].line), (1, 3, 4));
        assert_eq!(frames[1].position_deg, Some(5.0));
        assert_eq!(frames[2].position_deg, None);
        assert_eq!(frames[2].source, root.join("a/002-raw.png"));
        assert_eq!(frames[2].stem, "002");
        assert_eq!(frames[0].source, root.join("000.png"));
    }

    #[test]
    fn bad_lines_name_their_line() {
        let dir = recording(&["000.png", "001.png"]);
        let d = dir.path();
        let ok = "{\"file\": \"000.png\", \"position_deg\": 0}\n";
        let cases = [
            ("", 1, "empty"),
            ("\n\n", 1, "empty"),
            (
                "{\"file\": \"missing.png\", \"position_deg\": 0}",
                1,
                "cannot open",
            ),
            ("{\"position_deg\": 0}", 1, "no \"file\""),
            // A recording made with save = "events": a saved frame's line,
            // and an unsaved one's.
            (
                "{\"file\": \"000.png\", \"saved\": \"keyframe\"}",
                1,
                "recorded with output.save = \"events\" (only some frames kept); replay needs every frame",
            ),
            (
                "{\"cycle\": 3, \"position_deg\": 0}",
                1,
                "record with output.save = \"all\"",
            ),
            ("not json", 1, "not a frame record"),
            ("{\"file\": 7}", 1, "must be a file name"),
            (
                "{\"file\": \"000.png\", \"position_deg\": \"5\"}",
                1,
                "number of degrees or null",
            ),
            (
                "{\"file\": \"000.png\", \"position_deg\": 1e400}",
                1,
                "not a frame record",
            ),
            (
                "{\"file\": \"000.png\", \"position_deg\": 400}",
                1,
                "finite angle",
            ),
            (
                "{\"file\": \"../000.png\"}",
                1,
                "leaves the recording directory",
            ),
            (
                "{\"file\": \"/etc/passwd\"}",
                1,
                "leaves the recording directory",
            ),
            (
                "{\"file\": \"000.png\", \"raw_file\": \"a/../../x.png\"}",
                1,
                "leaves the recording directory",
            ),
        ];
        for (text, line, needle) in cases {
            let e = err(d, text);
            assert_eq!(e.line, line, "{text}: {e}");
            assert!(e.to_string().contains(needle), "{text}: {e}");
            assert!(e.to_string().contains("frames.jsonl line"), "{e}");
        }
        // The line number counts from the top, blank lines included.
        let e = err(d, &format!("{ok}\n{{\"file\": \"nope.png\"}}\n"));
        assert_eq!(e.line, 3);
        // Two frames whose outputs would have the same name.
        let e = err(d, &format!("{ok}{ok}"));
        assert!(
            e.to_string().contains("same name as the frame of line 1"),
            "{e}"
        );
    }

    #[cfg(unix)]
    #[test]
    fn a_symbolic_link_out_of_the_recording_is_refused() {
        let outside = recording(&["secret.png"]);
        let dir = recording(&["000.png"]);
        std::os::unix::fs::symlink(
            outside.path().join("secret.png"),
            dir.path().join("link.png"),
        )
        .unwrap();
        std::os::unix::fs::symlink(dir.path().join("000.png"), dir.path().join("inner.png"))
            .unwrap();
        let e = err(dir.path(), "{\"file\": \"link.png\"}");
        assert!(
            e.to_string().contains("symbolic link points outside"),
            "{e}"
        );
        // A link that stays inside is fine.
        let frames = parse_manifest(dir.path(), "{\"file\": \"inner.png\"}").unwrap();
        assert_eq!(
            frames[0].source,
            dir.path().canonicalize().unwrap().join("000.png")
        );
    }
}
