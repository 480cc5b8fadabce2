//! The sequence suite of `wiperd eval --sequences`: simulated streams as the
//! daemon films them (home, pan, home, …), a restorer fed frame after frame,
//! and per-frame scores against the simulator's truth.
//!
//! Scoring rules (each frame in its own corrected pixels, the whole frame):
//! - noise IoU: the frame's noise mask against the true noise of that frame;
//! - moving recall: of this frame's people, the fraction called moving;
//! - noise called moving: of the true noise that is no person, the fraction
//!   called moving;
//! - PSNR inside the true noise, and over the view the two positions share
//!   (eq. 5–6 at the true pans of the frame and its neighbour);
//! - harm: of the pixels outside the true noise that the corrected frame
//!   showed right, the fraction the restoration made wrong
//!   ([`metrics::MadeWrong`]);
//! - person erased: per person, the fraction of its pixels made wrong; the
//!   largest over the people and frames;
//! - new drop: the frames from a drop's landing until the noise mask holds at
//!   least half of it.
//!
//! Medians are over the frames from the fifth on (warm-up excluded).

use super::metrics::{self, MadeWrong, MaskCounts, SquaredError};
use crate::pipeline::{CameraModel, Params, Pipeline, PipelineError};
use crate::stream::{FrameOutput, StreamFrame, StreamRestorer};
use image::{GrayImage, RgbImage};
use serde::Serialize;
use std::time::Instant;
use wiperd_hal::sim::scene::{Photo, SceneConfig, WalkerPath};
use wiperd_hal::sim::sequence::{LateDrop, Sequence, SequenceError, SequenceFrame, SequenceSpec};

/// Frames before this index are warm-up: left out of the medians.
pub const FIRST_SCORED_FRAME: u32 = 4;
/// A new drop counts as found once the noise mask holds this fraction of it.
pub const NEW_DROP_FOUND_RECALL: f64 = 0.5;

/// What a restorer gives for one frame, in that frame's corrected pixels.
#[derive(Debug, Clone)]
pub struct FrameResult {
    /// 0-based push count.
    pub index: u64,
    pub corrected: RgbImage,
    pub restored: RgbImage,
    pub noise: GrayImage,
    pub moving: GrayImage,
}

/// A restorer fed a stream, one raw frame at a time with its commanded
/// position; each pushed frame gets exactly one result, in push order, from
/// that push, a later one, or the flush.
pub trait SequenceRestorer {
    fn push(&mut self, image: &RgbImage, position_deg: f64) -> Result<Vec<FrameResult>, EvalError>;
    fn flush(&mut self) -> Result<Vec<FrameResult>, EvalError>;
}

/// Today's restoration, for comparison: each frame restored as the reference
/// of a pair with its predecessor (the first frame with its successor).
#[derive(Debug)]
pub struct PairRestorer {
    pipeline: Pipeline,
    previous: Option<(RgbImage, f64)>,
    pushed: u64,
}

impl PairRestorer {
    pub fn new(model: CameraModel, params: Params) -> Result<Self, PipelineError> {
        Ok(PairRestorer {
            pipeline: Pipeline::new(model, params)?,
            previous: None,
            pushed: 0,
        })
    }

    fn restore(
        &mut self,
        index: u64,
        frame: (&RgbImage, f64),
        other: (&RgbImage, f64),
    ) -> Result<FrameResult, EvalError> {
        let r = self.pipeline.restore(frame.0, other.0, other.1 - frame.1)?;
        Ok(FrameResult {
            index,
            corrected: r.corrected_reference,
            restored: r.restored_reference,
            noise: r.noise_reference,
            moving: r.moving,
        })
    }
}

