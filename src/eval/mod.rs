//! `wiperd eval` and `wiperd simulate-pair`: restoration quality against the
//! simulator's ground truth.
//!
//! - [`metrics`]: IoU, precision/recall, PSNR over a mask, eq. 5–6 masks.
//! - [`suite`]: the simulated pairs and how a restoration is scored.
//! - [`sequences`]: the simulated streams of `eval --sequences` and their scores.
//! - [`sheet`]: one pair's (or sequence's) inputs, truth and outputs as one PNG.

pub mod metrics;
pub mod sequences;
pub mod sheet;
pub mod simulate_sequence;
pub mod suite;

use crate::Failure;
use serde::Serialize;
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;
use suite::{PairResult, PairSpec, Summary};
use wiperd_hal::sim::scene::{Photo, SceneConfig};

#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// One photo only (8 pairs instead of 24).
    #[arg(long)]
    pub quick: bool,
    /// Print machine-readable results (JSON) instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Run the sequence suite instead: streams of frames alternating
    /// between two positions, restored frame by frame (issue 13).
    #[arg(long)]
    pub sequences: bool,
    /// Write a contact sheet of this pair (index in the suite, from 0):
    /// raw reference, raw rotated, truth noise, found noise, found moving,
    /// restored reference, restored rotated, truth clean reference. With
    /// --sequences, of this sequence: four frames from the fifth, each raw,
    /// restored, glass noise and moving objects.
    #[arg(long, value_name = "INDEX", requires = "sheet_out")]
    pub sheet: Option<usize>,
    /// Where to write the contact sheet (PNG).
    #[arg(long, value_name = "FILE.png", requires = "sheet")]
    pub sheet_out: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
pub struct SimulatePairArgs {
    /// Seed of the scene (drops, mud, walker, pan error, sensor noise).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output directory; must not exist or be empty.
    #[arg(long)]
    pub out: PathBuf,
    /// Scene photo: china, rocket or fallen-leaf.
    #[arg(long, default_value = "china")]
    pub photo: Photo,
    /// Commanded pan of the second frame, degrees (positive: camera turns left).
    #[arg(long, default_value_t = 5.0, allow_negative_numbers = true)]
    pub pan_deg: f64,
    /// Water drops on the glass.
    #[arg(long, default_value_t = 6)]
    pub drops: u32,
    /// Mud blobs on the glass.
    #[arg(long, default_value_t = 4)]
    pub mud: u32,
    /// People walking through the scene.
    #[arg(long, default_value_t = 1)]
    pub walkers: u32,
    /// Lens distortion k1 (OpenCV convention).
    #[arg(long, default_value_t = -0.06, allow_negative_numbers = true)]
    pub k1: f64,
    /// Leave out cos⁴ shading.
    #[arg(long)]
    pub no_shading: bool,
    /// Brightness gain of the second frame relative to the first.
    #[arg(long, default_value_t = 1.0)]
    pub gain: f32,
    /// Sensor noise standard deviation, grey levels.
    #[arg(long, default_value_t = 1.5)]
    pub sigma: f32,
    /// Image distance f, pixels.
    #[arg(long, default_value_t = 560.0)]
    pub focal_px: f64,
    #[arg(long, default_value_t = 640)]
    pub width: u32,
    #[arg(long, default_value_t = 480)]
    pub height: u32,
}

/// Everything `wiperd eval --json` prints.
#[derive(Debug, Serialize)]
struct EvalReport<'a> {
    pairs: &'a [PairResult],
    failures: &'a [(String, String)],
    summary: &'a Summary,
    seconds: f64,
}

/// `--sheet i` names one of the suite's `count` items (a `what`).
fn check_sheet(sheet: Option<usize>, count: usize, what: &str) -> Result<(), Failure> {
    match sheet {
        Some(i) if i >= count => Err(Failure::new(
            Failure::USAGE,
            format!(
                "--sheet {i} is not a {what}: the suite has {what}s 0 to {}",
                count.saturating_sub(1)
            ),
        )),
        _ => Ok(()),
    }
}

