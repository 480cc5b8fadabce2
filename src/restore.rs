//! `wiperd restore`: the pipeline on a recorded pair, from files to files.
//!
//! Everything is checked before anything is written, and the outputs are
//! written into a temporary directory beside `--out` and moved into place only
//! when all of them exist, so a failure leaves no partial output.

use crate::Failure;
use crate::pipeline::{CameraModel, MAX_SIDE, Params, Pipeline, Restoration};
use image::{ImageReader, RgbImage};
use serde::Serialize;
use std::fs;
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
    /// Half-width of the angle search around --pan-deg, degrees.
    #[arg(long, default_value_t = 1.0)]
    pub search_range_deg: f64,
    /// Output directory (created if missing).
    #[arg(long)]
    pub out: PathBuf,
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
    let usage = |m: String| Failure::new(Failure::USAGE, m);
    if !(args.focal_px.is_finite() && args.focal_px > 0.0) {
        return Err(usage(format!(
            "--focal-px must be a positive number of pixels, got {}",
            args.focal_px
        )));
    }
    if !(args.pan_deg.is_finite() && args.pan_deg.abs() < 45.0) {
        return Err(usage(format!(
            "--pan-deg must be a finite angle below 45 degrees, got {}",
            args.pan_deg
        )));
    }
    if !args.k1.is_finite() {
        return Err(usage(format!(
            "--k1 must be a finite number, got {}",
            args.k1
        )));
    }
    if let Some(t) = args.t1
        && !(t.is_finite() && t > 0.0)
    {
        return Err(usage(format!("--t1 must be a positive number, got {t}")));
    }
    if let Some(t) = args.t2
        && !(t.is_finite() && t > 0.0 && t <= 1.0)
    {
        return Err(usage(format!("--t2 must be a number in (0, 1], got {t}")));
    }
    if !(args.search_range_deg.is_finite()
        && args.search_range_deg > 0.0
        && args.search_range_deg <= 10.0)
    {
        return Err(usage(format!(
            "--search-range-deg must be in (0, 10], got {}",
            args.search_range_deg
        )));
    }

    let reference = read_frame(&args.reference)?;
    let rotated = read_frame(&args.rotated)?;
    if reference.dimensions() != rotated.dimensions() {
        return Err(Failure::new(
            Failure::DATA,
            format!(
                "{}: image is {}x{} but {} is {}x{}; a pair must have one size",
                args.rotated.display(),
                rotated.width(),
                rotated.height(),
                args.reference.display(),
                reference.width(),
                reference.height()
            ),
        ));
    }

    let model = CameraModel {
        width: reference.width(),
        height: reference.height(),
        focal_px: args.focal_px,
        k1: args.k1,
        shading: args.shading,
    };
    let params = Params {
        t1: args.t1,
        t2: args.t2,
        search_range_deg: args.search_range_deg,
    };
    let mut pipeline =
        Pipeline::new(model, params).map_err(|e| Failure::new(Failure::USAGE, e.to_string()))?;
    let restoration = pipeline
        .restore(&reference, &rotated, args.pan_deg)
        .map_err(|e| Failure::new(Failure::DATA, e.to_string()))?;
    write_outputs(&args.out, &restoration, &Report::new(&args, &restoration))
}

/// Reads an image file as RGB8, refusing anything that is not a camera frame.
pub fn read_frame(path: &Path) -> Result<RgbImage, Failure> {
    let data = |m: String| Failure::new(Failure::DATA, format!("{}: {m}", path.display()));
    let open = || {
        ImageReader::open(path)
            .map_err(|e| data(format!("cannot open: {e}")))?
            .with_guessed_format()
            .map_err(|e| data(format!("cannot read: {e}")))
    };
    let reader = open()?;
    if reader.format().is_none() {
        return Err(data("not an image (expected PNG or JPEG)".into()));
    }
    let (w, h) = reader
        .into_dimensions()
        .map_err(|e| data(format!("not a readable image: {e}")))?;
    if w > MAX_SIDE || h > MAX_SIDE {
        return Err(data(format!(
            "image is {w}x{h}, too large to be a camera frame (at most {MAX_SIDE}x{MAX_SIDE})"
        )));
    }
    if w < 16 || h < 16 {
        return Err(data(format!(
            "image is {w}x{h}, too small to be a camera frame (at least 16x16)"
        )));
    }
    let img = open()?
        .decode()
        .map_err(|e| data(format!("not a readable image: {e}")))?;
    Ok(img.to_rgb8())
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
            focal_px: args.focal_px,
            k1: args.k1,
            shading: args.shading,
            thresholds: r.thresholds,
            noise_fraction: noisy as f64 / r.noise_reference.as_raw().len() as f64,
            regions: &r.regions,
            timings_ms: r.timings,
        }
    }
}

fn write_outputs(out: &Path, r: &Restoration, report: &Report<'_>) -> Result<(), Failure> {
    let io = |what: &Path, e: &dyn std::fmt::Display| {
        Failure::new(Failure::IO, format!("{}: {e}", what.display()))
    };
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    if out.exists() && !out.is_dir() {
        return Err(io(out, &"exists and is not a directory"));
    }
    fs::create_dir_all(&parent).map_err(|e| io(&parent, &e))?;
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    let staging = parent.join(format!(".{name}.wiperd-tmp-{}", std::process::id()));
    let result = (|| {
        fs::create_dir_all(&staging).map_err(|e| io(&staging, &e))?;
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
        if !out.exists() {
            // One rename publishes the whole set.
            return fs::rename(&staging, out).map_err(|e| io(out, &e));
        }
        for file in OUTPUT_FILES {
            fs::rename(staging.join(file), out.join(file)).map_err(|e| io(&out.join(file), &e))?;
        }
        Ok(())
    })();
    let _ = fs::remove_dir_all(&staging);
    result
}