impl SequenceRestorer for PairRestorer {
    fn push(&mut self, image: &RgbImage, position_deg: f64) -> Result<Vec<FrameResult>, EvalError> {
        let index = self.pushed;
        self.pushed += 1;
        let Some((prev, prev_pos)) = self.previous.take() else {
            self.previous = Some((image.clone(), position_deg));
            return Ok(Vec::new());
        };
        let mut out = Vec::with_capacity(2);
        if index == 1 {
            out.push(self.restore(0, (&prev, prev_pos), (image, position_deg))?);
        }
        out.push(self.restore(index, (image, position_deg), (&prev, prev_pos))?);
        self.previous = Some((image.clone(), position_deg));
        Ok(out)
    }

    fn flush(&mut self) -> Result<Vec<FrameResult>, EvalError> {
        // A lone frame has no partner: it passes through unaltered.
        if self.pushed == 1
            && let Some((image, _)) = self.previous.take()
        {
            let (w, h) = image.dimensions();
            return Ok(vec![FrameResult {
                index: 0,
                corrected: image.clone(),
                restored: image,
                noise: GrayImage::new(w, h),
                moving: GrayImage::new(w, h),
            }]);
        }
        Ok(Vec::new())
    }
}

/// Why a sequence could not be evaluated.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("cannot film the simulated sequence: {0}")]
    Sequence(#[from] SequenceError),
    #[error("the pipeline failed: {0}")]
    Pipeline(#[from] PipelineError),
    #[error("the restorer failed: {0}")]
    Restorer(String),
    #[error("the restorer gave {got} results for {pushed} frames")]
    Lost { got: usize, pushed: u32 },
}

/// The sequences: one condition each (issue 13's list), 640x480, f 560,
/// pans of 5°, σ 1.5. `quick` keeps fewer frames.
pub fn suite(quick: bool) -> Vec<SequenceSpec> {
    let frames = if quick { 8 } else { 12 };
    let base = SceneConfig {
        photo: Photo::China,
        width: 640,
        height: 480,
        focal_px: 560.0,
        k1: 0.0,
        shading: false,
        drops: 5,
        mud: 4,
        radius_px: (6.0, 20.0),
        walkers: 1,
        walker_speed_px_s: 60.0,
        noise_sigma: 1.5,
        max_pan_deg: 7.0,
        seed: 0,
    };
    let pan_deg = 5.0;
    let interval_s = 0.5;
    let scene = |photo, seed, drops, mud| SceneConfig {
        photo,
        seed,
        drops,
        mud,
        ..base.clone()
    };
    let seq = |name: &str, scene: SceneConfig| {
        let mut s = SequenceSpec::new(name, scene, frames, pan_deg);
        s.interval_s = interval_s;
        s
    };
    let walker = |x_px, velocity_px_s| WalkerPath {
        x_px,
        feet_px: 110.0,
        height_px: 95.0,
        velocity_px_s,
    };
    // The pan moves the scene right by about f·tan θ in the panned frame; a
    // person walking left that far per frame stands still in the image from
    // home to pan (and moves twice as far from pan to home).
    let with_pan = -base.focal_px * pan_deg.to_radians().tan() / interval_s;

    let mut slow = seq("slow-walker", scene(Photo::China, 2001, 5, 4));
    slow.walkers = vec![walker(-120.0, 8.0)];
    let mut pan_mover = seq("moves-with-pan", scene(Photo::China, 2002, 5, 4));
    pan_mover.walkers = vec![walker(250.0, with_pan)];
    let mut landing = seq("drop-lands", scene(Photo::Rocket, 2003, 4, 3));
    landing.late_drop = Some(LateDrop {
        frame: frames / 2,
        x: 420.0,
        y: 190.0,
        radius: 13.0,
    });
    let mut flicker = seq("flicker", scene(Photo::Rocket, 2004, 5, 4));
    flicker.flicker = 0.08;
    let mut pan_error = seq("pan-error", scene(Photo::China, 2005, 5, 4));
    pan_error.pan_error_deg = 0.15;
    let mut faint = seq("faint-drops-dark", scene(Photo::FallenLeaf, 2006, 8, 0));
    faint.gain = 0.35;
    faint.drop_strength = 0.3;
    let mut lens = seq("lens", scene(Photo::China, 2007, 5, 4));
    lens.scene.k1 = -0.1;
    lens.scene.shading = true;
    vec![slow, pan_mover, landing, flicker, pan_error, faint, lens]
}

pub fn camera_model(spec: &SequenceSpec) -> CameraModel {
    CameraModel {
        width: spec.scene.width,
        height: spec.scene.height,
        focal_px: spec.scene.focal_px,
        k1: spec.scene.k1,
        shading: spec.scene.shading,
    }
}

/// Scores of one frame. `None` where a score is undefined.
#[derive(Debug, Clone, Serialize)]
pub struct FrameScore {
    pub index: u32,
    pub commanded_deg: f64,
    pub true_deg: f64,
    pub noise_iou: Option<f64>,
    pub moving_recall: Option<f64>,
    /// Of the pixels called moving, the fraction on this frame's people (a
    /// ghost the model still holds, where a person stood, counts against
    /// it); `None` when nothing is called moving.
    pub moving_precision: Option<f64>,
    pub noise_called_moving: Option<f64>,
    pub noise_psnr_db: Option<f64>,
    pub common_psnr_db: Option<f64>,
    pub harm: Option<f64>,
    /// The largest fraction of one person's pixels made wrong in this frame.
    pub person_erased: Option<f64>,
    /// Of the drop that landed (when it has), the fraction in the noise mask.
    pub new_drop_recall: Option<f64>,
}

/// Scores one frame's result against its truth; `neighbour_deg` is the true
/// pan of the frame it pairs with (for the common view), `f` the focal
/// length in pixels.
pub fn score_frame(
    frame: &SequenceFrame,
    neighbour_deg: f64,
    f: f64,
    r: &FrameResult,
) -> FrameScore {
    let truth = &frame.frame.truth;
    let (w, h) = truth.noise.dimensions();
    let noise = MaskCounts::compare(&r.noise, &truth.noise, None);
    let moving = MaskCounts::compare(&r.moving, &truth.moving, None);
    let noise_only = metrics::and_not(&truth.noise, &truth.moving);
    let noise_called_moving = MaskCounts::compare(&r.moving, &noise_only, None).recall();
    let common = metrics::common_view(w, h, (neighbour_deg - truth.pan_deg).to_radians(), f);
    let harm = MadeWrong::count(
        &r.corrected,
        &r.restored,
        &truth.clean,
        &metrics::not(&truth.noise),
    );
    let person_erased = frame
        .people
        .iter()
        .filter_map(|p| {
            MadeWrong::count(&r.corrected, &r.restored, &truth.clean, p).fraction_erased()
        })
        .reduce(f64::max);
    FrameScore {
        index: frame.index,
        commanded_deg: frame.commanded_deg,
        true_deg: truth.pan_deg,
        noise_iou: noise.iou(),
        moving_recall: moving.recall(),
        moving_precision: moving.precision(),
        noise_called_moving,
        noise_psnr_db: SquaredError::over_mask(&r.restored, &truth.clean, &truth.noise).psnr(),
        common_psnr_db: metrics::psnr_masked(&r.restored, &truth.clean, &common),
        harm: harm.rate(),
        person_erased,
        new_drop_recall: MaskCounts::compare(&r.noise, &frame.new_noise, None).recall(),
    }
}

/// Medians over the scored frames, and the worst erasure.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SeqSummary {
    pub frames: usize,
    pub noise_iou: Option<f64>,
    pub moving_recall: Option<f64>,
    pub moving_precision: Option<f64>,
    pub noise_called_moving: Option<f64>,
    pub noise_psnr_db: Option<f64>,
    pub common_psnr_db: Option<f64>,
    pub harm: Option<f64>,
    /// The largest over all frames, warm-up included.
    pub person_erased_max: Option<f64>,
    /// Frames from a drop's landing until it was found; the frames left when
    /// it never was (with `new_drop_missed`).
    pub new_drop_frames: Option<u32>,
    pub new_drop_missed: bool,
    pub ms_per_frame: Option<f64>,
    pub targets: Vec<super::suite::Target>,
}

