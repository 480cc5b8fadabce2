//! The evaluation suite: simulated pairs with known truth, and the scores
//! of a restoration against that truth.

use super::metrics::{self, MaskCounts, SquaredError};
use crate::pipeline::{CameraModel, Pipeline, PipelineError, Restoration};
use image::GrayImage;
use serde::Serialize;
use std::time::Instant;
use wiperd_hal::sim::rng::{Rng, derive_seed};
use wiperd_hal::sim::scene::{Photo, Scene, SceneConfig, SceneError, SimFrame};

/// Seconds between the two exposures of a pair (the pan move and settle).
pub const PAIR_GAP_S: f64 = 0.4;
/// Largest difference between true and commanded pan, degrees.
pub const MAX_PAN_ERROR_DEG: f64 = 0.25;

/// One simulated pair to evaluate.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PairSpec {
    pub name: String,
    pub scene: SceneConfig,
    pub commanded_deg: f64,
    /// The physical pan of the rotated frame (the reference is at 0).
    pub true_deg: f64,
    /// Brightness gain of the rotated frame (the reference has 1).
    pub rotated_gain: f32,
    /// Scene time of the rotated frame, seconds (the reference is at 0).
    pub rotated_time_s: f64,
}

impl PairSpec {
    /// A pair at `commanded_deg`, its true angle off by a seeded error within
    /// ±[`MAX_PAN_ERROR_DEG`].
    pub fn new(
        name: impl Into<String>,
        scene: SceneConfig,
        commanded_deg: f64,
        rotated_gain: f32,
    ) -> PairSpec {
        let mut rng = Rng::new(derive_seed(scene.seed, 100));
        let error = rng.range(-MAX_PAN_ERROR_DEG, MAX_PAN_ERROR_DEG);
        PairSpec {
            name: name.into(),
            scene,
            commanded_deg,
            true_deg: commanded_deg + error,
            rotated_gain,
            rotated_time_s: PAIR_GAP_S,
        }
    }

    pub fn camera_model(&self) -> CameraModel {
        CameraModel {
            width: self.scene.width,
            height: self.scene.height,
            focal_px: self.scene.focal_px,
            k1: self.scene.k1,
            shading: self.scene.shading,
        }
    }

    /// Renders the pair: the reference at pan 0 and time 0, the rotated frame
    /// at the true angle, later, with its gain.
    pub fn render(&self) -> Result<(SimFrame, SimFrame), SceneError> {
        let (reference, rotated, _) = self.render_with_people()?;
        Ok((reference, rotated))
    }

    /// [`PairSpec::render`] and each frame's per-person masks (reference's,
    /// rotated's).
    pub fn render_with_people(&self) -> Result<(SimFrame, SimFrame, People), SceneError> {
        let mut scene = self.scene.clone();
        scene.max_pan_deg = scene.max_pan_deg.max(self.true_deg.abs() + 0.5);
        let scene = Scene::new(scene)?;
        let seed = self.scene.seed;
        let frame = |pan, time, gain, noise_seed| {
            let image = scene.render_image(pan, time, gain, noise_seed);
            let (truth, people) = scene.truth_with_people(pan, time, gain);
            (SimFrame { image, truth }, people)
        };
        let (reference, ref_people) = frame(0.0, 0.0, 1.0, derive_seed(seed, 200));
        let (rotated, rot_people) = frame(
            self.true_deg,
            self.rotated_time_s,
            self.rotated_gain,
            derive_seed(seed, 201),
        );
        Ok((reference, rotated, (ref_people, rot_people)))
    }
}

