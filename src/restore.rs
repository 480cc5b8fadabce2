//! `wiperd restore`: the pipeline on a recorded pair, from files to files.
//!
//! Everything is checked before anything is written (file headers before
//! decoding, see [`FrameLimits`]), and the outputs are written into a
//! staging directory inside `--out` and moved into place only when all of
//! them exist, so a failure leaves the old outputs, or none, never a mix.

use crate::Failure;
use crate::pipeline::{CameraModel, Params, Pipeline, Restoration, params};
use image::{DynamicImage, ImageDecoder, ImageFormat, ImageReader, RgbImage};
use serde::Serialize;
use std::fs;
use std::io::{Cursor, Read};
use std::path::{Path, PathBuf};

#[derive(Debug, clap::Args)]
pub struct RestoreArgs {
    /// The reference frame (PNG or JPEG), taken before the pan.
    pub reference: PathBuf,
    /// The frame taken after panning by about --pan-deg.
    pub rotated: PathBuf,
    /// Commanded pan angle in degrees; positive = the camera turned left
    /// (counter-clockwise seen from above). Seeds the angle search.
    #[arg(long, allow_negative_numbers = true)]
    pub pan_deg: f64,
    #[command(flatten)]
    pub calibration: CalibrationArgs,
    /// Output directory (created if missing).
    #[arg(long)]
    pub out: PathBuf,
}

/// The camera's calibration and the thresholds: the flags `restore` and
/// `replay` share.
#[derive(Debug, Clone, clap::Args)]
pub struct CalibrationArgs {
    /// Image distance f in pixels (from the camera calibration).
    #[arg(long, allow_negative_numbers = true)]
    pub focal_px: f64,
    /// Radial distortion k1, OpenCV's normalised convention.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub k1: f64,
    /// Correct cos⁴ shading (vignetting).
    #[arg(long)]
    pub shading: bool,
    /// Difference threshold T1 (RGB distance); automatic when not given.
    #[arg(long, allow_negative_numbers = true)]
    pub t1: Option<f32>,
    /// Existence-rate threshold T2 (0–1); automatic when not given.
    #[arg(long, allow_negative_numbers = true)]
    pub t2: Option<f32>,
    /// Half-width of the angle search around the commanded pan, degrees.
    #[arg(long, default_value_t = 1.0)]
    pub search_range_deg: f64,
}

impl CalibrationArgs {
    /// The thresholds and search range, not yet validated.
    pub fn params(&self) -> Params {
        Params {
            t1: self.t1,
            t2: self.t2,
            search_range_deg: self.search_range_deg,
        }
    }

    /// The camera model of frames `width`×`height`, not yet validated.
    pub fn camera_model(&self, width: u32, height: u32) -> CameraModel {
        CameraModel {
            width,
            height,
            focal_px: self.focal_px,
            k1: self.k1,
            shading: self.shading,
        }
    }
}

/// The files `restore` writes.
pub const OUTPUT_FILES: [&str; 6] = [
    "restored_reference.png",
    "restored_rotated.png",
    "noise_reference.png",
    "noise_rotated.png",
    "moving.png",
    "report.json",
];

pub fn run(args: RestoreArgs) -> Result<(), Failure> {
    let usage = |e: params::Invalid| Failure::new(Failure::USAGE, e.for_flag());
    params::check_pan_deg(args.pan_deg).map_err(usage)?;
    let params = args.calibration.params();
    params.validate().map_err(usage)?;

    // Headers first: sizes are checked before anything is decoded.
    let limits = FrameLimits::default();
    let reference = FrameFile::read(&args.reference, &limits)?;
    let rotated = FrameFile::read(&args.rotated, &limits)?;
    if reference.size != rotated.size {
        return Err(Failure::new(
            Failure::DATA,
            format!(
                "{}: image is {}x{} but {} is {}x{}; a pair must have one size",
                args.rotated.display(),
                rotated.size.0,
                rotated.size.1,
                args.reference.display(),
                reference.size.0,
                reference.size.1
            ),
        ));
    }
    let model = args
        .calibration
        .camera_model(reference.size.0, reference.size.1);
    model.validate().map_err(usage)?;
    let (reference, rotated) = (reference.decode()?, rotated.decode()?);

    let mut pipeline =
        Pipeline::new(model, params).map_err(|e| Failure::new(Failure::USAGE, e.to_string()))?;
    let restoration = pipeline
        .restore(&reference, &rotated, args.pan_deg)
        .map_err(|e| Failure::new(Failure::DATA, e.to_string()))?;
    write_outputs(&args.out, &restoration, &Report::new(&args, &restoration))
}