impl SeqSummary {
    /// From the frames of one or several sequences (`scores` in frame order
    /// per sequence).
    pub fn new<'a>(sequences: impl IntoIterator<Item = &'a [FrameScore]> + Clone) -> SeqSummary {
        let scored = || {
            sequences
                .clone()
                .into_iter()
                .flat_map(|s| s.iter().filter(|f| f.index >= FIRST_SCORED_FRAME))
        };
        let med = |g: fn(&FrameScore) -> Option<f64>| metrics::median(scored().filter_map(g));
        let mut s = SeqSummary {
            frames: scored().count(),
            noise_iou: med(|f| f.noise_iou),
            moving_recall: med(|f| f.moving_recall),
            moving_precision: med(|f| f.moving_precision),
            noise_called_moving: med(|f| f.noise_called_moving),
            noise_psnr_db: med(|f| f.noise_psnr_db),
            common_psnr_db: med(|f| f.common_psnr_db),
            harm: med(|f| f.harm),
            person_erased_max: sequences
                .clone()
                .into_iter()
                .flatten()
                .filter_map(|f| f.person_erased)
                .reduce(f64::max),
            ..SeqSummary::default()
        };
        for (frames, missed) in sequences.into_iter().filter_map(new_drop_latency) {
            s.new_drop_frames = Some(s.new_drop_frames.map_or(frames, |f| f.max(frames)));
            s.new_drop_missed |= missed;
        }
        s.targets = targets(&s);
        s
    }
}