/// The suite: photos × conditions (issue 4's "How good" conditions), 640x480,
/// f 560, one walker, σ 1.5. `quick` keeps one photo.
pub fn suite(quick: bool) -> Vec<PairSpec> {
    let photos: &[Photo] = if quick { &[Photo::China] } else { &Photo::ALL };
    let mut pairs = Vec::new();
    for (p, &photo) in photos.iter().enumerate() {
        let base = SceneConfig {
            photo,
            width: 640,
            height: 480,
            focal_px: 560.0,
            k1: -0.06,
            shading: true,
            drops: 5,
            mud: 4,
            radius_px: (6.0, 20.0),
            walkers: 1,
            walker_speed_px_s: 60.0,
            noise_sigma: 1.5,
            max_pan_deg: 7.0,
            seed: 0,
        };
        // (name, drops, mud, lens on, commanded pan, rotated gain)
        let conditions: [(&str, u32, u32, bool, f64, f32); 8] = [
            ("mixed", 5, 4, true, 5.0, 1.0),
            ("mixed-left", 6, 4, true, -5.5, 1.0),
            ("drops", 10, 0, true, 6.0, 1.0),
            ("mud", 0, 9, true, -5.0, 1.0),
            ("no-lens", 6, 5, false, 5.0, 1.0),
            ("brighter", 6, 4, true, -6.0, 1.12),
            ("darker", 5, 5, true, 5.5, 0.9),
            ("many", 7, 5, true, -5.0, 1.05),
        ];
        for (c, &(name, drops, mud, lens, pan, gain)) in conditions.iter().enumerate() {
            let scene = SceneConfig {
                drops,
                mud,
                k1: if lens { base.k1 } else { 0.0 },
                shading: lens,
                seed: 1000 + 37 * p as u64 + c as u64,
                ..base.clone()
            };
            pairs.push(PairSpec::new(format!("{photo}/{name}"), scene, pan, gain));
        }
    }
    pairs
}

/// Per-person truth masks of a pair: the reference's, the rotated frame's.
pub type People = (Vec<GrayImage>, Vec<GrayImage>);

/// Scores of one restored pair. `None` where a score is undefined (for
/// example precision with nothing found).
#[derive(Debug, Clone, Serialize)]
pub struct PairResult {
    pub name: String,
    pub commanded_deg: f64,
    pub true_deg: f64,
    pub estimated_deg: f64,
    pub angle_error_deg: f64,
    pub noise_iou: Option<f64>,
    pub noise_precision: Option<f64>,
    pub noise_recall: Option<f64>,
    pub moving_recall: Option<f64>,
    pub moving_precision: Option<f64>,
    /// Fraction of the true noise pixels (and their twins) called moving.
    pub noise_called_moving: Option<f64>,
    pub noise_psnr_input_db: Option<f64>,
    pub noise_psnr_restored_db: Option<f64>,
    /// The same for the rotated frame (its own pixels and clean truth).
    pub noise_psnr_rotated_input_db: Option<f64>,
    pub noise_psnr_rotated_restored_db: Option<f64>,
    pub common_psnr_input_db: Option<f64>,
    pub common_psnr_restored_db: Option<f64>,
    /// The largest fraction of one person's pixels the restoration made
    /// wrong, over both frames (issue 13; see [`person_erased`]).
    pub person_erased: Option<f64>,
    pub ms: f64,
}

impl PairResult {
    pub fn noise_psnr_gain_db(&self) -> Option<f64> {
        Some(self.noise_psnr_restored_db? - self.noise_psnr_input_db?)
    }

    pub fn common_psnr_gain_db(&self) -> Option<f64> {
        Some(self.common_psnr_restored_db? - self.common_psnr_input_db?)
    }
}

/// Renders, restores and scores one pair.
pub fn evaluate(spec: &PairSpec) -> Result<(PairResult, Evaluated), EvalError> {
    let (reference, rotated, people) = spec.render_with_people()?;
    let mut pipeline = Pipeline::new(spec.camera_model(), Default::default())?;
    let started = Instant::now();
    let restoration = pipeline.restore(&reference.image, &rotated.image, spec.commanded_deg)?;
    let ms = started.elapsed().as_secs_f64() * 1e3;
    let mut result = score(spec, &reference, &rotated, &restoration, ms);
    result.person_erased = person_erased(&reference, &rotated, &restoration, &people);
    Ok((
        result,
        Evaluated {
            reference,
            rotated,
            restoration,
        },
    ))
}

/// The inputs, truth and outputs of an evaluated pair.
#[derive(Debug)]
pub struct Evaluated {
    pub reference: SimFrame,
    pub rotated: SimFrame,
    pub restoration: Restoration,
}

