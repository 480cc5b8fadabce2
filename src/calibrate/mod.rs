//! Self-calibration from the pan itself (issue 18): the image distance `f`
//! (pixels, at the frames' width), the distortion `k1` (OpenCV's normalised
//! convention) and each frame's true pan, from frames taken at known
//! commanded positions. No I/O: frames in, an [`Estimate`] or a refusal out.
//!
//! For a camera turning about its vertical axis, frames are related by the
//! homography K·R·K⁻¹ after undistortion. The shift at the centre is about
//! f·tanθ, which alone only gives the product; the bending away from the
//! centre (eq. 5–6: u² θ/f horizontally, u·v θ/f vertically) gives θ/f, so
//! pans of a few degrees pin f, and what the rotation leaves unexplained is
//! the lens distortion (rotation-only self-calibration).
//!
//! The parts: [`gray`] (grey pyramids), [`lens`] (the model), [`matching`]
//! (NCC of grid patches between frames at different positions), [`fit`]
//! (robust Levenberg–Marquardt with uncertainty), [`error`] (refusals), and
//! here the schedule: a global shift per frame for a start, then match and
//! fit from the coarsest pyramid level to full size.

pub mod error;
pub mod fit;
pub mod gray;
pub mod lens;
pub mod matching;

pub use error::{CalibError, CalibErrorKind};

use crate::pipeline::CameraModel;
use crate::pipeline::geometry::principal_point;
use fit::{FitFailure, FitSettings, Fitted, Model, Observation};
use gray::Gray;
use image::RgbImage;
use matching::PatchSearch;
use serde::Serialize;

/// Two positions closer than this are one position, degrees.
const SAME_POSITION_DEG: f64 = 0.01;
/// The smallest pan between two frames that is used, degrees.
pub const MIN_PAN_DEG: f64 = 1.0;
/// At most this many frames enter the fit.
const MAX_FRAMES: usize = 12;
/// At most this many frames of one position.
const MAX_PER_POSITION: usize = 4;
/// A frame with fewer matched patches than this leaves the fit.
const MIN_FRAME_MATCHES: usize = 12;
/// Fewer matched patches than this in all: too little texture.
const MIN_MATCHES: usize = 60;
/// The coarsest level is about this wide.
const COARSEST_WIDTH: u32 = 150;
/// Refuse when f is known worse than this fraction (one sigma).
const MAX_FOCAL_SIGMA: f64 = 0.004;
/// Refuse when k1 is known worse than this (one sigma).
const MAX_K1_SIGMA: f64 = 0.004;
/// A k1 that moves no pixel of the frame by more than this, pixels, is no
/// distortion: the pipeline then skips resampling, which would blur every
/// frame for nothing.
const NEGLIGIBLE_DISTORTION_PX: f64 = 0.1;
/// At least this fraction of the matches must fit a turning camera.
const MIN_INLIER_FRACTION: f64 = 0.5;

/// A frame and the position it was commanded to.
#[derive(Debug, Clone, Copy)]
pub struct CalibFrame<'a> {
    pub image: &'a RgbImage,
    pub position_deg: f64,
}

/// One frame's pan, as commanded and as the frames say.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FramePan {
    /// Index into the frames given.
    pub index: usize,
    pub commanded_deg: f64,
    /// Relative to the anchor frame, which keeps its commanded position.
    pub estimated_deg: f64,
    pub sigma_deg: f64,
}

/// The lens as fitted, with its uncertainty and residual.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LensFit {
    pub width: u32,
    pub height: u32,
    pub focal_px: f64,
    pub focal_px_sigma: f64,
    /// The distortion to configure: the fitted one, or 0 where that moves
    /// no pixel by a tenth of a pixel.
    pub k1: f64,
    pub k1_sigma: f64,
    /// The distortion as fitted.
    pub k1_fitted: f64,
    /// RMS distance, pixels, between where the model puts each matched
    /// patch and where it was found (inliers).
    pub residual: f64,
    /// Matched patches used, and how many fit the model.
    pub correspondences: usize,
    pub inliers: usize,
}

