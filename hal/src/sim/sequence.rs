//! Sequences of frames as the daemon's alternation films them: home, pan,
//! home, pan, …, one frame interval apart, each with its ground truth.
//!
//! Frame k is taken at scene time `k · interval_s`, commanded to the home
//! position (0°) when k is even and to `pan_deg` when it is odd (or, given a
//! position set, to its positions in turn). The pan unit
//! lands within ±`pan_error_deg` of the commanded position (drawn per frame);
//! the exposure varies by ±`flicker` around `gain` (drawn per frame). A drop
//! may land on the glass at a given frame: the truth noise of that frame and
//! the later ones includes it.

use super::rng::{Rng, derive_seed};
use super::scene::{Scene, SceneConfig, SceneError, SimFrame, Truth, WalkerPath};
use image::GrayImage;

/// A drop that lands on the glass during a sequence.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LateDrop {
    /// The first frame that shows it.
    pub frame: u32,
    /// Centre, ideal pixels from the top-left pixel.
    pub x: f64,
    /// Centre, ideal pixels, down from the top.
    pub y: f64,
    /// Ideal pixels.
    pub radius: f64,
}

/// What to film.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceSpec {
    /// Label in reports and progress lines.
    pub name: String,
    /// The scene (its `max_pan_deg` is widened to cover the pans if needed).
    pub scene: SceneConfig,
    /// Length, 2..=1000 frames.
    pub frames: u32,
    /// The second position, degrees (the first, home, is 0).
    pub pan_deg: f64,
    /// Seconds from one frame to the next.
    pub interval_s: f64,
    /// The pan unit's repeatability: the true pan is the commanded one within
    /// ± this, degrees.
    pub pan_error_deg: f64,
    /// Base exposure gain.
    pub gain: f32,
    /// Per-frame exposure variation: gain · (1 ± flicker).
    pub flicker: f32,
    /// Drops' darkening and highlight scale (1: as the scene builds them).
    pub drop_strength: f32,
    /// Scripted walker paths (the scene's seeded paths where empty).
    pub walkers: Vec<WalkerPath>,
    /// A drop that lands mid-sequence, if any.
    pub late_drop: Option<LateDrop>,
    /// Positions to cycle through instead of the alternation (frame k at
    /// `positions[k % len]`), degrees; empty: home and `pan_deg`. For
    /// calibration recordings, which want several angles.
    pub positions: Vec<f64>,
}

impl SequenceSpec {
    /// A sequence of `frames` frames alternating between 0 and `pan_deg`,
    /// half a second apart, with a steady exposure and an exact pan unit.
    pub fn new(
        name: impl Into<String>,
        scene: SceneConfig,
        frames: u32,
        pan_deg: f64,
    ) -> SequenceSpec {
        SequenceSpec {
            name: name.into(),
            scene,
            frames,
            pan_deg,
            interval_s: 0.5,
            pan_error_deg: 0.0,
            gain: 1.0,
            flicker: 0.0,
            drop_strength: 1.0,
            walkers: Vec::new(),
            late_drop: None,
            positions: Vec::new(),
        }
    }

    /// The commanded position of frame `k`, degrees.
    pub fn commanded_deg(&self, k: u32) -> f64 {
        if !self.positions.is_empty() {
            return self.positions[k as usize % self.positions.len()];
        }
        if k % 2 == 0 { 0.0 } else { self.pan_deg }
    }

    /// The largest commanded position either side, degrees.
    pub fn widest_deg(&self) -> f64 {
        self.positions
            .iter()
            .fold(self.pan_deg.abs(), |m, p| m.max(p.abs()))
    }
}

/// Why a sequence cannot be filmed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SequenceError {
    /// The scene itself cannot be built.
    #[error(transparent)]
    Scene(#[from] SceneError),
    /// Frames asked for (valid: 2..=1000).
    #[error("a sequence needs 2 to 1000 frames, got {0}")]
    BadLength(u32),
    /// Setting name, the range it must lie in, and the value asked for.
    #[error("{0} must be a finite number {1}, got {2}")]
    BadValue(&'static str, Bounds, f64),
    /// The late drop's frame, and the sequence's length: it would never land.
    #[error("late_drop.frame must be below the sequence's {1} frames, got {0}")]
    LateDropAfterEnd(u32, u32),
}

/// The range a spec's setting must lie in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bounds {
    /// Lower bound.
    pub min: f64,
    /// Whether the lower bound itself is excluded (a gain or interval of 0
    /// makes black frames or a frozen scene, not a sequence).
    pub above_min: bool,
    /// Upper bound, included.
    pub max: f64,
}

