//! The restoration pipeline: the paper's method, image in, image out, no I/O.
//!
//! Stages, in the order of the paper's Figure 2, each its own module:
//! [`shading`] (eq. 1–2), [`distortion`] (eq. 3–4), [`geometry`] and
//! [`registration`] (eq. 5–7), [`angle`] (eq. 8–10), [`extract`] (eq. 11),
//! [`judge`] (eq. 12–13, Tables 1–2) and [`removal`].
//!
//! [`Pipeline`] holds what depends only on the camera (correction tables,
//! scratch buffers) so that a daemon restoring pair after pair allocates once.

pub mod angle;
pub mod correction;
pub mod distortion;
pub mod extract;
pub mod geometry;
pub mod judge;
pub mod label;
pub mod morphology;
pub mod params;
pub mod registration;
pub mod removal;
pub mod shading;
pub(crate) mod simd;
mod stream_support;

use image::{GrayImage, RgbImage};
use serde::Serialize;
use std::time::Instant;

pub use params::{CameraModel, MAX_SIDE, Params};

/// What a region of the difference image was judged to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RegionKind {
    /// Adherent noise on the reference image.
    NoiseReference,
    /// Adherent noise on the rotated (transformed) image.
    NoiseRotated,
    /// A moving object.
    Moving,
}

/// Which frame a moving region belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameSide {
    Reference,
    Rotated,
    /// Cannot be told (for example the object's two positions overlap).
    Unknown,
}

/// One labelled region of the difference image, in reference coordinates.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Region {
    pub kind: RegionKind,
    /// `[x, y, w, h]` in reference pixels.
    pub bbox: [u32; 4],
    pub pixels: u32,
    /// Existence rate under the "noise on the reference image" hypothesis.
    pub e_reference: f32,
    /// Existence rate under the "noise on the rotated image" hypothesis.
    pub e_rotated: f32,
    /// For moving regions: the frame the object was in at this place.
    pub frame: Option<FrameSide>,
    /// For moving regions on the rotated frame: `[x, y, w, h]` in that
    /// frame's own pixels.
    pub bbox_rotated: Option<[u32; 4]>,
}

/// Milliseconds spent in each stage.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StageTimings {
    pub correction: f64,
    pub angle: f64,
    pub registration: f64,
    pub extraction: f64,
    pub judgment: f64,
    pub removal: f64,
    pub total: f64,
}

/// The thresholds a restoration used.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Thresholds {
    pub t1: f32,
    pub t1_low: f32,
    pub t2: f32,
}

/// Everything a restoration produces. Images are in corrected (undistorted,
/// shading-corrected) geometry, the input's size; each frame's images in that
/// frame's own pixels.
///
/// [`Pipeline::restore_into`] reuses one: its images are overwritten, not
/// allocated again, when the frame size stays the same.
#[derive(Debug, Clone, Default)]
pub struct Restoration {
    /// The estimated pan angle, degrees (the paper README's sign).
    pub pan_deg: f64,
    pub thresholds: Thresholds,
    pub corrected_reference: RgbImage,
    pub corrected_rotated: RgbImage,
    pub restored_reference: RgbImage,
    pub restored_rotated: RgbImage,
    /// 255 where adherent noise was found on the reference image.
    pub noise_reference: GrayImage,
    /// 255 where adherent noise was found on the rotated image (its pixels).
    pub noise_rotated: GrayImage,
    /// 255 where a moving object is, in either frame, reference coordinates.
    pub moving: GrayImage,
    /// 255 on the reference pixels that the rotated image also sees.
    pub common_view: GrayImage,
    pub regions: Vec<Region>,
    pub timings: StageTimings,
}

/// Why a pipeline cannot be built or run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PipelineError {
    /// A camera model, tunable or commanded angle out of its range.
    #[error(transparent)]
    Invalid(#[from] params::Invalid),
    #[error("images are {0}x{1} but the camera model is {2}x{3}")]
    SizeMismatch(u32, u32, u32, u32),
}