/// What the frames say about the lens and the pans.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Estimate {
    pub lens: LensFit,
    /// The frame whose pan the others are measured from.
    pub anchor: usize,
    /// The frames that entered the fit.
    pub pans: Vec<FramePan>,
}

impl Estimate {
    /// The camera model with these values (shading as given).
    pub fn camera_model(&self, shading: bool) -> CameraModel {
        CameraModel {
            width: self.lens.width,
            height: self.lens.height,
            focal_px: self.lens.focal_px,
            k1: self.lens.k1,
            shading,
        }
    }

    /// The `[camera]` section for the daemon's config file.
    pub fn config_snippet(&self) -> String {
        let l = &self.lens;
        format!(
            "[camera]\n# wiperd calibrate: f ±{:.1} px, k1 ±{:.4}, residual {:.2} px\nwidth = {}\nheight = {}\nfocal_px = {:.1}\nk1 = {:.4}\n",
            l.focal_px_sigma, l.k1_sigma, l.residual, l.width, l.height, l.focal_px, l.k1
        )
    }
}

/// Where the estimate is, for a progress line: `done` of `total` steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Progress {
    pub done: usize,
    pub total: usize,
    pub stage: &'static str,
}

fn refuse(kind: CalibErrorKind, message: impl Into<String>) -> CalibError {
    CalibError::new(kind, message)
}

/// The positions, grouped (indices per position), in order of position.
fn group_positions(positions: &[f64]) -> Vec<(f64, Vec<usize>)> {
    let mut groups: Vec<(f64, Vec<usize>)> = Vec::new();
    for (i, &position) in positions.iter().enumerate() {
        match groups
            .iter_mut()
            .find(|(p, _)| (p - position).abs() < SAME_POSITION_DEG)
        {
            Some((_, members)) => members.push(i),
            None => groups.push((position, vec![i])),
        }
    }
    groups.sort_by(|a, b| a.0.total_cmp(&b.0));
    groups
}

/// `count` indices spread evenly over `members`.
fn spread(members: &[usize], count: usize) -> Vec<usize> {
    let n = members.len();
    if count >= n {
        return members.to_vec();
    }
    (0..count)
        .map(|k| members[(k * (n - 1)) / (count - 1).max(1)])
        .collect()
}

/// Checks the frames' sizes, then picks the frames to use
/// ([`plan`]): `(chosen frame indices, the anchor's place among them)`.
fn choose_frames(frames: &[CalibFrame]) -> Result<(Vec<usize>, usize), CalibError> {
    let positions: Vec<f64> = frames.iter().map(|f| f.position_deg).collect();
    let planned = plan(&positions)?;
    let (w, h) = frames[0].image.dimensions();
    if let Some(f) = frames.iter().find(|f| f.image.dimensions() != (w, h)) {
        let (fw, fh) = f.image.dimensions();
        return Err(refuse(
            CalibErrorKind::BadInput,
            format!("frames of {w}x{h} and {fw}x{fh}: one calibration needs one frame size"),
        ));
    }
    crate::pipeline::params::check_frame_size(w, h)
        .map_err(|e| refuse(CalibErrorKind::BadInput, format!("frame size: {e}")))?;
    Ok(planned)
}