impl Bounds {
    fn contains(&self, v: f64) -> bool {
        v.is_finite() && (v > self.min || (!self.above_min && v == self.min)) && v <= self.max
    }
}

impl std::fmt::Display for Bounds {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.above_min {
            write!(f, "above {} and at most {}", self.min, self.max)
        } else {
            write!(f, "from {} to {}", self.min, self.max)
        }
    }
}

fn check(name: &'static str, v: f64, bounds: Bounds) -> Result<(), SequenceError> {
    if bounds.contains(v) {
        Ok(())
    } else {
        Err(SequenceError::BadValue(name, bounds, v))
    }
}

/// `0..=max`.
fn up_to(max: f64) -> Bounds {
    Bounds {
        min: 0.0,
        above_min: false,
        max,
    }
}

/// `(0, max]`.
fn positive_up_to(max: f64) -> Bounds {
    Bounds {
        min: 0.0,
        above_min: true,
        max,
    }
}

/// `-limit..=limit`.
fn within(limit: f64) -> Bounds {
    Bounds {
        min: -limit,
        above_min: false,
        max: limit,
    }
}

/// Every setting of `spec` in its range, the scene's own settings aside
/// (the scene checks those).
fn validate(spec: &SequenceSpec) -> Result<(), SequenceError> {
    if !(2..=1000).contains(&spec.frames) {
        return Err(SequenceError::BadLength(spec.frames));
    }
    check("pan_deg magnitude", spec.pan_deg.abs(), up_to(30.0))?;
    for p in &spec.positions {
        check("position magnitude", p.abs(), up_to(30.0))?;
    }
    check("interval_s", spec.interval_s, positive_up_to(3600.0))?;
    check("pan_error_deg", spec.pan_error_deg, up_to(2.0))?;
    check("gain", spec.gain as f64, positive_up_to(4.0))?;
    check("flicker", spec.flicker as f64, up_to(0.5))?;
    check("drop_strength", spec.drop_strength as f64, up_to(1.0))?;
    let (w, h) = (spec.scene.width as f64, spec.scene.height as f64);
    for walker in &spec.walkers {
        // Paths may start and end off the picture; they must be numbers.
        check("walker x_px", walker.x_px, within(1e6))?;
        check("walker feet_px", walker.feet_px, within(1e6))?;
        check(
            "walker height_px",
            walker.height_px,
            positive_up_to(4.0 * h),
        )?;
        check("walker velocity_px_s", walker.velocity_px_s, within(1e4))?;
    }
    if let Some(d) = spec.late_drop {
        if d.frame >= spec.frames {
            return Err(SequenceError::LateDropAfterEnd(d.frame, spec.frames));
        }
        check("late_drop.x", d.x, up_to(w - 1.0))?;
        check("late_drop.y", d.y, up_to(h - 1.0))?;
        check("late_drop.radius", d.radius, positive_up_to(200.0))?;
    }
    Ok(())
}

/// One frame of a sequence and everything known about it.
#[derive(Debug, Clone)]
pub struct SequenceFrame {
    /// Frame number k, from 0.
    pub index: u32,
    /// The position the daemon asked for, degrees.
    pub commanded_deg: f64,
    /// Scene time, seconds: k · `interval_s`.
    pub time_s: f64,
    /// Exposure gain of this frame, flicker included.
    pub gain: f32,
    /// The camera's frame and its truth (`truth.pan_deg`: where the pan
    /// unit really was).
    pub frame: SimFrame,
    /// One mask per walker, ideal pixels, in walker order.
    pub people: Vec<GrayImage>,
    /// 255 on the drop that landed during the sequence, once it has (empty
    /// before, and in sequences without one).
    pub new_noise: GrayImage,
}

/// A sequence ready to film: the scene before and after a drop lands.
#[derive(Debug)]
pub struct Sequence {
    spec: SequenceSpec,
    before: Scene,
    after: Option<(Scene, GrayImage)>,
    /// Per frame: true pan (degrees) and gain.
    draws: Vec<(f64, f32)>,
}