/// Iterations of the 3×3 opening that removes speckle from H. The paper used
/// two at its resolution; one keeps small drops at 640×480.
pub const OPENING_ITERATIONS: u32 = 1;
/// Dilation of the noise regions before filling (pixels), so that a drop's
/// faint contour goes with it (paper §2.6).
pub const FILL_DILATION_PX: u32 = 4;
/// Moving regions smaller than this fraction of the frame are specks, not
/// objects (about 60 pixels at 640×480).
pub const MIN_MOVER_FRACTION: f64 = 2e-4;
/// A raw channel at or above this is taken as clipped by the sensor.
pub const CLIP_LEVEL: u8 = 250;
/// Rows corrected per band: an even number (the next pyramid level halves
/// pairs of rows), small enough that a band of both frames stays in a
/// core's L2 cache (16 rows of 1280 f32 RGB pixels, two frames: 1 MB).
const CORRECTION_BAND_ROWS: usize = 16;

/// A restoration pipeline for one camera.
#[derive(Debug)]
pub struct Pipeline {
    model: CameraModel,
    params: Params,
    correction: correction::Correction,
    /// Pyramid, finest first; level 0 holds the corrected pair.
    levels: Vec<angle::Level>,
    scratch: angle::ScoreScratch,
    work: Workspace,
}

/// Full-frame buffers of one restoration, kept between calls: a daemon
/// restoring pair after pair neither allocates nor zeroes them again.
#[derive(Debug, Default)]
struct Workspace {
    ref_clipped: Vec<u8>,
    rot_clipped: Vec<u8>,
    transformed: Vec<f32>,
    common: Vec<u8>,
    unreliable: Vec<u8>,
    d: Vec<f32>,
    /// Region labels of H and of the dilated glass mask: lent to the stages
    /// that fill them and given back at the end, cleared region by region,
    /// so that 4 bytes a pixel are neither allocated nor zeroed each pair.
    labels: Vec<u32>,
    fill_labels: Vec<u32>,
}

impl Workspace {
    fn new(pixels: usize) -> Workspace {
        Workspace {
            ref_clipped: vec![0; pixels],
            rot_clipped: vec![0; pixels],
            transformed: vec![0.0; 3 * pixels],
            common: vec![0; pixels],
            unreliable: vec![0; pixels],
            d: vec![0.0; pixels],
            labels: vec![0; pixels],
            fill_labels: vec![0; pixels],
        }
    }
}

impl Pipeline {
    /// Builds the pipeline and its camera-dependent tables.
    pub fn new(model: CameraModel, params: Params) -> Result<Self, PipelineError> {
        model.validate()?;
        params.validate()?;
        let correction = correction::Correction::new(&model);
        // Coarsest level 120–240 pixels wide: enough texture for the grid
        // search, cheap enough to cover the whole range.
        let mut count = 1;
        while model.width >> count >= 120 && model.height >> count >= 60 {
            count += 1;
        }
        let mut levels = vec![angle::Level::default(); count];
        levels[0].resize(model.width, model.height, model.focal_px);
        // Which corrected pixels hold data depends on the camera only.
        levels[0].ref_valid.copy_from_slice(correction.valid());
        levels[0].rot_valid.copy_from_slice(correction.valid());
        for l in 1..count {
            let (finer, coarser) = levels.split_at_mut(l);
            coarser[0].downsample_from(&finer[l - 1]);
        }
        let mut scratch = angle::ScoreScratch::default();
        for (l, level) in levels.iter().enumerate() {
            scratch.reserve_for(level, angle::stride_for(level, l, count - 1));
        }
        Ok(Pipeline {
            model,
            params,
            correction,
            levels,
            scratch,
            work: Workspace::new((model.width * model.height) as usize),
        })
    }

    pub fn model(&self) -> &CameraModel {
        &self.model
    }

    pub fn params(&self) -> &Params {
        &self.params
    }

    /// Changes the thresholds and search range (for a configuration reload).
    pub fn set_params(&mut self, params: Params) -> Result<(), PipelineError> {
        params.validate()?;
        self.params = params;
        Ok(())
    }

    /// Restores a pair: `reference` taken first, `rotated` after panning by
    /// about `commanded_pan_deg`. Both raw (distorted, shaded) frames.
    pub fn restore(
        &mut self,
        reference: &RgbImage,
        rotated: &RgbImage,
        commanded_pan_deg: f64,
    ) -> Result<Restoration, PipelineError> {
        let mut out = Restoration::default();
        self.restore_into(reference, rotated, commanded_pan_deg, &mut out)?;
        Ok(out)
    }