/// Frames from a drop's landing until it was found, and whether it never
/// was (then the frames it was in view); `None` without a landing drop.
pub fn new_drop_latency(frames: &[FrameScore]) -> Option<(u32, bool)> {
    let landed = frames.iter().position(|f| f.new_drop_recall.is_some())?;
    let found = frames[landed..].iter().position(|f| {
        f.new_drop_recall
            .is_some_and(|r| r >= NEW_DROP_FOUND_RECALL)
    });
    Some(match found {
        Some(n) => (n as u32, false),
        None => ((frames.len() - landed) as u32, true),
    })
}

fn targets(s: &SeqSummary) -> Vec<super::suite::Target> {
    use super::suite::Target;
    let at_most = |v: Option<f64>, goal: f64| v.is_some_and(|v| v <= goal);
    let at_least = |v: Option<f64>, goal: f64| v.is_some_and(|v| v >= goal);
    let new_drop = s.new_drop_frames.map(f64::from);
    let mut t = vec![
        Target {
            metric: "noise IoU median",
            goal: ">= 0.9",
            value: s.noise_iou,
            met: at_least(s.noise_iou, 0.9),
        },
        Target {
            metric: "moving recall median",
            goal: ">= 0.9",
            value: s.moving_recall,
            met: at_least(s.moving_recall, 0.9),
        },
        Target {
            metric: "noise PSNR median (dB)",
            goal: ">= 32",
            value: s.noise_psnr_db,
            met: at_least(s.noise_psnr_db, 32.0),
        },
        Target {
            metric: "harm median",
            goal: "<= 1e-4",
            value: s.harm,
            met: at_most(s.harm, 1e-4),
        },
        Target {
            metric: "person erased, every frame",
            goal: "<= 0.02",
            value: s.person_erased_max,
            // No person in view at all is no evidence either way: met.
            met: s.person_erased_max.is_none_or(|v| v <= 0.02),
        },
    ];
    if new_drop.is_some() {
        t.push(Target {
            metric: "frames until a new drop is found",
            goal: "<= 2",
            value: new_drop,
            met: !s.new_drop_missed && at_most(new_drop, 2.0),
        });
    }
    t
}

/// A sequence filmed: its frames with truth.
#[derive(Debug)]
pub struct Filmed {
    pub spec: SequenceSpec,
    pub frames: Vec<SequenceFrame>,
}