/// The largest frame file accepted, checked from its header before decoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameLimits {
    /// Most bytes the decoded image may take in its own pixel format (a
    /// 16-bit RGBA PNG takes 8 a pixel).
    pub max_decoded_bytes: u64,
    /// Largest file read.
    pub max_file_bytes: u64,
}

impl Default for FrameLimits {
    /// Room for the largest frame ([`params::MAX_PIXELS`]) at 16-bit RGBA.
    fn default() -> Self {
        FrameLimits {
            max_decoded_bytes: params::MAX_PIXELS * 8,
            max_file_bytes: params::MAX_PIXELS * 8,
        }
    }
}

/// A frame file read into memory, its header checked, not yet decoded.
#[derive(Debug)]
pub struct FrameFile {
    path: PathBuf,
    bytes: Vec<u8>,
    limits: FrameLimits,
    /// Width and height from the header.
    pub size: (u32, u32),
}

impl FrameFile {
    /// Reads `path` and checks its header: a PNG or JPEG of a camera
    /// frame's size within `limits`, and for a JPEG, whole.
    pub fn read(path: &Path, limits: &FrameLimits) -> Result<FrameFile, Failure> {
        let data = |m: String| Failure::new(Failure::DATA, format!("{}: {m}", path.display()));
        let file = fs::File::open(path).map_err(|e| data(format!("cannot open: {e}")))?;
        let mut bytes = Vec::new();
        file.take(limits.max_file_bytes + 1)
            .read_to_end(&mut bytes)
            .map_err(|e| data(format!("cannot read: {e}")))?;
        if bytes.len() as u64 > limits.max_file_bytes {
            return Err(data(format!(
                "larger than {} bytes, too large to be a camera frame's file",
                limits.max_file_bytes
            )));
        }
        FrameFile::from_bytes(path, bytes, limits)
    }

    /// [`Self::read`] for a file already in memory; `path` names it.
    pub fn from_bytes(
        path: &Path,
        bytes: Vec<u8>,
        limits: &FrameLimits,
    ) -> Result<FrameFile, Failure> {
        let data = |m: String| Failure::new(Failure::DATA, format!("{}: {m}", path.display()));
        let mut frame = FrameFile {
            path: path.to_path_buf(),
            bytes,
            limits: *limits,
            size: (0, 0),
        };
        let (w, h, decoded, colour) = {
            let decoder = frame.decoder(image::Limits::no_limits()).map_err(data)?;
            let (w, h) = decoder.dimensions();
            (w, h, decoder.total_bytes(), decoder.color_type())
        };
        if let Err(e) = params::check_frame_size(w, h) {
            let which = if w < params::MIN_SIDE || h < params::MIN_SIDE {
                "too small"
            } else {
                "too large"
            };
            return Err(data(format!(
                "image is {w}x{h}, {which} to be a camera frame ({e})"
            )));
        }
        if decoded > limits.max_decoded_bytes {
            return Err(data(format!(
                "image is {w}x{h} of {colour:?}, {decoded} bytes decoded, more than the {} accepted",
                limits.max_decoded_bytes
            )));
        }
        frame.size = (w, h);
        Ok(frame)
    }