/// Why a pair could not be evaluated.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("cannot build the simulated scene: {0}")]
    Scene(#[from] SceneError),
    #[error("the pipeline failed: {0}")]
    Pipeline(#[from] PipelineError),
}

/// The largest fraction of one person's pixels made wrong (shown right by
/// the corrected frame, more than [`metrics::WRONG_LEVELS`] off after
/// restoration), over the people of both frames, each in its own pixels.
pub fn person_erased(
    reference: &SimFrame,
    rotated: &SimFrame,
    r: &Restoration,
    people: &People,
) -> Option<f64> {
    let side = |corrected, restored, frame: &SimFrame, masks: &[GrayImage]| {
        masks
            .iter()
            .filter_map(|m| {
                metrics::MadeWrong::count(corrected, restored, &frame.truth.clean, m)
                    .fraction_erased()
            })
            .collect::<Vec<_>>()
    };
    side(
        &r.corrected_reference,
        &r.restored_reference,
        reference,
        &people.0,
    )
    .into_iter()
    .chain(side(
        &r.corrected_rotated,
        &r.restored_rotated,
        rotated,
        &people.1,
    ))
    .reduce(f64::max)
}

/// Scores a restoration against the truth.
///
/// Scoring rules:
/// - Noise masks are scored where the method can see them: reference noise
///   on the reference pixels the rotated frame also sees, rotated noise on the
///   rotated pixels the reference also sees (a blob with no twin in view
///   cannot be judged). Both frames are pooled.
/// - True moving pixels (reference coordinates) are the reference-frame
///   walker mask united with the rotated-frame walker mask mapped through
///   eq. 5–6 at the true angle, scored on the common view.
/// - "Noise called moving" takes the true noise at its own pixels and at its
///   twins, minus true walker pixels, on the common view.
/// - PSNR compares with the truth's clean frames: inside the true noise on
///   the reference (and, reported apart, on the rotated frame), and over the
///   pipeline's common view on the reference.
pub fn score(
    spec: &PairSpec,
    reference: &SimFrame,
    rotated: &SimFrame,
    r: &Restoration,
    ms: f64,
) -> PairResult {
    let f = spec.scene.focal_px;
    let (w, h) = (spec.scene.width, spec.scene.height);
    let theta = spec.true_deg.to_radians();
    let cv_ref = metrics::common_view(w, h, theta, f);
    let cv_rot = metrics::common_view(w, h, -theta, f);
    let truth_noise = &reference.truth.noise;

    let noise = MaskCounts::compare(&r.noise_reference, truth_noise, Some(&cv_ref))
        + MaskCounts::compare(&r.noise_rotated, truth_noise, Some(&cv_rot));

    let moving_truth = metrics::or(
        &reference.truth.moving,
        &metrics::rotated_mask_in_reference(&rotated.truth.moving, theta, f),
    );
    let moving = MaskCounts::compare(&r.moving, &moving_truth, Some(&cv_ref));

    let noise_twins = metrics::or(
        truth_noise,
        &metrics::rotated_mask_in_reference(truth_noise, theta, f),
    );
    let noise_not_moving = metrics::and(&metrics::and_not(&noise_twins, &moving_truth), &cv_ref);
    let noise_called_moving = {
        let n = metrics::count(&noise_not_moving);
        (n > 0)
            .then(|| metrics::count(&metrics::and(&noise_not_moving, &r.moving)) as f64 / n as f64)
    };

    let noise_ref = metrics::and(truth_noise, &cv_ref);
    let noise_rot = metrics::and(truth_noise, &cv_rot);
    let (clean_ref, clean_rot) = (&reference.truth.clean, &rotated.truth.clean);
    let noise_input = SquaredError::over_mask(&r.corrected_reference, clean_ref, &noise_ref);
    let noise_restored = SquaredError::over_mask(&r.restored_reference, clean_ref, &noise_ref);
    let rotated_input = SquaredError::over_mask(&r.corrected_rotated, clean_rot, &noise_rot);
    let rotated_restored = SquaredError::over_mask(&r.restored_rotated, clean_rot, &noise_rot);
    let common: &GrayImage = &r.common_view;

    PairResult {
        name: spec.name.clone(),
        commanded_deg: spec.commanded_deg,
        true_deg: spec.true_deg,
        estimated_deg: r.pan_deg,
        angle_error_deg: (r.pan_deg - spec.true_deg).abs(),
        noise_iou: noise.iou(),
        noise_precision: noise.precision(),
        noise_recall: noise.recall(),
        moving_recall: moving.recall(),
        moving_precision: moving.precision(),
        noise_called_moving,
        noise_psnr_input_db: noise_input.psnr(),
        noise_psnr_restored_db: noise_restored.psnr(),
        noise_psnr_rotated_input_db: rotated_input.psnr(),
        noise_psnr_rotated_restored_db: rotated_restored.psnr(),
        common_psnr_input_db: metrics::psnr_masked(&r.corrected_reference, clean_ref, common),
        common_psnr_restored_db: metrics::psnr_masked(&r.restored_reference, clean_ref, common),
        person_erased: None,
        ms,
    }
}

/// Medians over the pairs, and the worst angle error.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub pairs: usize,
    pub angle_error_deg_median: Option<f64>,
    pub angle_error_deg_max: Option<f64>,
    pub noise_iou_median: Option<f64>,
    pub noise_precision_median: Option<f64>,
    pub noise_recall_median: Option<f64>,
    pub moving_recall_median: Option<f64>,
    pub moving_precision_median: Option<f64>,
    pub noise_called_moving_median: Option<f64>,
    pub noise_psnr_gain_db_median: Option<f64>,
    pub common_psnr_gain_db_median: Option<f64>,
    pub ms_median: Option<f64>,
    pub targets: Vec<Target>,
    /// The largest person-erased figure over the pairs, and its pair.
    pub person_erased_max: Option<f64>,
    pub person_erased_worst_pair: Option<String>,
}