/// Which frames, by their commanded positions, the estimate uses (at most
/// a dozen, spread over the recording, sorted by position), and which of
/// them is the anchor; or why the positions cannot determine the lens.
/// Callers holding many frames on disk decode only these.
pub fn plan(positions: &[f64]) -> Result<(Vec<usize>, usize), CalibError> {
    let groups = group_positions(positions);
    if groups.len() < 2 {
        let why = match groups.first() {
            Some((p, _)) => format!("every frame was taken at {p}°"),
            None => "no frame has a known position".to_string(),
        };
        return Err(refuse(
            CalibErrorKind::OnePosition,
            format!(
                "{why}: calibration needs frames at several pan positions (record with wiperd --calibrate)"
            ),
        ));
    }
    let span = groups[groups.len() - 1].0 - groups[0].0;
    if span < MIN_PAN_DEG {
        return Err(refuse(
            CalibErrorKind::SmallPans,
            format!(
                "the positions span only {span:.2}°: calibration needs pans of at least {MIN_PAN_DEG}° (3 to 10° work best; record with wiperd --calibrate)"
            ),
        ));
    }
    // The anchor: the position nearest the middle, so every other one is
    // within half the span of it.
    let middle = 0.5 * (groups[0].0 + groups[groups.len() - 1].0);
    let anchor_group = (0..groups.len())
        .min_by(|&a, &b| {
            (groups[a].0 - middle)
                .abs()
                .total_cmp(&(groups[b].0 - middle).abs())
        })
        .unwrap_or(0);
    let per = (MAX_FRAMES / groups.len()).clamp(1, MAX_PER_POSITION);
    let mut chosen = Vec::new();
    let mut anchor = 0;
    for (g, (_, members)) in groups.iter().enumerate() {
        if g == anchor_group {
            anchor = chosen.len();
        }
        chosen.extend(spread(members, per));
    }
    Ok((chosen, anchor))
}

/// The schedule of one match-and-fit round.
#[derive(Debug, Clone, Copy)]
struct Round {
    level: usize,
    search: PatchSearch,
    free_k1: bool,
}

fn schedule(top: usize) -> Vec<Round> {
    let coarse = |radius| PatchSearch {
        half: 6,
        radius,
        step: 8,
        min_ncc: 0.7,
        min_std: 2.0,
    };
    let mut rounds = vec![
        Round {
            level: top,
            search: coarse(6),
            free_k1: false,
        },
        Round {
            level: top,
            search: coarse(3),
            free_k1: true,
        },
    ];
    for level in (1..top).rev() {
        rounds.push(Round {
            level,
            search: PatchSearch {
                step: 10,
                ..coarse(3)
            },
            free_k1: true,
        });
    }
    let fine = |radius| PatchSearch {
        half: 8,
        radius,
        step: 16,
        min_ncc: 0.8,
        min_std: 3.0,
    };
    if top > 0 {
        rounds.push(Round {
            level: 0,
            search: fine(3),
            free_k1: true,
        });
    }
    rounds.push(Round {
        level: 0,
        search: fine(2),
        free_k1: true,
    });
    rounds
}