pub fn run_eval(args: EvalArgs) -> Result<(), Failure> {
    if args.sequences {
        return run_sequence_eval(args);
    }
    let specs = suite::suite(args.quick);
    check_sheet(args.sheet, specs.len(), "pair")?;
    let started = Instant::now();
    let progress = std::io::stderr().is_terminal();
    let mut results = Vec::with_capacity(specs.len());
    let mut failures = Vec::new();
    let mut sheet = None;
    for (i, spec) in specs.iter().enumerate() {
        if progress {
            draw_progress(i, specs.len(), &spec.name);
        }
        match suite::evaluate(spec) {
            Ok((result, evaluated)) => {
                results.push(result);
                if args.sheet == Some(i) {
                    sheet = Some(sheet::contact_sheet(&evaluated));
                }
            }
            Err(e) => failures.push((spec.name.clone(), e.to_string())),
        }
    }
    if progress {
        draw_progress(specs.len(), specs.len(), "");
        eprintln!();
    }
    let seconds = started.elapsed().as_secs_f64();
    let summary = Summary::new(&results);
    if args.json {
        let report = EvalReport {
            pairs: &results,
            failures: &failures,
            summary: &summary,
            seconds,
        };
        let text =
            serde_json::to_string_pretty(&report).map_err(|e| Failure::generic(e.to_string()))?;
        println!("{text}");
    } else {
        print!("{}", table(&results, &failures, &summary, seconds));
    }
    if let (Some(img), Some(path)) = (sheet, &args.sheet_out) {
        write_png_atomically(&img, path)?;
        eprintln!(
            "wiperd: contact sheet written to {} (panels: {})",
            path.display(),
            sheet::PANELS.join(", ")
        );
    }
    if !failures.is_empty() {
        return Err(Failure::generic(format!(
            "{} of {} pairs failed to restore (see above)",
            failures.len(),
            specs.len()
        )));
    }
    Ok(())
}

/// A one-line progress bar on stderr (call only when it is a terminal).
pub(crate) fn draw_progress(done: usize, total: usize, name: &str) {
    const WIDTH: usize = 30;
    let filled = WIDTH * done / total.max(1);
    let mut err = std::io::stderr().lock();
    let _ = write!(
        err,
        "\r[{}{}] {done}/{total} {name:<24}",
        "#".repeat(filled),
        " ".repeat(WIDTH - filled)
    );
    let _ = err.flush();
}

fn opt(v: Option<f64>, decimals: usize) -> String {
    v.map_or_else(|| "-".to_string(), |v| format!("{v:.decimals$}"))
}

/// The human-readable table: one row per pair, then medians and targets.
pub fn table(
    results: &[PairResult],
    failures: &[(String, String)],
    summary: &Summary,
    seconds: f64,
) -> String {
    let mut s = String::new();
    s += &format!(
        "{:<24} {:>6} {:>7} {:>5} {:>5} {:>5} {:>6} {:>6} {:>6} {:>13} {:>13} {:>6}\n",
        "pair",
        "cmd°",
        "err°",
        "IoU",
        "prec",
        "rec",
        "mvRec",
        "mvPrec",
        "n→mv",
        "noisePSNR dB",
        "viewPSNR dB",
        "ms"
    );
    for r in results {
        let psnr = |a: Option<f64>, b: Option<f64>| format!("{}→{}", opt(a, 1), opt(b, 1));
        s += &format!(
            "{:<24} {:>6.2} {:>7.3} {:>5} {:>5} {:>5} {:>6} {:>6} {:>6} {:>13} {:>13} {:>6.0}\n",
            r.name,
            r.commanded_deg,
            r.angle_error_deg,
            opt(r.noise_iou, 2),
            opt(r.noise_precision, 2),
            opt(r.noise_recall, 2),
            opt(r.moving_recall, 2),
            opt(r.moving_precision, 2),
            opt(r.noise_called_moving, 3),
            psnr(r.noise_psnr_input_db, r.noise_psnr_restored_db),
            psnr(r.common_psnr_input_db, r.common_psnr_restored_db),
            r.ms
        );
    }
    for (name, e) in failures {
        s += &format!("{name:<24} FAILED: {e}\n");
    }
    s += &format!(
        "\nmedians over {} pairs ({seconds:.1} s): angle error {}° (max {}°), noise IoU {} precision {} recall {}, \
         moving recall {} precision {}, noise called moving {}, noise PSNR gain {} dB, common-view PSNR gain {} dB, {} ms/pair\n",
        summary.pairs,
        opt(summary.angle_error_deg_median, 3),
        opt(summary.angle_error_deg_max, 3),
        opt(summary.noise_iou_median, 2),
        opt(summary.noise_precision_median, 2),
        opt(summary.noise_recall_median, 2),
        opt(summary.moving_recall_median, 2),
        opt(summary.moving_precision_median, 2),
        opt(summary.noise_called_moving_median, 3),
        opt(summary.noise_psnr_gain_db_median, 1),
        opt(summary.common_psnr_gain_db_median, 2),
        opt(summary.ms_median, 0),
    );
    s += "\ntargets (issue 4):\n";
    for t in &summary.targets {
        s += &format!(
            "  {:<36} {:>8}  goal {:<7} {}\n",
            t.metric,
            opt(t.value, 3),
            t.goal,
            if t.met { "met" } else { "MISSED" }
        );
    }
    s += &format!(
        "\nperson erased (issue 13: the largest fraction of a person's pixels made wrong, either frame): {}{}  goal <= 0.02 {}\n",
        opt(summary.person_erased_max, 3),
        summary
            .person_erased_worst_pair
            .as_ref()
            .map_or(String::new(), |p| format!(" ({p})")),
        if summary.person_erased_max.is_none_or(|v| v <= 0.02) {
            "met"
        } else {
            "MISSED"
        }
    );
    s
}