/// Films every frame of a sequence.
pub fn film(spec: &SequenceSpec) -> Result<Filmed, EvalError> {
    let seq = Sequence::new(spec.clone())?;
    let frames = (0..seq.len()).map(|k| seq.frame(k)).collect();
    Ok(Filmed {
        spec: spec.clone(),
        frames,
    })
}

/// Feeds a filmed sequence to a restorer; the results in frame order and the
/// restorer's time per frame, milliseconds.
pub fn run(
    filmed: &Filmed,
    restorer: &mut dyn SequenceRestorer,
) -> Result<(Vec<FrameResult>, f64), EvalError> {
    let started = Instant::now();
    let mut results = Vec::with_capacity(filmed.frames.len());
    for f in &filmed.frames {
        results.extend(restorer.push(&f.frame.image, f.commanded_deg)?);
    }
    results.extend(restorer.flush()?);
    let ms = started.elapsed().as_secs_f64() * 1e3 / filmed.frames.len().max(1) as f64;
    let pushed = filmed.frames.len() as u32;
    if results.len() != filmed.frames.len()
        || results.iter().enumerate().any(|(i, r)| r.index != i as u64)
    {
        return Err(EvalError::Lost {
            got: results.len(),
            pushed,
        });
    }
    Ok((results, ms))
}

/// Scores a restorer's results on a filmed sequence.
pub fn score(filmed: &Filmed, results: &[FrameResult]) -> Vec<FrameScore> {
    let n = filmed.frames.len();
    filmed
        .frames
        .iter()
        .zip(results)
        .enumerate()
        .map(|(k, (frame, r))| {
            // The frame it pairs with: its predecessor, the first its successor.
            let other = if k == 0 { 1.min(n - 1) } else { k - 1 };
            let neighbour = filmed.frames[other].frame.truth.pan_deg;
            score_frame(frame, neighbour, filmed.spec.scene.focal_px, r)
        })
        .collect()
}

impl From<FrameOutput> for FrameResult {
    fn from(o: FrameOutput) -> FrameResult {
        FrameResult {
            index: o.index,
            corrected: o.corrected,
            restored: o.restored,
            noise: o.noise,
            moving: o.moving,
        }
    }
}

impl SequenceRestorer for StreamRestorer {
    fn push(&mut self, image: &RgbImage, position_deg: f64) -> Result<Vec<FrameResult>, EvalError> {
        let frame = StreamFrame {
            image,
            position_deg: Some(position_deg),
        };
        let out =
            StreamRestorer::push(self, frame).map_err(|e| EvalError::Restorer(e.to_string()))?;
        Ok(out.into_iter().map(FrameResult::from).collect())
    }

    fn flush(&mut self) -> Result<Vec<FrameResult>, EvalError> {
        Ok(StreamRestorer::flush(self)
            .into_iter()
            .map(FrameResult::from)
            .collect())
    }
}

/// The restorers the suite compares.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RestorerKind {
    /// The stateful stream restorer (src/stream).
    Stream,
    /// Each frame restored as a pair with its neighbour (today's method).
    Pair,
}

impl RestorerKind {
    /// In the order the table shows them; the first one makes the sheet.
    pub const ALL: [RestorerKind; 2] = [RestorerKind::Stream, RestorerKind::Pair];

    pub fn name(self) -> &'static str {
        match self {
            RestorerKind::Stream => "stream",
            RestorerKind::Pair => "pair",
        }
    }

    pub fn build(self, model: CameraModel) -> Result<Box<dyn SequenceRestorer>, EvalError> {
        Ok(match self {
            RestorerKind::Stream => Box::new(StreamRestorer::new(model, Params::default())?),
            RestorerKind::Pair => Box::new(PairRestorer::new(model, Params::default())?),
        })
    }
}

fn opt(v: Option<f64>, decimals: usize) -> String {
    v.map_or_else(|| "-".to_string(), |v| format!("{v:.decimals$}"))
}