/// Estimates f, k1 and the pans. `progress` hears of each step.
pub fn estimate(
    frames: &[CalibFrame],
    progress: &mut dyn FnMut(Progress),
) -> Result<Estimate, CalibError> {
    if frames.is_empty() {
        return Err(refuse(
            CalibErrorKind::OnePosition,
            "no frame has a known position: calibration needs frames at several pan positions (record with wiperd --calibrate)",
        ));
    }
    let (chosen, anchor) = choose_frames(frames)?;
    let (width, height) = frames[0].image.dimensions();
    let centre = principal_point(width, height);
    let pyramids: Vec<Vec<Gray>> = chosen
        .iter()
        .map(|&i| gray::pyramid(frames[i].image, COARSEST_WIDTH))
        .collect();
    let top = pyramids[0].len() - 1;
    let commanded: Vec<f64> = chosen.iter().map(|&i| frames[i].position_deg).collect();
    let rounds = schedule(top);
    let total = rounds.len() + 1;
    progress(Progress {
        done: 0,
        total,
        stage: "global shifts",
    });
    let mut model = start(&pyramids, &commanded, anchor, top)?;
    let mut active = vec![true; chosen.len()];
    let mut last: Option<(Fitted, usize)> = None;
    for (k, round) in rounds.iter().enumerate() {
        progress(Progress {
            done: k + 1,
            total,
            stage: if round.level == 0 {
                "full size"
            } else {
                "coarse levels"
            },
        });
        let obs = measure(&pyramids, &commanded, &model, &active, round, centre);
        // Frames without enough matches (covered, smeared) leave the fit.
        for (i, on) in active.iter_mut().enumerate() {
            let n = obs.iter().filter(|o| o.a == i || o.b == i).count();
            if i != anchor && n < MIN_FRAME_MATCHES {
                *on = false;
            }
        }
        let obs: Vec<Observation> = obs
            .into_iter()
            .filter(|o| active[o.a] && active[o.b])
            .collect();
        let positions = group_positions(
            &(0..chosen.len())
                .filter(|&i| active[i])
                .map(|i| commanded[i])
                .collect::<Vec<_>>(),
        )
        .len();
        if obs.len() < MIN_MATCHES || positions < 2 {
            return Err(refuse(
                CalibErrorKind::TooLittleTexture,
                format!(
                    "only {} patches matched between the positions: the view needs more texture (point the camera at a detailed scene, in good light)",
                    obs.len()
                ),
            ));
        }
        let settings = FitSettings {
            anchor,
            free_k1: round.free_k1,
            huber: 1.0,
            centre,
            max_iterations: 100,
        };
        let fitted = fit::fit(&obs, &model, &settings).map_err(|e| match e {
            FitFailure::TooFew => refuse(
                CalibErrorKind::TooLittleTexture,
                "too few patches matched to fit the lens: the view needs more texture",
            ),
            FitFailure::NoConvergence => refuse(
                CalibErrorKind::NotConverged,
                "the lens fit did not converge: check that the camera only pans (no tilt or zoom) and the scene is far away",
            ),
            FitFailure::Singular => refuse(
                CalibErrorKind::Undetermined,
                "the frames do not determine f and k1: record pans of several angles (wiperd --calibrate)",
            ),
        })?;
        model = fitted.model.clone();
        last = Some((fitted, obs.len()));
    }
    let Some((fitted, used)) = last else {
        return Err(refuse(CalibErrorKind::NotConverged, "no fit was made"));
    };
    progress(Progress {
        done: total,
        total,
        stage: "done",
    });
    judge(
        &fitted,
        used,
        (width, height),
        &chosen,
        &commanded,
        &active,
        anchor,
    )
}

/// The final checks, then the estimate.
fn judge(
    fitted: &Fitted,
    used: usize,
    (width, height): (u32, u32),
    chosen: &[usize],
    commanded: &[f64],
    active: &[bool],
    anchor: usize,
) -> Result<Estimate, CalibError> {
    let m = &fitted.model;
    let model = CameraModel {
        width,
        height,
        focal_px: m.focal_px,
        k1: m.k1,
        shading: false,
    };
    if let Err(e) = model.validate() {
        return Err(refuse(
            CalibErrorKind::NotConverged,
            format!("the fit left the range of real lenses ({e}): check that the camera only pans"),
        ));
    }
    if (fitted.inliers as f64) < MIN_INLIER_FRACTION * used as f64 {
        return Err(refuse(
            CalibErrorKind::NotConverged,
            format!(
                "only {} of {used} matched patches fit a turning camera: check that the camera only pans (no tilt or zoom) and the scene is far away",
                fitted.inliers
            ),
        ));
    }
    if fitted.focal_sigma > MAX_FOCAL_SIGMA * m.focal_px || fitted.k1_sigma > MAX_K1_SIGMA {
        return Err(refuse(
            CalibErrorKind::Undetermined,
            format!(
                "the frames leave f at {:.0} ± {:.0} px and k1 at {:.3} ± {:.3}: too uncertain to use; record pans of several angles, e.g. 0, ±3, ±6, ±10° (wiperd --calibrate)",
                m.focal_px, fitted.focal_sigma, m.k1, fitted.k1_sigma
            ),
        ));
    }
    // The corner moves by |k1|·r³·f pixels, r its ideal radius over f.
    let (cx, cy) = principal_point(width, height);
    let corner = cx.hypot(cy) / m.focal_px;
    let negligible = m.k1.abs() * corner.powi(3) * m.focal_px < NEGLIGIBLE_DISTORTION_PX;
    let pans = (0..chosen.len())
        .filter(|&i| active[i])
        .map(|i| FramePan {
            index: chosen[i],
            commanded_deg: commanded[i],
            estimated_deg: m.pans_rad[i].to_degrees(),
            sigma_deg: fitted.pan_sigmas[i].to_degrees(),
        })
        .collect();
    Ok(Estimate {
        lens: LensFit {
            width,
            height,
            focal_px: m.focal_px,
            focal_px_sigma: fitted.focal_sigma,
            k1: if negligible { 0.0 } else { m.k1 },
            k1_sigma: fitted.k1_sigma,
            k1_fitted: m.k1,
            residual: fitted.rms_px,
            correspondences: used,
            inliers: fitted.inliers,
        },
        anchor: chosen[anchor],
        pans,
    })
}

