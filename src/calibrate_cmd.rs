//! `wiperd calibrate DIR [--json]`: the lens of a recording in the `wiperd
//! replay` format, estimated from its pans ([`crate::calibrate`]), printed
//! with a ready `[camera]` section.

use crate::Failure;
use crate::calibrate::{self, CalibError, CalibFrame, Estimate, LensFit, Progress};
use crate::replay::{self, MANIFEST, ManifestFrame};
use image::RgbImage;
use serde::Serialize;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};

#[derive(Debug, clap::Args)]
pub struct CalibrateArgs {
    /// The recording: a directory holding frames.jsonl (with each frame's
    /// position_deg) and the frames, as `wiperd replay` reads it.
    pub dir: PathBuf,
    /// Print one JSON object (focal_px, k1, their sigmas, residual, pans,
    /// config) instead of the report.
    #[arg(long)]
    pub json: bool,
}

/// One frame's pan in the report.
#[derive(Debug, Serialize)]
pub struct ReportPan {
    pub file: String,
    pub commanded_deg: f64,
    pub estimated_deg: f64,
    pub sigma_deg: f64,
    pub anchor: bool,
}

/// What `--json` prints: the lens's figures at the top level.
#[derive(Debug, Serialize)]
pub struct Report {
    #[serde(flatten)]
    pub lens: LensFit,
    pub pans: Vec<ReportPan>,
    /// The `[camera]` section to paste into the config.
    pub config: String,
}

impl Report {
    /// The estimate with its frames named by `names` (indices as given to
    /// the estimate).
    pub fn new(e: &Estimate, names: &[String]) -> Report {
        Report {
            lens: e.lens.clone(),
            pans: e
                .pans
                .iter()
                .map(|p| ReportPan {
                    file: names.get(p.index).cloned().unwrap_or_default(),
                    commanded_deg: p.commanded_deg,
                    estimated_deg: p.estimated_deg,
                    sigma_deg: p.sigma_deg,
                    anchor: p.index == e.anchor,
                })
                .collect(),
            config: e.config_snippet(),
        }
    }

    /// The report as a person reads it.
    pub fn text(&self) -> String {
        let l = &self.lens;
        let mut s = format!(
            "focal_px  {:.1} ± {:.1} px at {}x{}\nk1        {:.4} ± {:.4}\nresidual  {:.2} px RMS over {} of {} matched patches\n\npans, degrees (commanded → estimated):\n",
            l.focal_px,
            l.focal_px_sigma,
            l.width,
            l.height,
            l.k1,
            l.k1_sigma,
            l.residual,
            l.inliers,
            l.correspondences
        );
        if l.k1 != l.k1_fitted {
            s = s.replacen(
                "\nresidual",
                &format!(
                    " (fitted {:.5}: moves no pixel by 0.1 px, so none)\nresidual",
                    l.k1_fitted
                ),
                1,
            );
        }
        for p in &self.pans {
            let detail = if p.anchor {
                "  (reference)".to_string()
            } else {
                format!(" ± {:.3}", p.sigma_deg)
            };
            s += &format!(
                "  {:<28} {:>7.2} → {:>8.3}{detail}\n",
                p.file, p.commanded_deg, p.estimated_deg
            );
        }
        s += "\nfor the config file (e.g. /etc/wiperd/wiperd.toml; keep your other [camera] keys):\n\n";
        s += &self.config;
        s
    }
}

/// Estimates with a progress line on stderr when it is a terminal.
pub fn estimate_with_progress(frames: &[CalibFrame]) -> Result<Estimate, CalibError> {
    let terminal = std::io::stderr().is_terminal();
    let mut show = |p: Progress| {
        if terminal {
            crate::eval::draw_progress(p.done, p.total, p.stage);
        }
    };
    let result = calibrate::estimate(frames, &mut show);
    if terminal {
        eprintln!();
    }
    result
}

/// The failure a refusal becomes.
pub fn refused(dir: &Path, e: &CalibError) -> Failure {
    Failure::new(
        Failure::DATA,
        format!("cannot calibrate from {}: {e}", dir.display()),
    )
}

pub fn run(args: CalibrateArgs) -> Result<(), Failure> {
    let manifest_path = args.dir.join(MANIFEST);
    let text = replay::read_manifest(&manifest_path)?;
    let listed = replay::parse_manifest(&args.dir, &text)
        .map_err(|e| Failure::new(Failure::DATA, e.to_string()))?;
    let known: Vec<&ManifestFrame> = listed.iter().filter(|f| f.position_deg.is_some()).collect();
    let positions: Vec<f64> = known.iter().filter_map(|f| f.position_deg).collect();
    // Only the frames the estimate will use are decoded.
    let (chosen, _) = calibrate::plan(&positions).map_err(|e| refused(&args.dir, &e))?;
    let mut images: Vec<RgbImage> = Vec::with_capacity(chosen.len());
    for &i in &chosen {
        let f = known[i];
        let image = crate::restore::read_frame(&f.source).map_err(|e| {
            Failure::new(
                e.code,
                format!("{} line {}: {}", manifest_path.display(), f.line, e.message),
            )
        })?;
        images.push(image);
    }
    let frames: Vec<CalibFrame> = images
        .iter()
        .zip(&chosen)
        .map(|(image, &i)| CalibFrame {
            image,
            position_deg: positions[i],
        })
        .collect();
    let names: Vec<String> = chosen.iter().map(|&i| known[i].file.clone()).collect();
    let estimate = estimate_with_progress(&frames).map_err(|e| refused(&args.dir, &e))?;
    let report = Report::new(&estimate, &names);
    if args.json {
        let text =
            serde_json::to_string_pretty(&report).map_err(|e| Failure::generic(e.to_string()))?;
        println!("{text}");
    } else {
        print!("{}", report.text());
    }
    Ok(())
}