    /// [`Self::restore`] into `out`, reusing its images: a daemon restoring
    /// pair after pair into the same [`Restoration`] neither allocates nor
    /// zeroes its frames. On error `out` is left as it was.
    pub fn restore_into(
        &mut self,
        reference: &RgbImage,
        rotated: &RgbImage,
        commanded_pan_deg: f64,
        out: &mut Restoration,
    ) -> Result<(), PipelineError> {
        let m = self.model;
        for img in [reference, rotated] {
            if img.dimensions() != (m.width, m.height) {
                return Err(PipelineError::SizeMismatch(
                    img.width(),
                    img.height(),
                    m.width,
                    m.height,
                ));
            }
        }
        params::check_pan_deg(commanded_pan_deg)?;
        let (w, h) = (m.width as usize, m.height as usize);
        let (cx, cy) = geometry::principal_point(m.width, m.height);
        let started = Instant::now();
        let mut timings = StageTimings::default();
        let mut lap = Instant::now();
        let mut stop = |slot: &mut f64| {
            *slot = lap.elapsed().as_secs_f64() * 1e3;
            lap = Instant::now();
        };

        // 1–2: shading and distortion, one fused resampling of both frames.
        let work = &mut self.work;
        for img in [
            &mut out.corrected_reference,
            &mut out.corrected_rotated,
            &mut out.restored_reference,
            &mut out.restored_rotated,
        ] {
            if img.dimensions() != (m.width, m.height) {
                *img = RgbImage::new(m.width, m.height);
            }
        }
        let (corrected_reference, corrected_rotated) =
            (&mut out.corrected_reference, &mut out.corrected_rotated);
        // A band of rows at a time, so that the next level's halving reads
        // them while they are still in cache.
        let height = m.height;
        for y0 in (0..height).step_by(CORRECTION_BAND_ROWS) {
            let y1 = (y0 + CORRECTION_BAND_ROWS as u32).min(height);
            let (l0, coarser) = self.levels.split_first_mut().expect("a level");
            let outs = [
                correction::Corrected {
                    rgb: &mut l0.reference,
                    rgb8: corrected_reference,
                    clipped: &mut work.ref_clipped,
                },
                correction::Corrected {
                    rgb: &mut l0.rotated,
                    rgb8: corrected_rotated,
                    clipped: &mut work.rot_clipped,
                },
            ];
            self.correction
                .apply_rows([reference, rotated], outs, CLIP_LEVEL, y0..y1);
            if let Some(l1) = coarser.first_mut() {
                l1.downsample_rows_from(l0, y0 / 2..y1 / 2);
            }
        }
        for l in 2..self.levels.len() {
            let (finer, coarser) = self.levels.split_at_mut(l);
            coarser[0].downsample_pixels_from(&finer[l - 1]);
        }
        stop(&mut timings.correction);

        // 5: the angle, each trial redoing positional and chromatic registration.
        let commanded = commanded_pan_deg.to_radians();
        let range = self.params.search_range_deg.to_radians();
        let estimate = angle::estimate(&self.levels, commanded, range, &mut self.scratch);
        let theta = estimate.map(|e| e.theta_rad).unwrap_or(commanded);
        stop(&mut timings.angle);

        // 3–4 at the estimated angle, full resolution. Eq. 7's gain is the
        // one the angle search measured at θ_opt on the finest level (over
        // the common view, on its sample grid), applied as the warp samples;
        // without an estimate, eq. 7 over every pixel of the view, after it.
        let l0 = &self.levels[0];
        let twins = geometry::Twins::new(theta, m.focal_px, cx, cy);
        let (map, inverse) = (twins.map, twins.inverse);
        let searched_gain = estimate.map(|e| e.gain);
        registration::warp_into_reference(
            &registration::WarpSource {
                rotated: &l0.rotated,
                rot_valid: &l0.rot_valid,
                rot_flags: &work.rot_clipped,
                ref_valid: &l0.ref_valid,
                width: m.width,
                height: m.height,
                map: &map,
                gain: searched_gain.unwrap_or(1.0),
            },
            registration::Warped {
                out: &mut work.transformed,
                common: &mut work.common,
                flags: &mut work.unreliable,
            },
        );
        let gain = match searched_gain {
            Some(g) => g,
            None => {
                let g =
                    registration::chromatic_gain(&l0.reference, &work.transformed, &work.common);
                work.transformed.iter_mut().for_each(|v| *v *= g);
                g
            }
        };
        stop(&mut timings.registration);

        // 6: D, thresholds, H.
        extract::difference(
            &l0.reference,
            &work.transformed,
            &work.common,
            &work.ref_clipped,
            &mut work.unreliable,
            &mut work.d,
        );
        let (transformed, common, unreliable, d) = (
            &work.transformed[..],
            &work.common[..],
            &work.unreliable[..],
            &work.d[..],
        );
        let (auto_t1, auto_low) = extract::auto_thresholds(d, common, w);
        let (t1, t1_low) = match self.params.t1 {
            Some(t) => (t, (0.5 * t).min(auto_low.max(0.5 * t))),
            None => (auto_t1, auto_low),
        };
        let extract::Extraction {
            mask: h_mask,
            labels,
            blobs,
        } = extract::extract(
            &extract::Difference {
                d,
                common,
                unreliable,
                width: w,
                height: h,
            },
            (t1, t1_low),
            OPENING_ITERATIONS,
            std::mem::take(&mut work.labels),
        );
        stop(&mut timings.extraction);

        // 7: existence rates, Table 2.
        let mut regions = label::Regions {
            labels,
            blobs,
            width: w,
            height: h,
        };
        let evidence = judge::Evidence {
            reference: &l0.reference,
            rotated: &l0.rotated,
            gain,
            transformed,
            d,
            h_mask: &h_mask,
            common,
            twins: &twins,
        };
        let rates = judge::existence_rates(&regions, &evidence);
        let t2 = self.params.t2.unwrap_or_else(|| judge::auto_t2(&rates));
        let kinds = rates
            .iter()
            .map(|&(a, b)| judge::decide(a, b, t2))
            .collect();
        let mut judgment = judge::Judgment::new(kinds, rates);
        for k in 0..regions.blobs.len() {
            let (kind, (a, b)) = (judgment.kinds[k], judgment.rates[k]);
            if kind == RegionKind::Moving || a.max(b) >= judge::E_CONFIDENT {
                continue;
            }
            let ratio = judge::raw_change_ratio(&regions, k, kind, &evidence);
            let side = judgment.side(k, &regions, &evidence);
            if judge::weak_noise_is_moving(kind, (a, b), ratio, side) {
                judgment.kinds[k] = RegionKind::Moving;
            }
        }
        judge::split_mixed(&mut regions, &mut judgment, &evidence);
        // Moving specks (unmatched slivers at drop rims, sensor outliers) are
        // neither reported nor filled: too small to be an object worth
        // reporting, and no evidence of noise either.
        let min_mover = ((w * h) as f64 * MIN_MOVER_FRACTION).ceil() as u32;
        let kinds = &judgment.kinds;
        let speck: Vec<bool> = (0..kinds.len())
            .map(|k| kinds[k] == RegionKind::Moving && regions.blobs[k].pixels < min_mover)
            .collect();
        let is = |want: RegionKind| {
            (0..kinds.len())
                .map(|k| kinds[k] == want && !speck[k])
                .collect::<Vec<bool>>()
        };
        let (is_ref_noise, is_rot_noise, is_moving) = (
            is(RegionKind::NoiseReference),
            is(RegionKind::NoiseRotated),
            is(RegionKind::Moving),
        );
        let (moving_rot, moving_rot_boxes) =
            removal::regions_in_rotated(&regions, &is_moving, &twins);
        out.regions.clear();
        for k in 0..regions.blobs.len() {
            let b = regions.blobs[k];
            if b.pixels == 0 || speck[k] {
                continue;
            }
            let kind = judgment.kinds[k];
            let frame = (kind == RegionKind::Moving).then(|| judgment.side(k, &regions, &evidence));
            out.regions.push(Region {
                kind,
                bbox: b.bbox(),
                pixels: b.pixels,
                e_reference: judgment.rates[k].0,
                e_rotated: judgment.rates[k].1,
                frame,
                bbox_rotated: if frame == Some(FrameSide::Rotated) {
                    moving_rot_boxes[k]
                } else {
                    None
                },
            });
        }
        stop(&mut timings.judgment);

        // 8: one glass mask for both frames, dilated, filled from the other view.
        let glass = removal::glass_mask(&regions, &is_ref_noise, &is_rot_noise, &twins);
        let mut to_fill = glass.clone();
        morphology::dilate(&mut to_fill, w, h, FILL_DILATION_PX);
        let moving = removal::selected_mask(&regions, &is_moving);
        let mut fill_labels = std::mem::take(&mut work.fill_labels);
        let fill_blobs = label::label_cleared(&to_fill, w, h, &mut fill_labels);
        out.restored_reference
            .copy_from_slice(&out.corrected_reference);
        removal::fill(
            removal::FillPlan {
                target: &mut out.restored_reference,
                other: &l0.rotated,
                other_valid: &l0.rot_valid,
                to_other: &map,
                gain,
                noise: &to_fill,
                noise_labels: &fill_labels,
                noise_blobs: &fill_blobs,
                exclude: &moving,
                other_moving: &moving_rot,
            },
            w,
            h,
        );
        out.restored_rotated.copy_from_slice(&out.corrected_rotated);
        removal::fill(
            removal::FillPlan {
                target: &mut out.restored_rotated,
                other: &l0.reference,
                other_valid: &l0.ref_valid,
                to_other: &inverse,
                gain: 1.0 / gain,
                noise: &to_fill,
                noise_labels: &fill_labels,
                noise_blobs: &fill_blobs,
                exclude: &moving_rot,
                other_moving: &moving,
            },
            w,
            h,
        );
        write_mask(&mut out.noise_reference, &glass, m.width, m.height);
        out.noise_rotated.clone_from(&out.noise_reference);
        write_mask(&mut out.moving, &moving, m.width, m.height);
        write_mask(&mut out.common_view, common, m.width, m.height);
        out.pan_deg = theta.to_degrees();
        out.thresholds = Thresholds { t1, t1_low, t2 };
        out.timings = timings;
        label::clear(&mut regions.labels, &regions.blobs, w);
        label::clear(&mut fill_labels, &fill_blobs, w);
        self.work.labels = regions.labels;
        self.work.fill_labels = fill_labels;
        stop(&mut out.timings.removal);
        out.timings.total = started.elapsed().as_secs_f64() * 1e3;
        Ok(())
    }
}