    /// The decoder, its header read, with `limits` set (none to read the
    /// header, so that the checks above give their own message).
    fn decoder(&self, limits: image::Limits) -> Result<Box<dyn ImageDecoder + '_>, String> {
        let mut reader = ImageReader::new(Cursor::new(&self.bytes[..]))
            .with_guessed_format()
            .map_err(|e| format!("cannot read: {e}"))?;
        match reader.format() {
            Some(ImageFormat::Png) => {}
            Some(ImageFormat::Jpeg) => check_jpeg_whole(&self.bytes)?,
            _ => return Err("not an image (expected PNG or JPEG)".into()),
        }
        reader.limits(limits);
        let decoder = reader
            .into_decoder()
            .map_err(|e| format!("not a readable image: {e}"))?;
        Ok(Box::new(decoder))
    }

    /// Decodes the frame as RGB8.
    pub fn decode(self) -> Result<RgbImage, Failure> {
        let data = |m: String| Failure::new(Failure::DATA, format!("{}: {m}", self.path.display()));
        // The checked header bounds the image; the decoder's own buffers
        // are bounded too, with room for its working rows and tables.
        let mut limits = image::Limits::default();
        limits.max_image_width = Some(params::MAX_SIDE);
        limits.max_image_height = Some(params::MAX_SIDE);
        limits.max_alloc = Some(2 * self.limits.max_decoded_bytes);
        let decoder = self.decoder(limits).map_err(data)?;
        let img = DynamicImage::from_decoder(decoder)
            .map_err(|e| data(format!("not a readable image: {e}")))?;
        Ok(img.to_rgb8())
    }
}

/// Reads an image file as RGB8, refusing anything that is not a whole
/// camera frame within the default [`FrameLimits`].
pub fn read_frame(path: &Path) -> Result<RgbImage, Failure> {
    FrameFile::read(path, &FrameLimits::default())?.decode()
}

/// Refuses a JPEG that ends before its end-of-image marker. The decoder
/// accepts a file cut inside (or right after the header of) its scan and
/// fills the missing blocks with grey, so the cut is found here, by walking
/// the marker segments (ITU T.81 B.1) to the EOI that ends the last scan.
pub fn check_jpeg_whole(bytes: &[u8]) -> Result<(), String> {
    const TRUNCATED: &str = "truncated JPEG: the file ends before its end-of-image marker (copied or written only in part?)";
    if !bytes.starts_with(&[0xFF, 0xD8]) {
        return Err("not a JPEG (no start-of-image marker)".into());
    }
    let mut i = 2;
    loop {
        // Fill bytes (0xFF) may precede a marker.
        while bytes.get(i) == Some(&0xFF) && bytes.get(i + 1) == Some(&0xFF) {
            i += 1;
        }
        let marker = match bytes.get(i..i + 2) {
            Some([0xFF, m]) => *m,
            Some(_) => return Err("corrupt JPEG: a marker was expected between segments".into()),
            None => return Err(TRUNCATED.into()),
        };
        match marker {
            0xD9 => return Ok(()),
            // Markers without a length: TEM, RST0–7.
            0x01 | 0xD0..=0xD7 => i += 2,
            _ => {
                let length = match bytes.get(i + 2..i + 4) {
                    Some(&[hi, lo]) => u16::from_be_bytes([hi, lo]) as usize,
                    _ => return Err(TRUNCATED.into()),
                };
                if length < 2 || i + 2 + length > bytes.len() {
                    return Err(TRUNCATED.into());
                }
                i += 2 + length;
                if marker == 0xDA {
                    // Entropy-coded data: 0xFF is followed by a stuffed 0x00
                    // or a restart marker inside it; anything else ends it.
                    let scan = &bytes[i..];
                    let end = scan
                        .windows(2)
                        .position(|p| p[0] == 0xFF && !matches!(p[1], 0x00 | 0xFF | 0xD0..=0xD7))
                        .ok_or(TRUNCATED)?;
                    i += end;
                }
            }
        }
    }
}

/// `report.json`.
#[derive(Debug, Serialize)]
pub struct Report<'a> {
    pub pan_deg: f64,
    pub commanded_pan_deg: f64,
    pub focal_px: f64,
    pub k1: f64,
    pub shading: bool,
    pub thresholds: crate::pipeline::Thresholds,
    pub noise_fraction: f64,
    pub regions: &'a [crate::pipeline::Region],
    pub timings_ms: crate::pipeline::StageTimings,
}