impl Sequence {
    /// Checks `spec` and builds its scenes; the per-frame pan errors and
    /// gains are drawn here, from the scene's seed.
    pub fn new(spec: SequenceSpec) -> Result<Sequence, SequenceError> {
        validate(&spec)?;
        let mut cfg = spec.scene.clone();
        cfg.max_pan_deg = cfg
            .max_pan_deg
            .max(spec.widest_deg() + spec.pan_error_deg + 0.5);
        cfg.walkers = cfg.walkers.max(spec.walkers.len() as u32);
        let before = Scene::new(cfg)?
            .with_walker_paths(&spec.walkers)
            .with_drop_strength(spec.drop_strength);
        let after = spec.late_drop.map(|d| {
            let seed = derive_seed(spec.scene.seed, 300);
            let scene = before.with_extra_drop(d.x, d.y, d.radius, seed);
            let only_new =
                GrayImage::from_fn(scene.config().width, scene.config().height, |x, y| {
                    let was = before.noise_mask().get_pixel(x, y)[0] == 255;
                    let is = scene.noise_mask().get_pixel(x, y)[0] == 255;
                    image::Luma([if is && !was { 255 } else { 0 }])
                });
            (scene, only_new)
        });
        let mut rng = Rng::new(derive_seed(spec.scene.seed, 301));
        let draws = (0..spec.frames)
            .map(|k| {
                let pan = spec.commanded_deg(k) + rng.range(-1.0, 1.0) * spec.pan_error_deg;
                let gain = spec.gain * (1.0 + spec.flicker * rng.range(-1.0, 1.0) as f32);
                (pan, gain)
            })
            .collect();
        Ok(Sequence {
            spec,
            before,
            after,
            draws,
        })
    }

    /// What is filmed.
    pub fn spec(&self) -> &SequenceSpec {
        &self.spec
    }

    /// Number of frames.
    pub fn len(&self) -> u32 {
        self.spec.frames
    }

    /// Never true for a built sequence (it has 2 frames at least).
    pub fn is_empty(&self) -> bool {
        self.spec.frames == 0
    }

    /// The scene frame `k` is filmed in, and the mask of the drop that
    /// landed (if it has).
    fn scene_at_frame(&self, k: u32) -> (&Scene, Option<&GrayImage>) {
        match (&self.after, self.spec.late_drop) {
            (Some((scene, new)), Some(d)) if k >= d.frame => (scene, Some(new)),
            _ => (&self.before, None),
        }
    }

    /// Only the camera's frame `k` (the cheap half of [`Sequence::frame`]).
    pub fn image(&self, k: u32) -> image::RgbImage {
        let (scene, _) = self.scene_at_frame(k);
        let (pan, gain) = self.draws[k as usize];
        let time = k as f64 * self.spec.interval_s;
        scene.render_image(pan, time, gain, self.noise_seed(k))
    }

    fn noise_seed(&self, k: u32) -> u64 {
        derive_seed(self.spec.scene.seed, 1000 + k as u64)
    }