/// The start: every frame's shift against the anchor at the coarsest level
/// gives f·tan(pan difference); f from the commanded differences, then each
/// pan from its own shift (so a pan unit's miss starts corrected).
fn start(
    pyramids: &[Vec<Gray>],
    commanded: &[f64],
    anchor: usize,
    top: usize,
) -> Result<Model, CalibError> {
    let scale = (1u32 << top) as f64;
    let base = &pyramids[anchor][top];
    let max_dx = (0.6 * base.width as f64) as i32;
    let shifts: Vec<Option<f64>> = pyramids
        .iter()
        .enumerate()
        .map(|(i, p)| {
            if i == anchor {
                return Some(0.0);
            }
            matching::global_shift(base, &p[top], max_dx, 3, 0.3).map(|(dx, _)| dx * scale)
        })
        .collect();
    let mut focals: Vec<f64> = shifts
        .iter()
        .zip(commanded)
        .filter_map(|(s, c)| {
            let d = (c - commanded[anchor]).to_radians();
            let s = (*s)?;
            (d.abs() >= MIN_PAN_DEG.to_radians() && s.abs() > 0.0).then(|| s.abs() / d.abs().tan())
        })
        .collect();
    if focals.is_empty() {
        return Err(refuse(
            CalibErrorKind::TooLittleTexture,
            "no frame at another position lines up with the reference frame: the view needs more texture, or the pans are too large for the lens",
        ));
    }
    focals.sort_by(f64::total_cmp);
    let focal_px = focals[focals.len() / 2];
    let anchor_rad = commanded[anchor].to_radians();
    let pans_rad = shifts
        .iter()
        .zip(commanded)
        .map(|(s, c)| match s {
            Some(s) => anchor_rad + (s / focal_px).atan(),
            None => c.to_radians(),
        })
        .collect();
    Ok(Model {
        focal_px,
        k1: 0.0,
        pans_rad,
    })
}

/// Matches every pair of active frames at different positions.
fn measure(
    pyramids: &[Vec<Gray>],
    commanded: &[f64],
    model: &Model,
    active: &[bool],
    round: &Round,
    centre: (f64, f64),
) -> Vec<Observation> {
    let scale = (1u32 << round.level) as f64;
    let lens = lens::Lens {
        focal_px: model.focal_px,
        k1: model.k1,
        cx: centre.0,
        cy: centre.1,
    };
    let mut obs = Vec::new();
    let n = pyramids.len();
    for a in 0..n {
        for b in a + 1..n {
            if !(active[a] && active[b]) || (commanded[a] - commanded[b]).abs() < MIN_PAN_DEG {
                continue;
            }
            let pans = (model.pans_rad[a], model.pans_rad[b]);
            let found = matching::match_pair(
                &pyramids[a][round.level],
                &pyramids[b][round.level],
                scale,
                &lens,
                pans,
                &round.search,
            );
            obs.extend(found.into_iter().map(|c| Observation { a, b, c }));
        }
    }
    obs
}