/// Rounds a 0–255 sample to the nearest byte, clamping. Adding 1.5·2²³
/// leaves the rounded integer in the low mantissa bits: plain float adds and
/// bit operations, which vectorise, where a saturating `as u8` does not.
#[inline]
#[allow(clippy::manual_clamp)] // `clamp` would keep NaN; `max` turns it into 0.
pub(crate) fn to_u8(v: f32) -> u8 {
    (v.max(0.0).min(255.0) + 12_582_912.0).to_bits() as u8
}

/// A 0/1 mask as an 8-bit image, 255 where set, into `img` (its buffer
/// reused when it has the size).
pub fn write_mask(img: &mut GrayImage, mask: &[u8], w: u32, h: u32) {
    if img.dimensions() != (w, h) {
        *img = GrayImage::new(w, h);
    }
    for (o, &v) in img.iter_mut().zip(mask) {
        *o = if v != 0 { 255 } else { 0 };
    }
}

#[cfg(test)]
mod synth;

#[cfg(test)]
mod tests {
    use super::synth::{Blob, Object, render};
    use super::*;

    const W: u32 = 320;
    const H: u32 = 240;
    const F: f64 = 280.0;

    fn pipeline() -> Pipeline {
        let model = CameraModel {
            width: W,
            height: H,
            focal_px: F,
            k1: 0.0,
            shading: false,
        };
        Pipeline::new(model, Params::default()).unwrap()
    }