fn io_failure(what: &str, path: &Path, e: impl std::fmt::Display) -> Failure {
    Failure::new(
        Failure::IO,
        format!("cannot {what} {}: {e}", path.display()),
    )
}

/// Writes a PNG to a temporary name beside `path`, then renames it.
fn write_png_atomically(img: &image::RgbImage, path: &Path) -> Result<(), Failure> {
    let tmp = temp_sibling(path);
    img.save_with_format(&tmp, image::ImageFormat::Png)
        .map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            io_failure("write", path, e)
        })?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io_failure("write", path, e)
    })
}

fn temp_sibling(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

/// `truth.json` of a simulated pair.
#[derive(Debug, Serialize)]
struct PairTruth {
    photo: Photo,
    seed: u64,
    width: u32,
    height: u32,
    focal_px: f64,
    k1: f64,
    shading: bool,
    commanded_pan_deg: f64,
    true_pan_deg: f64,
    rotated_gain: f32,
    rotated_time_s: f64,
    drops: u32,
    mud: u32,
    walkers: u32,
    noise_sigma: f32,
    /// How the masks are defined.
    masks: &'static str,
    restore_command: String,
}

/// The files `simulate-pair` writes.
pub const PAIR_FILES: [&str; 8] = [
    "reference.png",
    "rotated.png",
    "clean_reference.png",
    "clean_rotated.png",
    "noise.png",
    "moving_reference.png",
    "moving_rotated.png",
    "truth.json",
];

/// A `--out` that a simulate command may fill: missing or an empty directory.
fn require_new_or_empty(out: &Path) -> Result<(), Failure> {
    if out.exists() {
        let empty = std::fs::read_dir(out)
            .map_err(|e| io_failure("read", out, e))?
            .next()
            .is_none();
        if !empty {
            return Err(Failure::new(
                Failure::USAGE,
                format!(
                    "{} exists and is not empty: choose a new --out or remove it",
                    out.display()
                ),
            ));
        }
    }
    Ok(())
}

fn shell_quote(p: &Path) -> String {
    let s = p.display().to_string();
    if s.chars()
        .all(|c| c.is_ascii_alphanumeric() || "/._-+=:,".contains(c))
    {
        s
    } else {
        format!("'{}'", s.replace('\'', r"'\''"))
    }
}

pub fn run_simulate_pair(args: SimulatePairArgs) -> Result<(), Failure> {
    let usage = |m: String| Failure::new(Failure::USAGE, m);
    if !(args.pan_deg.is_finite() && args.pan_deg.abs() <= 20.0) {
        return Err(usage(format!(
            "--pan-deg must be a finite angle within ±20 degrees, got {}",
            args.pan_deg
        )));
    }
    if !(args.gain.is_finite() && (0.5..=2.0).contains(&args.gain)) {
        return Err(usage(format!(
            "--gain must be between 0.5 and 2, got {}",
            args.gain
        )));
    }
    let scene = SceneConfig {
        photo: args.photo,
        width: args.width,
        height: args.height,
        focal_px: args.focal_px,
        k1: args.k1,
        shading: !args.no_shading,
        drops: args.drops,
        mud: args.mud,
        walkers: args.walkers,
        noise_sigma: args.sigma,
        max_pan_deg: args.pan_deg.abs() + 0.5,
        seed: args.seed,
        ..SceneConfig::default()
    };
    scene.validate().map_err(|e| usage(e.to_string()))?;
    let spec = PairSpec::new(
        format!("seed-{}", args.seed),
        scene,
        args.pan_deg,
        args.gain,
    );
    let out = &args.out;
    require_new_or_empty(out)?;
    let (reference, rotated) = spec.render().map_err(|e| usage(e.to_string()))?;
    let restore_command = format!(
        "wiperd restore {} {} --pan-deg {} --focal-px {} --k1 {}{} --out {}",
        shell_quote(&out.join("reference.png")),
        shell_quote(&out.join("rotated.png")),
        spec.commanded_deg,
        spec.scene.focal_px,
        spec.scene.k1,
        if spec.scene.shading { " --shading" } else { "" },
        shell_quote(&out.join("restored")),
    );
    let truth = PairTruth {
        photo: spec.scene.photo,
        seed: spec.scene.seed,
        width: spec.scene.width,
        height: spec.scene.height,
        focal_px: spec.scene.focal_px,
        k1: spec.scene.k1,
        shading: spec.scene.shading,
        commanded_pan_deg: spec.commanded_deg,
        true_pan_deg: spec.true_deg,
        rotated_gain: spec.rotated_gain,
        rotated_time_s: spec.rotated_time_s,
        drops: spec.scene.drops,
        mud: spec.scene.mud,
        walkers: spec.scene.walkers,
        noise_sigma: spec.scene.noise_sigma,
        masks: "255 = set; ideal (undistorted) pixels; noise where drop/mud opacity >= 0.5 (same in both frames); \
                moving where walker coverage >= 0.5, each frame in its own pixels",
        restore_command: restore_command.clone(),
    };
    let json = serde_json::to_string_pretty(&truth).map_err(|e| Failure::generic(e.to_string()))?;

    // Everything into a temporary directory beside --out, then one rename.
    let tmp = temp_sibling(out);
    let _ = std::fs::remove_dir_all(&tmp);
    let write_all = || -> Result<(), Failure> {
        std::fs::create_dir_all(&tmp).map_err(|e| io_failure("create", &tmp, e))?;
        let png = |name: &str, img: &dyn Fn(&Path) -> image::ImageResult<()>| {
            let p = tmp.join(name);
            img(&p).map_err(|e| io_failure("write", &p, e))
        };
        png("reference.png", &|p| reference.image.save(p))?;
        png("rotated.png", &|p| rotated.image.save(p))?;
        png("clean_reference.png", &|p| reference.truth.clean.save(p))?;
        png("clean_rotated.png", &|p| rotated.truth.clean.save(p))?;
        png("noise.png", &|p| reference.truth.noise.save(p))?;
        png("moving_reference.png", &|p| reference.truth.moving.save(p))?;
        png("moving_rotated.png", &|p| rotated.truth.moving.save(p))?;
        let p = tmp.join("truth.json");
        std::fs::write(&p, json + "\n").map_err(|e| io_failure("write", &p, e))?;
        if out.exists() {
            std::fs::remove_dir(out).map_err(|e| io_failure("replace", out, e))?;
        }
        std::fs::rename(&tmp, out).map_err(|e| io_failure("create", out, e))
    };
    write_all().inspect_err(|_| {
        let _ = std::fs::remove_dir_all(&tmp);
    })?;
    println!(
        "wrote {} (true pan {:.3}°, commanded {}°)\ntry: {restore_command}",
        out.display(),
        spec.true_deg,
        spec.commanded_deg
    );
    Ok(())
}

/// One restorer on one sequence, as `eval --sequences --json` prints it.
#[derive(Debug, Serialize)]
struct SequenceRun {
    sequence: String,
    restorer: &'static str,
    summary: sequences::SeqSummary,
    frames: Vec<sequences::FrameScore>,
}

/// Everything `wiperd eval --sequences --json` prints.
#[derive(Debug, Serialize)]
struct SequenceReport<'a> {
    runs: &'a [SequenceRun],
    /// Per restorer, over the scored frames of every sequence.
    overall: Vec<(&'static str, sequences::SeqSummary)>,
    failures: &'a [(String, String)],
    seconds: f64,
}

fn run_sequence_eval(args: EvalArgs) -> Result<(), Failure> {
    let specs = sequences::suite(args.quick);
    check_sheet(args.sheet, specs.len(), "sequence")?;
    let started = Instant::now();
    let progress = std::io::stderr().is_terminal();
    let kinds = sequences::RestorerKind::ALL;
    let total = specs.len() * kinds.len();
    let mut runs = Vec::with_capacity(total);
    let mut failures = Vec::new();
    let mut sheet = None;
    for (i, spec) in specs.iter().enumerate() {
        let filmed = match sequences::film(spec) {
            Ok(f) => f,
            Err(e) => {
                failures.push((spec.name.clone(), e.to_string()));
                continue;
            }
        };
        for (j, &kind) in kinds.iter().enumerate() {
            if progress {
                draw_progress(i * kinds.len() + j, total, &spec.name);
            }
            let outcome = kind
                .build(sequences::camera_model(spec))
                .and_then(|mut r| sequences::run(&filmed, r.as_mut()));
            match outcome {
                Ok((results, ms)) => {
                    let frames = sequences::score(&filmed, &results);
                    let mut summary = sequences::SeqSummary::new([frames.as_slice()]);
                    summary.ms_per_frame = Some(ms);
                    if args.sheet == Some(i) && j == 0 {
                        let rows: Vec<_> = (sequences::FIRST_SCORED_FRAME as usize..)
                            .take(4)
                            .filter_map(|k| Some((&filmed.frames.get(k)?.frame.image, &results[k])))
                            .collect();
                        sheet = Some(sheet::sequence_sheet(&rows));
                    }
                    runs.push(SequenceRun {
                        sequence: spec.name.clone(),
                        restorer: kind.name(),
                        summary,
                        frames,
                    });
                }
                Err(e) => {
                    failures.push((format!("{} ({})", spec.name, kind.name()), e.to_string()))
                }
            }
        }
    }
    if progress {
        draw_progress(total, total, "");
        eprintln!();
    }
    let seconds = started.elapsed().as_secs_f64();
    let overall: Vec<_> = kinds
        .iter()
        .map(|k| {
            let mine: Vec<&[sequences::FrameScore]> = runs
                .iter()
                .filter(|r| r.restorer == k.name())
                .map(|r| r.frames.as_slice())
                .collect();
            (k.name(), sequences::SeqSummary::new(mine))
        })
        .collect();
    if args.json {
        let report = SequenceReport {
            runs: &runs,
            overall,
            failures: &failures,
            seconds,
        };
        let text =
            serde_json::to_string_pretty(&report).map_err(|e| Failure::generic(e.to_string()))?;
        println!("{text}");
    } else {
        let rows: Vec<_> = runs
            .iter()
            .map(|r| (r.sequence.as_str(), r.restorer, &r.summary))
            .collect();
        print!("{}", sequences::table(&rows, &overall, &failures, seconds));
    }
    if let (Some(img), Some(path)) = (sheet, &args.sheet_out) {
        write_png_atomically(&img, path)?;
        eprintln!(
            "wiperd: sequence sheet written to {} (rows: frames {} to {}; columns: {})",
            path.display(),
            sequences::FIRST_SCORED_FRAME + 1,
            sequences::FIRST_SCORED_FRAME + 4,
            sheet::SEQUENCE_COLUMNS.join(", ")
        );
    }
    if !failures.is_empty() {
        return Err(Failure::generic(format!(
            "{} of {} sequence runs failed (see above)",
            failures.len(),
            total
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sheet_past_the_suite_is_a_usage_error_naming_the_range() {
        assert_eq!(check_sheet(None, 3, "pair"), Ok(()));
        assert_eq!(check_sheet(Some(2), 3, "pair"), Ok(()));
        assert_eq!(
            check_sheet(Some(3), 3, "pair"),
            Err(Failure::new(
                Failure::USAGE,
                "--sheet 3 is not a pair: the suite has pairs 0 to 2"
            ))
        );
        let e = check_sheet(Some(9), 7, "sequence").unwrap_err();
        assert_eq!(
            e.message,
            "--sheet 9 is not a sequence: the suite has sequences 0 to 6"
        );
    }
}