impl<'a> Report<'a> {
    fn new(args: &RestoreArgs, r: &'a Restoration) -> Self {
        let noisy = r
            .noise_reference
            .as_raw()
            .iter()
            .filter(|&&v| v != 0)
            .count();
        Report {
            pan_deg: r.pan_deg,
            commanded_pan_deg: args.pan_deg,
            focal_px: args.calibration.focal_px,
            k1: args.calibration.k1,
            shading: args.calibration.shading,
            thresholds: r.thresholds,
            noise_fraction: noisy as f64 / r.noise_reference.as_raw().len() as f64,
            regions: &r.regions,
            timings_ms: r.timings,
        }
    }
}

/// Writes the outputs into `out` all or nothing: every file is first
/// written into a staging directory inside `out` (so only `out` itself needs
/// to be writable, and a long `out` name stays a valid name), then the old
/// outputs are moved aside into another one and the new moved in. A failure
/// at any step puts the old outputs back.
fn write_outputs(out: &Path, r: &Restoration, report: &Report<'_>) -> Result<(), Failure> {
    let io = |what: &Path, e: &dyn std::fmt::Display| {
        Failure::new(Failure::IO, format!("{}: {e}", what.display()))
    };
    if out.exists() && !out.is_dir() {
        return Err(io(out, &"exists and is not a directory"));
    }
    // Something other than a file where an output goes would be replaced
    // (a directory) or written through (a link): refuse before writing.
    for file in OUTPUT_FILES {
        let p = out.join(file);
        if let Ok(meta) = fs::symlink_metadata(&p)
            && !meta.is_file()
        {
            return Err(io(&p, &"exists and is not a file; move it away"));
        }
    }
    let created = !out.exists();
    fs::create_dir_all(out).map_err(|e| io(out, &e))?;
    let pid = std::process::id();
    let staging = out.join(format!(".wiperd-new-{pid}"));
    let previous = out.join(format!(".wiperd-old-{pid}"));
    let result = (|| {
        fs::create_dir(&staging).map_err(|e| io(&staging, &e))?;
        let save = |file: &str, img: &dyn Fn(&Path) -> image::ImageResult<()>| {
            let p = staging.join(file);
            img(&p).map_err(|e| io(&p, &e))
        };
        save(OUTPUT_FILES[0], &|p| r.restored_reference.save(p))?;
        save(OUTPUT_FILES[1], &|p| r.restored_rotated.save(p))?;
        save(OUTPUT_FILES[2], &|p| r.noise_reference.save(p))?;
        save(OUTPUT_FILES[3], &|p| r.noise_rotated.save(p))?;
        save(OUTPUT_FILES[4], &|p| r.moving.save(p))?;
        let json = serde_json::to_string_pretty(report).map_err(|e| io(out, &e))?;
        let p = staging.join(OUTPUT_FILES[5]);
        fs::write(&p, json + "\n").map_err(|e| io(&p, &e))?;
        fs::create_dir(&previous).map_err(|e| io(&previous, &e))?;
        swap_in(out, &staging, &previous).map_err(|(p, e)| io(&p, &e))
    })();
    let _ = fs::remove_dir_all(&staging);
    let _ = fs::remove_dir_all(&previous);
    if result.is_err() && created {
        let _ = fs::remove_dir(out);
    }
    result
}