#[cfg(test)]
mod tests {
    use super::*;
    use wiperd_hal::sim::scene::{Photo, Scene, SceneConfig};

    /// Frames of a simulated lens at `pans` (commanded), the true pans off
    /// by `miss` degrees each.
    fn filmed(f: f64, k1: f64, pans: &[f64], miss: &[f64], drops: u32) -> Vec<RgbImage> {
        filmed_seeded(f, k1, pans, miss, drops, 7)
    }

    fn filmed_seeded(
        f: f64,
        k1: f64,
        pans: &[f64],
        miss: &[f64],
        drops: u32,
        seed: u64,
    ) -> Vec<RgbImage> {
        let scene = Scene::new(SceneConfig {
            photo: Photo::China,
            width: 640,
            height: 480,
            focal_px: f,
            k1,
            shading: true,
            drops,
            mud: drops / 2,
            walkers: 1,
            max_pan_deg: 11.0,
            seed,
            ..SceneConfig::default()
        })
        .unwrap();
        pans.iter()
            .zip(miss.iter().cycle())
            .enumerate()
            .map(|(k, (p, m))| {
                scene.render_image(p + m, k as f64 * 0.5, 1.0, seed * 100 + k as u64)
            })
            .collect()
    }

    fn run(images: &[RgbImage], pans: &[f64]) -> Result<Estimate, CalibError> {
        let frames: Vec<CalibFrame> = images
            .iter()
            .zip(pans)
            .map(|(image, &position_deg)| CalibFrame {
                image,
                position_deg,
            })
            .collect();
        estimate(&frames, &mut |_| {})
    }

    #[test]
    fn a_simulated_lens_is_recovered_with_each_pan_despite_drops_and_a_walker() {
        let pans = [0.0, 3.0, -3.0, 6.0, -6.0, 10.0, -10.0];
        let miss = [0.0, 0.2, -0.15, 0.1, -0.25, 0.3, 0.05];
        let images = filmed(450.0, -0.12, &pans, &miss, 8);
        let e = run(&images, &pans).unwrap();
        let l = &e.lens;
        assert!((l.focal_px - 450.0).abs() < 0.01 * 450.0, "{e:?}");
        assert!((l.k1 + 0.12).abs() < 0.01, "{e:?}");
        assert!(l.focal_px_sigma > 0.0 && l.focal_px_sigma < 4.5, "{e:?}");
        assert!(l.residual < 0.5, "{e:?}");
        assert_eq!(e.pans.len(), pans.len());
        // The anchor is the middle position; every other pan is found to a
        // few hundredths of a degree, the miss included.
        assert_eq!(e.anchor, 0);
        for p in &e.pans {
            let truth = p.commanded_deg + miss[p.index];
            assert!((p.estimated_deg - truth).abs() < 0.05, "{p:?} vs {truth}");
        }
        let snippet = e.config_snippet();
        assert!(snippet.starts_with("[camera]\n"), "{snippet}");
        assert!(snippet.contains(&format!("focal_px = {:.1}", l.focal_px)));
    }

    #[test]
    fn two_positions_alone_determine_the_lens() {
        // The daemon's alternation: home and home + 5°, each visit off by a
        // little. One pan pins f by the bending, and k1 by what it leaves.
        let pans = [0.0, 5.0, 0.0, 5.0, 0.0, 5.0];
        let miss = [0.0, 0.2, -0.1, 0.15, 0.05, -0.1];
        let images = filmed(560.0, -0.06, &pans, &miss, 6);
        let e = run(&images, &pans).unwrap().lens;
        assert!((e.focal_px - 560.0).abs() < 0.01 * 560.0, "{e:?}");
        assert!((e.k1 + 0.06).abs() < 0.01, "{e:?}");
    }