    fn region_at(r: &Restoration, x: u32, y: u32) -> Option<&Region> {
        r.regions.iter().find(|g| {
            let [bx, by, bw, bh] = g.bbox;
            x >= bx && x < bx + bw && y >= by && y < by + bh
        })
    }

    #[test]
    fn pure_rotation_is_recovered_to_a_hundredth_of_a_degree() {
        let mut p = pipeline();
        for (truth, commanded) in [(5.13, 5.0), (-4.81, -5.0), (6.0, 5.75)] {
            let a = render(W, H, F, 0.0, &[], &[]);
            let b = render(W, H, F, f64::to_radians(truth), &[], &[]);
            let r = p.restore(&a, &b, commanded).unwrap();
            assert!(
                (r.pan_deg - truth).abs() < 0.01,
                "truth {truth}, estimated {}",
                r.pan_deg
            );
        }
    }

    #[test]
    fn the_estimated_angle_stays_inside_its_search_window() {
        // The truth outside the window: the estimate is the window's edge
        // nearest to it, never beyond (the grid rounds up to whole steps and
        // the refinement walks, which used to carry θ 0.5° past it).
        let mut p = pipeline();
        for (truth, commanded) in [(5.0, 0.0), (-3.0, 0.0), (3.5, 1.0), (-6.0, -4.0)] {
            let a = render(W, H, F, 0.0, &[], &[]);
            let b = render(W, H, F, f64::to_radians(truth), &[], &[]);
            let r = p.restore(&a, &b, commanded).unwrap();
            let range = p.params().search_range_deg;
            assert!(
                (r.pan_deg - commanded).abs() <= range + 1e-9,
                "truth {truth}, window {commanded} ± {range}: {}",
                r.pan_deg
            );
            let edge = commanded + range * (truth - commanded).signum();
            assert!(
                (r.pan_deg - edge).abs() < 0.05,
                "{} vs edge {edge}",
                r.pan_deg
            );
        }
    }