/// One of issue 4's targets and whether the medians meet it.
#[derive(Debug, Clone, Serialize)]
pub struct Target {
    pub metric: &'static str,
    pub goal: &'static str,
    pub value: Option<f64>,
    pub met: bool,
}

impl Summary {
    pub fn new(results: &[PairResult]) -> Summary {
        let med = |f: fn(&PairResult) -> Option<f64>| metrics::median(results.iter().filter_map(f));
        let angle_max = results.iter().map(|r| r.angle_error_deg).reduce(f64::max);
        let mut s = Summary {
            pairs: results.len(),
            angle_error_deg_median: med(|r| Some(r.angle_error_deg)),
            angle_error_deg_max: angle_max,
            noise_iou_median: med(|r| r.noise_iou),
            noise_precision_median: med(|r| r.noise_precision),
            noise_recall_median: med(|r| r.noise_recall),
            moving_recall_median: med(|r| r.moving_recall),
            moving_precision_median: med(|r| r.moving_precision),
            noise_called_moving_median: med(|r| r.noise_called_moving),
            noise_psnr_gain_db_median: med(PairResult::noise_psnr_gain_db),
            common_psnr_gain_db_median: med(PairResult::common_psnr_gain_db),
            ms_median: med(|r| Some(r.ms)),
            targets: Vec::new(),
            person_erased_max: None,
            person_erased_worst_pair: None,
        };
        if let Some(worst) = results
            .iter()
            .filter(|r| r.person_erased.is_some())
            .max_by(|a, b| {
                a.person_erased
                    .unwrap_or(0.0)
                    .total_cmp(&b.person_erased.unwrap_or(0.0))
            })
        {
            s.person_erased_max = worst.person_erased;
            s.person_erased_worst_pair = Some(worst.name.clone());
        }
        let at_most = |v: Option<f64>, goal: f64| v.is_some_and(|v| v <= goal);
        let at_least = |v: Option<f64>, goal: f64| v.is_some_and(|v| v >= goal);
        s.targets = vec![
            Target {
                metric: "angle error median (deg)",
                goal: "<= 0.02",
                value: s.angle_error_deg_median,
                met: at_most(s.angle_error_deg_median, 0.02),
            },
            Target {
                metric: "angle error max (deg)",
                goal: "<= 0.05",
                value: s.angle_error_deg_max,
                met: at_most(s.angle_error_deg_max, 0.05),
            },
            Target {
                metric: "noise PSNR gain median (dB)",
                goal: ">= 10",
                value: s.noise_psnr_gain_db_median,
                met: at_least(s.noise_psnr_gain_db_median, 10.0),
            },
            Target {
                metric: "common-view PSNR gain median (dB)",
                goal: ">= 0",
                value: s.common_psnr_gain_db_median,
                met: at_least(s.common_psnr_gain_db_median, 0.0),
            },
            Target {
                metric: "noise IoU median",
                goal: ">= 0.7",
                value: s.noise_iou_median,
                met: at_least(s.noise_iou_median, 0.7),
            },
            Target {
                metric: "moving recall median",
                goal: ">= 0.8",
                value: s.moving_recall_median,
                met: at_least(s.moving_recall_median, 0.8),
            },
            Target {
                metric: "noise called moving median",
                goal: "<= 0.05",
                value: s.noise_called_moving_median,
                met: at_most(s.noise_called_moving_median, 0.05),
            },
        ];
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::RgbImage;

    #[test]
    fn suite_covers_the_conditions() {
        let full = suite(false);
        assert_eq!(full.len(), 24);
        assert_eq!(suite(true).len(), 8);
        for p in &full {
            assert!((5.0..=6.0).contains(&p.commanded_deg.abs()), "{}", p.name);
            assert!((p.true_deg - p.commanded_deg).abs() <= MAX_PAN_ERROR_DEG);
            assert!((0.88..=1.12).contains(&p.rotated_gain));
        }
        assert!(
            full.iter().any(|p| p.commanded_deg < 0.0)
                && full.iter().any(|p| p.commanded_deg > 0.0)
        );
        assert!(full.iter().any(|p| p.scene.mud == 0) && full.iter().any(|p| p.scene.drops == 0));
        assert!(full.iter().any(|p| !p.scene.shading && p.scene.k1 == 0.0));
        // Seeds differ, so true angles differ.
        let mut errors: Vec<f64> = full.iter().map(|p| p.true_deg - p.commanded_deg).collect();
        errors.dedup();
        assert!(errors.len() > 20);
    }

    fn small_pair() -> (PairSpec, SimFrame, SimFrame) {
        let scene = SceneConfig {
            width: 320,
            height: 240,
            focal_px: 280.0,
            k1: 0.0,
            shading: false,
            drops: 4,
            mud: 3,
            walkers: 1,
            noise_sigma: 0.0,
            seed: 21,
            ..SceneConfig::default()
        };
        let spec = PairSpec::new("test", scene, 5.0, 1.0);
        let (reference, rotated) = spec.render().unwrap();
        (spec, reference, rotated)
    }

    /// A restoration that outputs `restored`/masks as given, in the
    /// pipeline's output shape.
    fn oracle(
        spec: &PairSpec,
        reference: &SimFrame,
        rotated: &SimFrame,
        restored: (RgbImage, RgbImage),
        noise: GrayImage,
        moving: GrayImage,
    ) -> Restoration {
        let (w, h) = (spec.scene.width, spec.scene.height);
        Restoration {
            pan_deg: spec.true_deg,
            thresholds: crate::pipeline::Thresholds {
                t1: 1.0,
                t1_low: 1.0,
                t2: 0.5,
            },
            // k1 = 0 and no shading: the raw frames are already corrected.
            corrected_reference: reference.image.clone(),
            corrected_rotated: rotated.image.clone(),
            restored_reference: restored.0,
            restored_rotated: restored.1,
            noise_reference: noise.clone(),
            noise_rotated: noise,
            moving,
            common_view: metrics::common_view(
                w,
                h,
                spec.true_deg.to_radians(),
                spec.scene.focal_px,
            ),
            regions: Vec::new(),
            timings: Default::default(),
        }
    }

    #[test]
    fn a_perfect_restoration_scores_perfectly() {
        let (spec, reference, rotated) = small_pair();
        let theta = spec.true_deg.to_radians();
        let moving = metrics::or(
            &reference.truth.moving,
            &metrics::rotated_mask_in_reference(&rotated.truth.moving, theta, spec.scene.focal_px),
        );
        assert!(metrics::count(&moving) > 100, "the walker is in view");
        let clean = (reference.truth.clean.clone(), rotated.truth.clean.clone());
        let r = oracle(
            &spec,
            &reference,
            &rotated,
            clean,
            reference.truth.noise.clone(),
            moving,
        );
        let s = score(&spec, &reference, &rotated, &r, 1.0);
        assert_eq!(s.angle_error_deg, 0.0);
        assert_eq!(
            (s.noise_iou, s.noise_precision, s.noise_recall),
            (Some(1.0), Some(1.0), Some(1.0))
        );
        assert_eq!(
            (s.moving_recall, s.moving_precision),
            (Some(1.0), Some(1.0))
        );
        assert_eq!(s.noise_called_moving, Some(0.0));
        assert_eq!(s.noise_psnr_restored_db, Some(metrics::PSNR_IDENTICAL_DB));
        assert!(
            s.noise_psnr_input_db.unwrap() < 35.0,
            "drops and mud hurt: {:?}",
            s.noise_psnr_input_db
        );
        assert_eq!(s.common_psnr_restored_db, Some(metrics::PSNR_IDENTICAL_DB));
        assert!(s.noise_psnr_gain_db().unwrap() > 10.0);
    }

    #[test]
    fn doing_nothing_scores_nothing() {
        let (spec, reference, rotated) = small_pair();
        let empty = GrayImage::new(320, 240);
        let inputs = (reference.image.clone(), rotated.image.clone());
        let r = oracle(&spec, &reference, &rotated, inputs, empty.clone(), empty);
        let s = score(&spec, &reference, &rotated, &r, 1.0);
        assert_eq!(
            (s.noise_iou, s.noise_precision, s.noise_recall),
            (Some(0.0), None, Some(0.0))
        );
        assert_eq!(s.moving_recall, Some(0.0));
        assert_eq!(s.noise_called_moving, Some(0.0));
        assert_eq!(s.noise_psnr_gain_db(), Some(0.0));
        assert_eq!(s.common_psnr_gain_db(), Some(0.0));
        // Calling everything moving: all the noise is called moving.
        let all = GrayImage::from_pixel(320, 240, image::Luma([255]));
        let inputs = (reference.image.clone(), rotated.image.clone());
        let r = oracle(
            &spec,
            &reference,
            &rotated,
            inputs,
            GrayImage::new(320, 240),
            all,
        );
        let s = score(&spec, &reference, &rotated, &r, 1.0);
        assert_eq!(s.noise_called_moving, Some(1.0));
        assert_eq!(s.moving_recall, Some(1.0));
        assert!(s.moving_precision.unwrap() < 0.2);
    }

    #[test]
    fn summary_medians_and_targets() {
        let mk = |e: f64, iou: Option<f64>| PairResult {
            name: "x".into(),
            commanded_deg: 5.0,
            true_deg: 5.0,
            estimated_deg: 5.0 + e,
            angle_error_deg: e,
            noise_iou: iou,
            noise_precision: None,
            noise_recall: None,
            moving_recall: Some(0.9),
            moving_precision: None,
            noise_called_moving: Some(0.0),
            noise_psnr_input_db: Some(20.0),
            noise_psnr_restored_db: Some(35.0),
            noise_psnr_rotated_input_db: None,
            noise_psnr_rotated_restored_db: None,
            common_psnr_input_db: Some(30.0),
            common_psnr_restored_db: Some(29.0),
            person_erased: Some(e),
            ms: 10.0,
        };
        let s = Summary::new(&[mk(0.01, Some(0.9)), mk(0.03, None), mk(0.06, Some(0.6))]);
        assert_eq!(s.angle_error_deg_median, Some(0.03));
        assert_eq!(s.angle_error_deg_max, Some(0.06));
        assert_eq!(s.noise_iou_median, Some(0.5 * (0.9 + 0.6)));
        assert_eq!(s.person_erased_max, Some(0.06));
        let met: Vec<bool> = s.targets.iter().map(|t| t.met).collect();
        // angle median 0.03 > 0.02 missed; max missed; PSNR gain 15 met; common −1 missed;
        // IoU 0.75 met; moving 0.9 met; noise-moving 0 met.
        assert_eq!(met, [false, false, true, false, true, true, true]);
    }
}