/// Moves the old outputs from `out` into `previous`, then the new ones from
/// `staging` into `out`; on a failure, undoes what was moved so that `out`
/// holds the old outputs again.
fn swap_in(out: &Path, staging: &Path, previous: &Path) -> Result<(), (PathBuf, std::io::Error)> {
    let mut moved_aside = Vec::new();
    let mut moved_in = Vec::new();
    let outcome = (|| {
        for file in OUTPUT_FILES {
            let old = out.join(file);
            if fs::symlink_metadata(&old).is_ok() {
                fs::rename(&old, previous.join(file)).map_err(|e| (old, e))?;
                moved_aside.push(file);
            }
        }
        for file in OUTPUT_FILES {
            let new = out.join(file);
            fs::rename(staging.join(file), &new).map_err(|e| (new, e))?;
            moved_in.push(file);
        }
        Ok(())
    })();
    if outcome.is_err() {
        for file in moved_in {
            let _ = fs::rename(out.join(file), staging.join(file));
        }
        for file in moved_aside {
            let _ = fs::rename(previous.join(file), out.join(file));
        }
    }
    outcome
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn frame_bytes(format: ImageFormat) -> (RgbImage, Vec<u8>) {
        let img = RgbImage::from_fn(48, 32, |x, y| {
            image::Rgb([(x * 5) as u8, (y * 7) as u8, ((x * y) % 251) as u8])
        });
        let mut bytes = Vec::new();
        img.write_to(&mut Cursor::new(&mut bytes), format).unwrap();
        (img, bytes)
    }

    /// Decodes in memory, as `restore` does a file.
    fn decode(bytes: &[u8]) -> Result<RgbImage, Failure> {
        let path = Path::new("probe.img");
        FrameFile::from_bytes(path, bytes.to_vec(), &FrameLimits::default())?.decode()
    }

    /// A refusal is one line naming the file, with a data-error exit code.
    fn clear(e: &Failure) -> bool {
        e.code == Failure::DATA && e.message.starts_with("probe.img: ") && !e.message.contains('\n')
    }

    #[test]
    fn whole_frames_decode() {
        for format in [ImageFormat::Png, ImageFormat::Jpeg] {
            let (img, bytes) = frame_bytes(format);
            let got = decode(&bytes).unwrap();
            assert_eq!(got.dimensions(), img.dimensions());
            if format == ImageFormat::Png {
                assert!(got == img);
            }
        }
    }

    #[test]
    fn the_marker_walk_finds_the_end_of_a_jpeg_and_nothing_else() {
        let (_, bytes) = frame_bytes(ImageFormat::Jpeg);
        assert_eq!(check_jpeg_whole(&bytes), Ok(()));
        // Data after the end-of-image marker is not a cut.
        let mut padded = bytes.clone();
        padded.extend_from_slice(b"trailing");
        assert_eq!(check_jpeg_whole(&padded), Ok(()));
        for cut in [2, 4, 20, bytes.len() / 2, bytes.len() - 1] {
            let e = check_jpeg_whole(&bytes[..cut]).unwrap_err();
            assert!(e.starts_with("truncated JPEG"), "{cut}: {e}");
        }
    }

    proptest! {
        /// Any bytes at all: a clear refusal or a frame, never a panic.
        #[test]
        fn random_bytes_are_refused_clearly(
            head in prop_oneof![
                Just(b"\x89PNG\r\n\x1a\n".to_vec()),
                Just(vec![0xFF, 0xD8, 0xFF]),
                Just(Vec::new()),
            ],
            tail in prop::collection::vec(any::<u8>(), 0..600),
        ) {
            let bytes = [head, tail].concat();
            if let Err(e) = decode(&bytes) {
                prop_assert!(clear(&e), "{e:?}");
            }
        }

        /// Every cut of a JPEG before its end is refused; a cut PNG is
        /// refused or, where the cut lost nothing of the pixels, decodes to
        /// exactly them: never a frame with made-up pixels.
        #[test]
        fn truncated_frames_are_refused(cut in 0.0f64..1.0, png in any::<bool>()) {
            let format = if png { ImageFormat::Png } else { ImageFormat::Jpeg };
            let (img, bytes) = frame_bytes(format);
            let end = (cut * bytes.len() as f64) as usize;
            match decode(&bytes[..end]) {
                Err(e) => prop_assert!(clear(&e), "{e:?}"),
                Ok(got) => prop_assert!(png && got == img, "a cut at {end} of {} decoded", bytes.len()),
            }
        }

        /// A byte changed anywhere: refused clearly, or decoded at the
        /// header's size.
        #[test]
        fn corrupted_frames_never_panic(at in 0.0f64..1.0, byte in any::<u8>(), png in any::<bool>()) {
            let format = if png { ImageFormat::Png } else { ImageFormat::Jpeg };
            let (_, mut bytes) = frame_bytes(format);
            let i = ((at * bytes.len() as f64) as usize).min(bytes.len() - 1);
            bytes[i] = byte;
            match decode(&bytes) {
                Err(e) => prop_assert!(clear(&e), "{e:?}"),
                Ok(got) => prop_assert!(got.width() >= params::MIN_SIDE && got.height() >= params::MIN_SIDE),
            }
        }
    }
}