    #[test]
    fn a_drop_at_the_same_pixel_is_noise_on_the_right_image_for_both_signs() {
        let drop = Blob {
            x: 150.0,
            y: 120.0,
            radius: 9.0,
            rgb: [230.0, 235.0, 250.0],
        };
        let mut p = pipeline();
        for theta in [5.0f64, -5.0] {
            let a = render(W, H, F, 0.0, &[drop], &[]);
            let b = render(W, H, F, theta.to_radians(), &[drop], &[]);
            let r = p.restore(&a, &b, theta).unwrap();
            // On the reference: at the drop's pixel.
            let on_ref = region_at(&r, 150, 120).unwrap_or_else(|| {
                panic!("no region at the drop: {:?} {:?}", r.regions, r.thresholds)
            });
            assert_eq!(
                on_ref.kind,
                RegionKind::NoiseReference,
                "θ = {theta}: {on_ref:?}"
            );
            // Its twin: where the transformed image shows rotated pixel (150, 120).
            let inv = geometry::PanMap::inverse(theta.to_radians(), F, 159.5, 119.5);
            let (tx, ty) = inv.apply(150.0, 120.0).unwrap();
            let twin = region_at(&r, tx.round() as u32, ty.round() as u32).expect("a twin region");
            assert_eq!(twin.kind, RegionKind::NoiseRotated, "θ = {theta}: {twin:?}");
            assert!(
                !r.regions.iter().any(|g| g.kind == RegionKind::Moving),
                "{:?}",
                r.regions
            );
            // Both frames' noise masks cover the drop's raw pixels.
            assert_eq!(r.noise_reference.get_pixel(150, 120)[0], 255);
            assert_eq!(r.noise_rotated.get_pixel(150, 120)[0], 255);
            // The restored reference shows the scene there, not the drop.
            let clean = render(W, H, F, 0.0, &[], &[]);
            let (got, want) = (
                r.restored_reference.get_pixel(150, 120),
                clean.get_pixel(150, 120),
            );
            for c in 0..3 {
                assert!(
                    (got[c] as i32 - want[c] as i32).abs() <= 6,
                    "{got:?} vs {want:?}"
                );
            }
        }
    }