fn opt_exp(v: Option<f64>) -> String {
    v.map_or_else(|| "-".to_string(), |v| format!("{v:.1e}"))
}

fn new_drop_cell(s: &SeqSummary) -> String {
    match (s.new_drop_frames, s.new_drop_missed) {
        (None, _) => "-".into(),
        (Some(n), false) => n.to_string(),
        (Some(n), true) => format!(">{}", n.saturating_sub(1)),
    }
}

/// The human-readable table: one row per sequence and restorer (medians over
/// frames from the fifth on), then each restorer's medians over every
/// sequence, beside the targets.
pub fn table(
    rows: &[(&str, &str, &SeqSummary)],
    overall: &[(&str, SeqSummary)],
    failures: &[(String, String)],
    seconds: f64,
) -> String {
    let mut s = format!(
        "{:<18} {:<8} {:>5} {:>6} {:>6} {:>6} {:>9} {:>8} {:>8} {:>7} {:>7} {:>6}\n",
        "sequence",
        "restorer",
        "IoU",
        "mvRec",
        "mvPrec",
        "n→mv",
        "noise dB",
        "view dB",
        "harm",
        "erased",
        "newDrop",
        "ms"
    );
    let row = |name: &str, restorer: &str, r: &SeqSummary| {
        format!(
            "{:<18} {:<8} {:>5} {:>6} {:>6} {:>6} {:>9} {:>8} {:>8} {:>7} {:>7} {:>6}\n",
            name,
            restorer,
            opt(r.noise_iou, 2),
            opt(r.moving_recall, 2),
            opt(r.moving_precision, 2),
            opt(r.noise_called_moving, 3),
            opt(r.noise_psnr_db, 1),
            opt(r.common_psnr_db, 1),
            opt_exp(r.harm),
            opt(r.person_erased_max, 3),
            new_drop_cell(r),
            opt(r.ms_per_frame, 0),
        )
    };
    for (name, restorer, r) in rows {
        s += &row(name, restorer, r);
    }
    for (name, e) in failures {
        s += &format!("{name:<27} FAILED: {e}\n");
    }
    s += &format!(
        "\nmedians over frames {}+ of every sequence ({seconds:.1} s); erased: the largest over all frames\n",
        FIRST_SCORED_FRAME + 1
    );
    for (restorer, r) in overall {
        s += &row("all", restorer, r);
    }
    for (restorer, r) in overall {
        s += &format!("\ntargets (issue 13), {restorer} ({} frames):\n", r.frames);
        for t in &r.targets {
            s += &format!(
                "  {:<36} {:>8}  goal {:<8} {}\n",
                t.metric,
                opt(t.value, 4),
                t.goal,
                if t.met { "met" } else { "MISSED" }
            );
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small_spec(frames: u32) -> SequenceSpec {
        let scene = SceneConfig {
            width: 320,
            height: 240,
            focal_px: 280.0,
            k1: 0.0,
            shading: false,
            drops: 3,
            mud: 2,
            radius_px: (5.0, 10.0),
            walkers: 1,
            noise_sigma: 0.0,
            seed: 31,
            ..SceneConfig::default()
        };
        let mut s = SequenceSpec::new("small", scene, frames, 5.0);
        s.walkers = vec![WalkerPath {
            x_px: -30.0,
            feet_px: 60.0,
            height_px: 60.0,
            velocity_px_s: 20.0,
        }];
        s
    }

    /// A result that is the truth itself, or the truth with `spoil` applied.
    fn oracle(f: &SequenceFrame, index: u64) -> FrameResult {
        let t = &f.frame.truth;
        FrameResult {
            index,
            // k1 = 0 and no shading: the raw frame is the corrected one.
            corrected: f.frame.image.clone(),
            restored: t.clean.clone(),
            noise: t.noise.clone(),
            moving: t.moving.clone(),
        }
    }

    #[test]
    fn the_truth_scores_perfectly() {
        let filmed = film(&small_spec(3)).unwrap();
        let results: Vec<_> = filmed
            .frames
            .iter()
            .enumerate()
            .map(|(i, f)| oracle(f, i as u64))
            .collect();
        for s in score(&filmed, &results) {
            assert_eq!(s.noise_iou, Some(1.0));
            assert_eq!(s.moving_recall, Some(1.0));
            assert_eq!(s.moving_precision, Some(1.0));
            assert_eq!(s.noise_called_moving, Some(0.0));
            assert_eq!(s.noise_psnr_db, Some(metrics::PSNR_IDENTICAL_DB));
            assert_eq!(s.common_psnr_db, Some(metrics::PSNR_IDENTICAL_DB));
            assert_eq!(s.harm, Some(0.0));
            assert_eq!(s.person_erased, Some(0.0));
            assert_eq!(s.new_drop_recall, None);
        }
    }

    #[test]
    fn painting_over_a_person_is_erasure_and_harm() {
        let filmed = film(&small_spec(2)).unwrap();
        let f = &filmed.frames[0];
        let mut r = oracle(f, 0);
        // The person's pixels become a flat grey far from what was there.
        let person = &f.people[0];
        let mut changed = 0u64;
        for ((out, t), m) in r
            .restored
            .pixels_mut()
            .zip(f.frame.truth.clean.pixels())
            .zip(person.pixels())
        {
            if m[0] == 255 {
                *out = image::Rgb(t.0.map(|v| if v < 128 { 255 } else { 0 }));
                changed += 1;
            }
        }
        assert!(changed > 300, "{changed}");
        let s = score_frame(f, filmed.frames[1].frame.truth.pan_deg, 280.0, &r);
        let erased = s.person_erased.unwrap();
        // All of it, but where drops or mud hid it from the input already.
        let hidden = metrics::count(&metrics::and(person, &f.frame.truth.noise)) as f64;
        let expected = 1.0 - hidden / changed as f64;
        assert!(
            erased <= expected + 1e-9 && erased > expected - 0.05,
            "{erased} vs {expected}"
        );
        let outside = metrics::count(&metrics::not(&f.frame.truth.noise)) as f64;
        let harm = s.harm.unwrap();
        assert!(
            harm > 0.9 * (changed as f64 - hidden) / outside && harm < 0.02,
            "{harm}"
        );
    }

    fn frame_score(index: u32, iou: f64, new_drop: Option<f64>) -> FrameScore {
        FrameScore {
            index,
            commanded_deg: 0.0,
            true_deg: 0.0,
            noise_iou: Some(iou),
            moving_recall: Some(1.0),
            moving_precision: Some(1.0),
            noise_called_moving: Some(0.0),
            noise_psnr_db: Some(30.0),
            common_psnr_db: Some(40.0),
            harm: Some(0.0),
            person_erased: Some(if index == 0 { 0.5 } else { 0.0 }),
            new_drop_recall: new_drop,
        }
    }

    #[test]
    fn summaries_skip_the_warm_up_but_not_for_erasure() {
        let frames: Vec<_> = (0..7)
            .map(|k| {
                frame_score(
                    k,
                    if k < FIRST_SCORED_FRAME {
                        0.0
                    } else {
                        0.1 * k as f64
                    },
                    None,
                )
            })
            .collect();
        let s = SeqSummary::new([frames.as_slice()]);
        assert_eq!(s.frames, 3);
        // Frames 4, 5, 6: IoU 0.4, 0.5, 0.6.
        assert!((s.noise_iou.unwrap() - 0.5).abs() < 1e-12);
        // Frame 0's erasure counts.
        assert_eq!(s.person_erased_max, Some(0.5));
        let erased = s
            .targets
            .iter()
            .find(|t| t.metric.starts_with("person"))
            .unwrap();
        assert!(!erased.met);
        assert!(
            s.targets
                .iter()
                .all(|t| !t.metric.starts_with("frames until"))
        );
    }

    #[test]
    fn new_drop_latency_counts_frames_from_the_landing() {
        let seq = |recalls: &[Option<f64>]| -> Vec<FrameScore> {
            recalls
                .iter()
                .enumerate()
                .map(|(k, &r)| frame_score(k as u32, 1.0, r))
                .collect()
        };
        assert_eq!(new_drop_latency(&seq(&[None, None])), None);
        // Lands at frame 2, found (recall >= 0.5) at frame 4: 2 frames.
        let a = seq(&[None, None, Some(0.0), Some(0.3), Some(0.6), Some(0.9)]);
        assert_eq!(new_drop_latency(&a), Some((2, false)));
        // Found in the frame it lands.
        let b = seq(&[None, Some(0.5), Some(0.1)]);
        assert_eq!(new_drop_latency(&b), Some((0, false)));
        // Never found: 3 frames in view, missed.
        let c = seq(&[None, Some(0.1), Some(0.2), Some(0.0)]);
        assert_eq!(new_drop_latency(&c), Some((3, true)));
        let s = SeqSummary::new([a.as_slice(), c.as_slice()]);
        assert_eq!((s.new_drop_frames, s.new_drop_missed), (Some(3), true));
        let t = s.targets.last().unwrap();
        assert_eq!(
            (t.metric, t.met),
            ("frames until a new drop is found", false)
        );
        let s = SeqSummary::new([a.as_slice(), b.as_slice()]);
        assert_eq!((s.new_drop_frames, s.new_drop_missed), (Some(2), false));
        assert!(s.targets.last().unwrap().met);
    }

    #[test]
    fn the_pair_restorer_gives_every_frame_one_result_in_order() {
        let filmed = film(&small_spec(4)).unwrap();
        let spec = &filmed.spec;
        let mut r = PairRestorer::new(camera_model(spec), Params::default()).unwrap();
        let first = r.push(&filmed.frames[0].frame.image, 0.0).unwrap();
        assert!(first.is_empty(), "the first frame waits for its partner");
        let (results, _) = run(
            &filmed,
            &mut PairRestorer::new(camera_model(spec), Params::default()).unwrap(),
        )
        .unwrap();
        assert_eq!(
            results.iter().map(|r| r.index).collect::<Vec<_>>(),
            [0, 1, 2, 3]
        );
        // Restoring is not the identity: the glass noise is found and filled.
        let scores = score(&filmed, &results);
        assert!(
            scores.iter().all(|s| s.noise_iou.unwrap() > 0.3),
            "{scores:?}"
        );
        // A lone frame passes through at the flush.
        let mut lone = PairRestorer::new(camera_model(spec), Params::default()).unwrap();
        assert!(
            lone.push(&filmed.frames[0].frame.image, 0.0)
                .unwrap()
                .is_empty()
        );
        let out = lone.flush().unwrap();
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].restored, filmed.frames[0].frame.image);
    }

    #[test]
    fn the_suite_holds_the_issues_conditions() {
        let s = suite(false);
        let names: Vec<&str> = s.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "slow-walker",
                "moves-with-pan",
                "drop-lands",
                "flicker",
                "pan-error",
                "faint-drops-dark",
                "lens"
            ]
        );
        for spec in &s {
            assert!(spec.frames >= 12 && spec.scene.width == 640 && spec.scene.focal_px == 560.0);
        }
        // The pan-mover's image displacement cancels the pan: f·tan 5° per frame.
        let mover = &s[1].walkers[0];
        let per_frame = mover.velocity_px_s * s[1].interval_s;
        assert!((per_frame + 560.0 * 5f64.to_radians().tan()).abs() < 1e-9);
        assert_eq!(s[3].flicker, 0.08);
        assert_eq!(s[4].pan_error_deg, 0.15);
        assert!(s[2].late_drop.is_some_and(|d| d.frame == s[2].frames / 2));
        assert!(s[6].scene.k1 != 0.0 && s[6].scene.shading);
    }
}
