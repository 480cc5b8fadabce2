//! `wiperd simulate-sequence`: one sequence of the suite written as a
//! recording that `wiperd replay` reads, with its ground truth beside it.

use super::{io_failure, shell_quote, temp_sibling};
use crate::Failure;
use crate::replay::MANIFEST;
use serde::Serialize;
use std::fs;
use std::path::{Path, PathBuf};
use wiperd_hal::sim::sequence::Sequence;

#[derive(Debug, clap::Args)]
pub struct SimulateSequenceArgs {
    /// Output directory; must not exist or be empty.
    #[arg(long)]
    pub out: PathBuf,
    /// Which sequence of `wiperd eval --sequences`: slow-walker,
    /// moves-with-pan, drop-lands, flicker, pan-error, faint-drops-dark, lens.
    #[arg(long, default_value = "slow-walker")]
    pub sequence: String,
    /// Number of frames (2 to 1000).
    #[arg(long, default_value_t = 12)]
    pub frames: u32,
    /// Frame size and focal length other than the suite's 640x480, f 560
    /// (scripted walkers keep their pixel paths).
    #[arg(long)]
    pub width: Option<u32>,
    #[arg(long)]
    pub height: Option<u32>,
    #[arg(long)]
    pub focal_px: Option<f64>,
    /// Lens distortion k1 other than the sequence's (OpenCV's convention).
    #[arg(long, allow_negative_numbers = true)]
    pub k1: Option<f64>,
    /// Positions to cycle through instead of the alternation, degrees,
    /// e.g. `0,3,-3,6,-6,10,-10` (a calibration recording).
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    pub positions: Vec<f64>,
    /// The pan unit's repeatability, degrees: each true pan is the
    /// commanded one within ± this (0 to 2).
    #[arg(long)]
    pub pan_error_deg: Option<f64>,
}

/// One line of the written `frames.jsonl`.
#[derive(Debug, Serialize)]
struct ManifestLine<'a> {
    file: &'a str,
    position_deg: f64,
}

/// `truth.json`: what was filmed, per frame.
#[derive(Debug, Serialize)]
struct SequenceTruth<'a> {
    sequence: &'a str,
    focal_px: f64,
    k1: f64,
    shading: bool,
    /// How the truth images in truth/ are defined.
    masks: &'static str,
    frames: Vec<FrameTruth>,
    replay_command: String,
}

#[derive(Debug, Serialize)]
struct FrameTruth {
    file: String,
    commanded_deg: f64,
    true_pan_deg: f64,
    time_s: f64,
    gain: f32,
}

pub fn run(args: SimulateSequenceArgs) -> Result<(), Failure> {
    let usage = |m: String| Failure::new(Failure::USAGE, m);
    let suite = super::sequences::suite(false);
    let names: Vec<&str> = suite.iter().map(|s| s.name.as_str()).collect();
    let mut spec = suite
        .iter()
        .find(|s| s.name == args.sequence)
        .cloned()
        .ok_or_else(|| {
            usage(format!(
                "--sequence {:?} is not in the suite: use one of {}",
                args.sequence,
                names.join(", ")
            ))
        })?;
    spec.frames = args.frames;
    spec.scene.width = args.width.unwrap_or(spec.scene.width);
    spec.scene.height = args.height.unwrap_or(spec.scene.height);
    spec.scene.focal_px = args.focal_px.unwrap_or(spec.scene.focal_px);
    spec.scene.k1 = args.k1.unwrap_or(spec.scene.k1);
    spec.positions = args.positions.clone();
    spec.pan_error_deg = args.pan_error_deg.unwrap_or(spec.pan_error_deg);
    if let Some(d) = &mut spec.late_drop {
        d.frame = d.frame.min(args.frames / 2);
        d.x = d.x.min(spec.scene.width as f64 - 20.0);
        d.y = d.y.min(spec.scene.height as f64 - 20.0);
    }
    let seq = Sequence::new(spec.clone()).map_err(|e| usage(e.to_string()))?;
    let out = &args.out;
    super::require_new_or_empty(out)?;
    let replay_command = format!(
        "wiperd replay {} --focal-px {} --k1 {}{} --out {}",
        shell_quote(out),
        spec.scene.focal_px,
        spec.scene.k1,
        if spec.scene.shading { " --shading" } else { "" },
        shell_quote(&out.join("replayed")),
    );
    let tmp = temp_sibling(out);
    let _ = fs::remove_dir_all(&tmp);
    let write_all = || -> Result<Vec<FrameTruth>, Failure> {
        fs::create_dir_all(tmp.join("truth")).map_err(|e| io_failure("create", &tmp, e))?;
        let save = |name: String, r: &dyn Fn(&Path) -> image::ImageResult<()>| {
            let p = tmp.join(name);
            r(&p).map_err(|e| io_failure("write", &p, e))
        };
        let mut manifest = String::new();
        let mut truth = Vec::new();
        for k in 0..seq.len() {
            let f = seq.frame(k);
            let file = format!("{k:03}.png");
            save(file.clone(), &|p| f.frame.image.save(p))?;
            save(format!("truth/{k:03}.clean.png"), &|p| {
                f.frame.truth.clean.save(p)
            })?;
            save(format!("truth/{k:03}.noise.png"), &|p| {
                f.frame.truth.noise.save(p)
            })?;
            save(format!("truth/{k:03}.moving.png"), &|p| {
                f.frame.truth.moving.save(p)
            })?;
            let line = ManifestLine {
                file: &file,
                position_deg: f.commanded_deg,
            };
            manifest +=
                &serde_json::to_string(&line).map_err(|e| Failure::generic(e.to_string()))?;
            manifest.push('\n');
            truth.push(FrameTruth {
                file,
                commanded_deg: f.commanded_deg,
                true_pan_deg: f.frame.truth.pan_deg,
                time_s: f.time_s,
                gain: f.gain,
            });
        }
        let p = tmp.join(MANIFEST);
        fs::write(&p, manifest).map_err(|e| io_failure("write", &p, e))?;
        Ok(truth)
    };
    let finish = |frames: Vec<FrameTruth>| -> Result<(), Failure> {
        let truth = SequenceTruth {
            sequence: &spec.name,
            focal_px: spec.scene.focal_px,
            k1: spec.scene.k1,
            shading: spec.scene.shading,
            masks: "255 = set; ideal (undistorted) pixels, each frame in its own; noise where drop/mud opacity >= 0.5; \
                    moving where walker coverage >= 0.5; clean: no lens, glass noise or sensor noise, the frame's gain applied",
            frames,
            replay_command: replay_command.clone(),
        };
        let json =
            serde_json::to_string_pretty(&truth).map_err(|e| Failure::generic(e.to_string()))?;
        let p = tmp.join("truth.json");
        fs::write(&p, json + "\n").map_err(|e| io_failure("write", &p, e))?;
        if out.exists() {
            fs::remove_dir(out).map_err(|e| io_failure("replace", out, e))?;
        }
        fs::rename(&tmp, out).map_err(|e| io_failure("create", out, e))
    };
    write_all().and_then(finish).inspect_err(|_| {
        let _ = fs::remove_dir_all(&tmp);
    })?;
    let positions = if spec.positions.is_empty() {
        format!("alternating 0° and {}°", spec.pan_deg)
    } else {
        let list: Vec<String> = spec.positions.iter().map(|p| format!("{p}°")).collect();
        format!("at {} in turn", list.join(", "))
    };
    println!(
        "wrote {} ({} frames of {}, {positions})\ntry: {replay_command}",
        out.display(),
        seq.len(),
        spec.name,
    );
    Ok(())
}