    #[test]
    fn a_pipeline_restores_pair_after_pair_as_a_fresh_one_would() {
        // Its buffers, and the restoration it writes into, are kept between
        // pairs: nothing of one pair may leak into the next.
        let drop = |x: f64, y: f64, radius: f64| Blob {
            x,
            y,
            radius,
            rgb: [230.0, 235.0, 250.0],
        };
        let walker = Object {
            azimuth: -0.05,
            elevation: 0.02,
            radius: 0.03,
            rgb: [200.0, 30.0, 40.0],
        };
        let pairs = [
            (
                5.0,
                vec![drop(150.0, 120.0, 12.0), drop(60.0, 60.0, 8.0)],
                0.01,
            ),
            (-5.0, vec![drop(250.0, 180.0, 10.0)], -0.1),
            (5.5, vec![], 0.0),
        ];
        let mut reused = pipeline();
        let mut got = Restoration::default();
        for (theta, drops, walked) in pairs {
            let moved = Object {
                azimuth: walker.azimuth + walked,
                ..walker
            };
            let a = render(W, H, F, 0.0, &drops, &[walker]);
            let b = render(W, H, F, f64::to_radians(theta), &drops, &[moved]);
            reused.restore_into(&a, &b, theta, &mut got).unwrap();
            let want = pipeline().restore(&a, &b, theta).unwrap();
            assert_eq!(got.pan_deg, want.pan_deg);
            assert_eq!(got.regions, want.regions);
            assert!(got.restored_reference == want.restored_reference);
            assert!(got.restored_rotated == want.restored_rotated);
            assert!(got.noise_reference == want.noise_reference);
            assert!(got.noise_rotated == want.noise_rotated);
            assert!(got.moving == want.moving);
            assert!(got.common_view == want.common_view);
            assert!(got.corrected_rotated == want.corrected_rotated);
        }
        // A refused pair leaves the last restoration as it was.
        let before = got.clone();
        let small = RgbImage::new(W / 2, H / 2);
        assert!(reused.restore_into(&small, &small, 5.0, &mut got).is_err());
        assert_eq!(got.regions, before.regions);
        assert!(got.restored_rotated == before.restored_rotated);
    }

    #[test]
    fn an_object_that_moved_by_itself_is_judged_moving() {
        let mut p = pipeline();
        let theta = 5f64.to_radians();
        // 0.06 rad ≈ 17 px of its own motion, against 24 px of pan shift.
        let before = Object {
            azimuth: -0.05,
            elevation: 0.02,
            radius: 0.03,
            rgb: [200.0, 30.0, 40.0],
        };
        let after = Object {
            azimuth: 0.01,
            ..before
        };
        let a = render(W, H, F, 0.0, &[], &[before]);
        let b = render(W, H, F, theta, &[], &[after]);
        let r = p.restore(&a, &b, 5.0).unwrap();
        let moving: Vec<&Region> = r
            .regions
            .iter()
            .filter(|g| g.kind == RegionKind::Moving)
            .collect();
        assert!(!moving.is_empty(), "{:?}", r.regions);
        assert!(
            r.regions.iter().all(|g| g.kind == RegionKind::Moving),
            "{:?}",
            r.regions
        );
        // The object's position in the reference frame is in the moving mask.
        let x = (F * (-0.05f64).tan() + 159.5).round() as u32;
        let y = (F * 0.02f64.tan() / (-0.05f64).cos() + 119.5).round() as u32;
        assert_eq!(r.moving.get_pixel(x, y)[0], 255);
    }

    #[test]
    fn to_u8_rounds_and_clamps() {
        for (v, want) in [
            (0.0, 0),
            (0.49, 0),
            (0.51, 1),
            (127.6, 128),
            (254.5, 254),
            (255.4, 255),
            (300.0, 255),
            (-7.0, 0),
            (f32::NAN, 0),
        ] {
            assert_eq!(to_u8(v), want, "{v}");
        }
    }

    #[test]
    fn bad_inputs_are_refused() {
        let model = CameraModel {
            width: W,
            height: H,
            focal_px: -1.0,
            k1: 0.0,
            shading: false,
        };
        assert!(matches!(
            Pipeline::new(model, Params::default()),
            Err(PipelineError::Invalid(params::Invalid {
                param: params::Param::FocalPx,
                ..
            }))
        ));
        let mut p = pipeline();
        let a = RgbImage::new(W, H);
        let small = RgbImage::new(W - 2, H);
        assert!(matches!(
            p.restore(&a, &small, 5.0),
            Err(PipelineError::SizeMismatch(..))
        ));
        assert!(matches!(
            p.restore(&a, &a, 45.0),
            Err(PipelineError::Invalid(params::Invalid {
                param: params::Param::PanDeg,
                ..
            }))
        ));
        assert!(matches!(
            p.restore(&a, &a, f64::NAN),
            Err(PipelineError::Invalid(params::Invalid {
                param: params::Param::PanDeg,
                ..
            }))
        ));
    }
}