    /// Frame `k` (0-based, below [`Sequence::len`]) with its truth.
    pub fn frame(&self, k: u32) -> SequenceFrame {
        let (scene, new) = self.scene_at_frame(k);
        let (pan, gain) = self.draws[k as usize];
        let time_s = k as f64 * self.spec.interval_s;
        let image = scene.render_image(pan, time_s, gain, self.noise_seed(k));
        let (truth, people): (Truth, _) = scene.truth_with_people(pan, time_s, gain);
        let (w, h) = truth.noise.dimensions();
        SequenceFrame {
            index: k,
            commanded_deg: self.spec.commanded_deg(k),
            time_s,
            gain,
            frame: SimFrame { image, truth },
            people,
            new_noise: new.cloned().unwrap_or_else(|| GrayImage::new(w, h)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small(frames: u32) -> SequenceSpec {
        let scene = SceneConfig {
            width: 160,
            height: 120,
            focal_px: 140.0,
            k1: 0.0,
            shading: false,
            drops: 2,
            mud: 1,
            radius_px: (4.0, 8.0),
            walkers: 1,
            noise_sigma: 0.0,
            seed: 5,
            ..SceneConfig::default()
        };
        SequenceSpec::new("small", scene, frames, 5.0)
    }

    fn count(m: &GrayImage) -> usize {
        m.as_raw().iter().filter(|&&p| p == 255).count()
    }

    #[test]
    fn frames_alternate_between_home_and_pan() {
        let mut spec = small(6);
        spec.pan_error_deg = 0.15;
        spec.flicker = 0.08;
        let seq = Sequence::new(spec).unwrap();
        for k in 0..6 {
            let f = seq.frame(k);
            let want = if k % 2 == 0 { 0.0 } else { 5.0 };
            assert_eq!(f.commanded_deg, want);
            assert!((f.frame.truth.pan_deg - want).abs() <= 0.15 + 1e-12);
            assert!((0.92..=1.08).contains(&f.gain), "{}", f.gain);
            assert_eq!(f.time_s, k as f64 * 0.5);
            // The image half equals the full frame's image.
            assert_eq!(seq.image(k), f.frame.image);
        }
        // The errors are drawn per frame, not once.
        let pans: Vec<f64> = (0..6)
            .map(|k| seq.frame(k).frame.truth.pan_deg - seq.spec().commanded_deg(k))
            .collect();
        assert!(pans.windows(2).any(|p| p[0] != p[1]), "{pans:?}");
    }

    #[test]
    fn a_late_drop_appears_in_the_truth_from_its_frame_on() {
        let mut spec = small(4);
        spec.late_drop = Some(LateDrop {
            frame: 2,
            x: 60.0,
            y: 50.0,
            radius: 7.0,
        });
        let seq = Sequence::new(spec).unwrap();
        let (f1, f2) = (seq.frame(1), seq.frame(2));
        assert_eq!(count(&f1.new_noise), 0);
        let n = count(&f2.new_noise);
        // About π·7² pixels (the drop is a little elliptic).
        assert!((100..=170).contains(&n), "{n}");
        assert_eq!(
            count(&f2.frame.truth.noise),
            count(&f1.frame.truth.noise) + n
        );
        assert_eq!(f2.new_noise.get_pixel(60, 50)[0], 255);
        // The camera sees it there too: the pixel changes once it has landed.
        assert_ne!(
            seq.frame(0).frame.image.get_pixel(60, 50),
            f2.frame.image.get_pixel(60, 50)
        );
    }

    #[test]
    fn a_scripted_walker_moves_as_told_and_has_its_own_mask() {
        let mut spec = small(3);
        spec.scene.walkers = 2;
        spec.pan_deg = 0.0;
        spec.walkers = vec![
            WalkerPath {
                x_px: -40.0,
                feet_px: 40.0,
                height_px: 60.0,
                velocity_px_s: 20.0,
            },
            WalkerPath {
                x_px: 40.0,
                feet_px: 40.0,
                height_px: 60.0,
                velocity_px_s: 0.0,
            },
        ];
        let seq = Sequence::new(spec).unwrap();
        let centre_x = |m: &GrayImage| {
            let (mut sum, mut n) = (0.0, 0.0);
            for (x, _, p) in m.enumerate_pixels() {
                if p[0] == 255 {
                    sum += x as f64;
                    n += 1.0;
                }
            }
            sum / n
        };
        let (a, b) = (seq.frame(0), seq.frame(2));
        assert_eq!(a.people.len(), 2);
        // 20 px/s for 1 s: 20 px to the right; the other stands still.
        let moved = centre_x(&b.people[0]) - centre_x(&a.people[0]);
        assert!((moved - 20.0).abs() < 2.5, "{moved}");
        assert!((centre_x(&b.people[1]) - centre_x(&a.people[1])).abs() < 0.5);
        assert!((centre_x(&a.people[0]) - (79.5 - 40.0)).abs() < 3.0);
        // The moving mask is the union of the people.
        for (i, p) in a.frame.truth.moving.as_raw().iter().enumerate() {
            let any = a.people.iter().any(|m| m.as_raw()[i] == 255);
            assert_eq!(*p == 255, any, "pixel {i}");
        }
    }

    #[test]
    fn faint_drops_differ_less_from_the_clean_frame() {
        let seq = |s: f32| {
            let mut spec = small(2);
            spec.scene.mud = 0;
            spec.drop_strength = s;
            Sequence::new(spec).unwrap().frame(0)
        };
        let error = |f: &SequenceFrame| {
            let t = &f.frame.truth;
            let mut e = 0.0;
            for ((a, b), m) in f
                .frame
                .image
                .pixels()
                .zip(t.clean.pixels())
                .zip(t.noise.pixels())
            {
                if m[0] == 255 {
                    e += (0..3)
                        .map(|k| (a[k] as f64 - b[k] as f64).abs())
                        .sum::<f64>();
                }
            }
            e
        };
        let (full, faint) = (seq(1.0), seq(0.2));
        assert_eq!(full.frame.truth.noise, faint.frame.truth.noise);
        assert!(
            error(&faint) < 0.7 * error(&full),
            "{} vs {}",
            error(&faint),
            error(&full)
        );
    }

    #[test]
    fn a_position_set_is_cycled_through() {
        let mut spec = small(5);
        spec.positions = vec![0.0, -3.0, 6.0];
        let seq = Sequence::new(spec).unwrap();
        let commanded: Vec<f64> = (0..5).map(|k| seq.frame(k).commanded_deg).collect();
        assert_eq!(commanded, vec![0.0, -3.0, 6.0, 0.0, -3.0]);
        assert_eq!(seq.spec().widest_deg(), 6.0);
        assert_eq!(seq.frame(2).frame.truth.pan_deg, 6.0);
        let mut bad = small(4);
        bad.positions = vec![0.0, 31.0];
        assert!(matches!(
            Sequence::new(bad),
            Err(SequenceError::BadValue("position magnitude", ..))
        ));
    }

    #[test]
    fn bad_specs_are_errors() {
        assert_eq!(
            Sequence::new(small(1)).unwrap_err(),
            SequenceError::BadLength(1)
        );
        let mut s = small(4);
        s.flicker = f32::NAN;
        assert!(matches!(
            Sequence::new(s),
            Err(SequenceError::BadValue("flicker", ..))
        ));
    }

    fn rejected(edit: impl Fn(&mut SequenceSpec)) -> SequenceError {
        let mut s = small(4);
        edit(&mut s);
        Sequence::new(s).expect_err("the spec should be refused")
    }

    #[test]
    fn a_zero_or_negative_gain_or_interval_is_refused_naming_the_field() {
        for gain in [0.0, -0.5, f32::NAN, f32::INFINITY] {
            let e = rejected(|s| s.gain = gain);
            assert!(matches!(e, SequenceError::BadValue("gain", ..)), "{e}");
            let line = e.to_string();
            assert!(
                line.starts_with("gain must be a finite number above 0"),
                "{line}"
            );
            assert!(!line.contains('\n'), "{line}");
        }
        for interval in [0.0, -1.0, f64::NAN] {
            let e = rejected(|s| s.interval_s = interval);
            assert!(
                matches!(e, SequenceError::BadValue("interval_s", ..)),
                "{e}"
            );
        }
        // The smallest positive values and the bounds themselves still film.
        for (gain, interval) in [(1e-3, 1e-3), (4.0, 3600.0)] {
            let mut s = small(2);
            s.gain = gain;
            s.interval_s = interval;
            assert!(Sequence::new(s).is_ok(), "gain {gain}, interval {interval}");
        }
        // Zero stays allowed where zero means "none": no flicker, exact pans,
        // clear water.
        let mut s = small(2);
        s.flicker = 0.0;
        s.pan_error_deg = 0.0;
        s.drop_strength = 0.0;
        assert!(Sequence::new(s).is_ok());
    }

    #[test]
    fn a_late_drop_or_walker_that_cannot_be_filmed_is_refused() {
        let drop = LateDrop {
            frame: 1,
            x: 60.0,
            y: 50.0,
            radius: 7.0,
        };
        assert_eq!(
            rejected(|s| s.late_drop = Some(LateDrop { frame: 4, ..drop })),
            SequenceError::LateDropAfterEnd(4, 4)
        );
        let cases: [(&str, LateDrop); 5] = [
            (
                "late_drop.radius",
                LateDrop {
                    radius: 0.0,
                    ..drop
                },
            ),
            (
                "late_drop.radius",
                LateDrop {
                    radius: f64::NAN,
                    ..drop
                },
            ),
            ("late_drop.x", LateDrop { x: 160.0, ..drop }),
            (
                "late_drop.x",
                LateDrop {
                    x: f64::NAN,
                    ..drop
                },
            ),
            ("late_drop.y", LateDrop { y: -1.0, ..drop }),
        ];
        for (field, bad) in cases {
            let e = rejected(|s| s.late_drop = Some(bad));
            assert!(
                matches!(e, SequenceError::BadValue(f, ..) if f == field),
                "{field}: {e}"
            );
        }
        let walker = WalkerPath {
            x_px: -40.0,
            feet_px: 40.0,
            height_px: 60.0,
            velocity_px_s: 20.0,
        };
        let cases: [(&str, WalkerPath); 4] = [
            (
                "walker height_px",
                WalkerPath {
                    height_px: 0.0,
                    ..walker
                },
            ),
            (
                "walker x_px",
                WalkerPath {
                    x_px: f64::INFINITY,
                    ..walker
                },
            ),
            (
                "walker feet_px",
                WalkerPath {
                    feet_px: f64::NAN,
                    ..walker
                },
            ),
            (
                "walker velocity_px_s",
                WalkerPath {
                    velocity_px_s: f64::NAN,
                    ..walker
                },
            ),
        ];
        for (field, bad) in cases {
            let e = rejected(|s| s.walkers = vec![walker, bad]);
            assert!(
                matches!(e, SequenceError::BadValue(f, ..) if f == field),
                "{field}: {e}"
            );
        }
    }
}