    #[test]
    fn what_cannot_determine_the_lens_is_refused() {
        let images = filmed(560.0, -0.06, &[0.0, 0.0, 0.0], &[0.0], 4);
        let one = run(&images, &[5.0, 5.0, 5.0]).unwrap_err();
        assert_eq!(one.kind(), CalibErrorKind::OnePosition, "{one}");
        assert!(one.to_string().contains("wiperd --calibrate"), "{one}");
        let small = run(&images, &[0.0, 0.5, 0.9]).unwrap_err();
        assert_eq!(small.kind(), CalibErrorKind::SmallPans, "{small}");
        let lone = run(&images[..1], &[0.0]).unwrap_err();
        assert_eq!(lone.kind(), CalibErrorKind::OnePosition);
        // A flat grey view has nothing to match.
        let flat = vec![RgbImage::from_pixel(320, 240, image::Rgb([90, 90, 90])); 3];
        let e = run(&flat, &[0.0, 4.0, -4.0]).unwrap_err();
        assert_eq!(e.kind(), CalibErrorKind::TooLittleTexture, "{e}");
        // Frames of two sizes.
        let mixed = [images[0].clone(), RgbImage::new(320, 240)];
        assert_eq!(
            run(&mixed, &[0.0, 5.0]).unwrap_err().kind(),
            CalibErrorKind::BadInput
        );
    }

    /// The sigmas are honest: over simulated recordings of several lenses,
    /// seeds and pan misses, the truth lies within two sigmas of the
    /// estimate for most of f and k1 (independent residuals put it there
    /// in 11 of 16, their sigmas about half the estimates' spread).
    #[test]
    fn the_truth_lies_within_two_sigma_over_simulated_seeds() {
        let pans = [0.0, 3.0, -3.0, 6.0, -6.0, 10.0, -10.0];
        let mut z = Vec::new();
        for seed in 1..=8u64 {
            let miss: Vec<f64> = (0..7)
                .map(|k| 0.1 * (((seed * 7 + k) % 5) as f64 - 2.0))
                .collect();
            let (f, k1) = (420.0 + 20.0 * seed as f64, -0.04 - 0.01 * seed as f64);
            let images = filmed_seeded(f, k1, &pans, &miss, 6, seed);
            let e = run(&images, &pans).unwrap();
            let l = &e.lens;
            z.push((l.focal_px - f) / l.focal_px_sigma);
            z.push((l.k1_fitted - k1) / l.k1_sigma);
        }
        let within = z.iter().filter(|z| z.abs() <= 2.0).count();
        assert!(within >= 12, "{within} of 16 within 2 sigma: {z:.2?}");
        let rms = (z.iter().map(|z| z * z).sum::<f64>() / z.len() as f64).sqrt();
        assert!(rms < 1.6, "RMS z {rms:.2}: {z:.2?}");
    }

    #[test]
    fn frames_are_chosen_around_the_middle_position() {
        let img = RgbImage::new(64, 48);
        let frames: Vec<CalibFrame> = [0.0, 5.0, 0.0, 5.0, 10.0, 0.0]
            .iter()
            .map(|&position_deg| CalibFrame {
                image: &img,
                position_deg,
            })
            .collect();
        let (chosen, anchor) = choose_frames(&frames).unwrap();
        // Sorted by position; the anchor is at 5°, the middle of 0..10.
        assert_eq!(chosen, vec![0, 2, 5, 1, 3, 4]);
        assert_eq!(frames[chosen[anchor]].position_deg, 5.0);
        assert_eq!(spread(&[1, 2, 3, 4, 5, 6, 7], 3), vec![1, 4, 7]);
    }
}
