//! The stream's models together, and one frame restored from them.
//!
//! Per frame, at position k after a frame at position j:
//! 1. register the frame to k's scene model (small angle search), measure
//!    its exposure against it;
//! 2. glass evidence from this frame and the previous one
//!    ([`super::glass`]), and the glass mask from it;
//! 3. moving objects: what disagrees with k's model, outside the glass;
//! 4. fills of the glass from j's model (the other view), at this frame's
//!    exposure, never on or beside a moving object of this or a recent
//!    frame; noise no view covers is inpainted;
//! 5. the frame is learned into k's model.

use super::buffers::{abs_diff_box_means, box3_in_place, warp_rgb};
use super::fill;
use super::glass;
use super::masks::{
    Behind, drop_touched_regions, for_each_set, for_each_set_mut, fraction_set, grow_by_colour,
    label_scratch, movers_in, region_any, region_for_each, trim_half_contrast_rim, warp_nearest,
    warp_nearest_f32_where,
};
use super::scene::{self, MOVING_L1, SceneModel};
use super::{FrameOutput, FrameStatus, ResetReason, min_mover_pixels};
use crate::pipeline::geometry::{PanMap, principal_point};
use crate::pipeline::{FILL_DILATION_PX, FrameSide, RegionKind, Restoration, label, morphology};
use image::{GrayImage, RgbImage};
use multiversion::multiversion;

/// Frames after a moving object was seen at a pixel during which that pixel
/// is never replaced.
pub const RECENT_FRAMES: u8 = 2;
/// Margin around a moving object that is never replaced, pixels.
pub const PROTECT_MARGIN_PX: u32 = 5;
/// A moving object this close to a drop (pixels, from the glass mask) may
/// go on under it: the drop's noise region is kept whole. Objects are found
/// from 2 px off the glass (the registration's residue at its rim is no
/// object), and a silhouette is grown by a pixel: 4 px leaves 2 px of an
/// object's edge unseen.
pub const OCCLUSION_REACH_PX: u32 = 4;
/// A doubt (step 5 of [`Models::restore`]) stands only beside a glass region
/// that a moving object (this or the last frame) comes within this many
/// pixels of: an object the drop hides goes on beyond it, where it is found
/// (from 2 px off the glass, so that [`OCCLUSION_REACH_PX`] would do; the
/// rest is margin). Beside a drop no object comes near, what differs is the
/// drop's refracted view of something elsewhere (a distant walker), or the
/// drop itself.
pub const DOUBT_REACH_PX: u32 = 10;
/// A frame agrees with the other position's last frame (L1 over RGB
/// beyond its 3×3 range) below this: the same scene, no object.
pub const GHOST_AGREE_L1: f32 = 12.0;
/// A region that disagrees with its model is a ghost when at least this
/// fraction of it agrees with the other position's last frame: a slow
/// walker overlaps himself from frame to frame, but his leading and
/// trailing edges, and the limbs that swing, do not.
pub const GHOST_REGION_FRACTION: f64 = 0.85;
/// A region is judged a ghost or an object on its witnessed pixels, those
/// whose scene point the other position's last frame saw clear of its
/// glass (the glass is on the sensor, so the other frame's drop or mud
/// hides the same sensor pixels as this frame's): at least this fraction
/// of it must be witnessed. (Counted against, a witness behind mud kept a
/// slow walker's ghost there for dozens of frames.)
pub const GHOST_WITNESSED_FRACTION: f64 = 0.5;
/// [`mark_ghosts`]'s mark of a pixel whose witness is behind the glass.
const UNWITNESSED: u8 = 2;
/// Margin, pixels, of the boxes of [`SceneModel::start_held`] (the model's
/// pixels drift from visit to visit by the pan's repeat error).
pub const START_HELD_MARGIN_PX: u32 = 3;
/// Visits of its position after which a start-held box is let go, resolved
/// or not: an object standing there later is another's.
pub const START_HELD_VISITS: u32 = 20;
/// Disagreement with the model (as [`MOVING_L1`]) from which a pixel
/// joins a moving region that holds a pixel beyond [`MOVING_L1`]: an
/// object's parts that look like the scene behind them (clothes on a
/// texture of the same shade) go with the rest of the silhouette, while
/// the registration's speckle, with no strong pixel, stays out.
pub const MOVING_WEAK_L1: f32 = 15.0;
/// Radius of the closing of the glass mask, pixels: a drop over texture
/// is found as a speckled ring, closed into its disc (a closing does not
/// grow a region's outline, only fills its gaps).
pub const GLASS_CLOSING_PX: u32 = 3;
/// Glass regions smaller than this, pixels, are dropped: a speck a few
/// pixels wide is the residue of an edge or of a person's limb that
/// overlapped itself, not a drop (the smallest drop that matters covers a
/// disc of 2.5 px radius), and its fill ring would replace 100 pixels
/// around it (a walker's leg, in the lens sequence).
pub const MIN_GLASS_PIXELS: u32 = 20;
/// Pan positions modelled.
pub const MAX_POSITIONS: usize = 2;
/// An exposure change between consecutive frames beyond this factor is a
/// jump (a light switched on), not flicker.
pub const EXPOSURE_JUMP: f32 = 1.3;
/// More than this fraction of the view disagreeing with its model is a
/// scene jump (the camera was knocked).
pub const SCENE_JUMP_FRACTION: f64 = 0.4;
/// Two commanded positions this close are the same position, degrees.
const SAME_POSITION_DEG: f64 = 0.25;

/// The models and their scratch buffers, sized for one camera.
#[derive(Debug)]
pub struct Models {
    w: usize,
    h: usize,
    focal_px: f64,
    positions: Vec<SceneModel>,
    /// Glass evidence per sensor pixel ([`glass`]).
    evidence: Vec<u8>,
    /// Pairs of frames the evidence has seen.
    age: u32,
    /// The previous frame's angle, exposure and position (the frame itself
    /// is its position's `last`).
    prev_angle_rad: f64,
    prev_gain: f32,
    prev_position: usize,
    /// Frames left during which each pixel is protected from replacement.
    recent_moving: Vec<u8>,
    /// Scratch: a model resampled into the frame (becomes the model).
    here: Vec<f32>,
    valid: Vec<u8>,
    same: Vec<f32>,
    registered: Vec<f32>,
    tmp: Vec<f32>,
    glass: Vec<u8>,
    moving: Vec<u8>,
    protect: Vec<u8>,
    /// Scratch: what disagrees with the model (later: what is to be
    /// filled).
    disagree: Vec<u8>,
    /// Scratch: ghosts (later: doubts, then the fill sources' exclusion).
    ghost: Vec<u8>,
    /// Scratch: how each pixel is learned ([`scene::learn`]).
    learn_as: Vec<u8>,
    labels: Vec<u32>,
}

/// Why a frame cannot be restored from the models.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelBreak {
    Reset(ResetReason),
}

impl Models {
    pub fn new(w: u32, h: u32, focal_px: f64) -> Models {
        let n = (w * h) as usize;
        Models {
            w: w as usize,
            h: h as usize,
            focal_px,
            positions: Vec::new(),
            evidence: vec![0; n],
            age: 0,
            prev_angle_rad: 0.0,
            prev_gain: 1.0,
            prev_position: 0,
            recent_moving: vec![0; n],
            here: vec![0.0; 3 * n],
            valid: vec![0; n],
            same: vec![0.0; n],
            registered: vec![0.0; n],
            tmp: vec![0.0; n],
            glass: vec![0; n],
            moving: vec![0; n],
            protect: vec![0; n],
            disagree: vec![0; n],
            ghost: vec![0; n],
            learn_as: vec![0; n],
            labels: vec![0; n],
        }
    }

    /// Bytes held by the models and their scratch buffers.
    pub fn bytes(&self) -> usize {
        let n = self.w * self.h;
        self.positions.iter().map(SceneModel::bytes).sum::<usize>()
            + MAX_POSITIONS.saturating_sub(self.positions.len()) * (12 * n + n + 3 * n)
            + self.evidence.len()
            + self.recent_moving.len()
            + 4 * self.here.len()
            + self.valid.len()
            + 4 * (self.same.len() + self.registered.len() + self.tmp.len())
            + self.glass.len()
            + self.moving.len()
            + self.protect.len()
            + self.disagree.len()
            + self.ghost.len()
            + self.learn_as.len()
            + 4 * self.labels.len()
    }

    /// Drops everything learned.
    pub fn clear(&mut self) {
        self.positions.clear();
        self.evidence.fill(0);
        self.recent_moving.fill(0);
        self.age = 0;
    }

    /// Whether a frame at `position_deg` after the previous frame can be
    /// restored from the models.
    pub fn ready_for(&self, position_deg: f64) -> bool {
        self.age > 0
            && self
                .position_of(position_deg)
                .is_some_and(|k| k != self.prev_position)
    }

    fn position_of(&self, position_deg: f64) -> Option<usize> {
        self.positions
            .iter()
            .position(|m| (m.position_deg - position_deg).abs() < SAME_POSITION_DEG)
    }

    fn map(&self, theta_rad: f64) -> PanMap {
        let (cx, cy) = principal_point(self.w as u32, self.h as u32);
        PanMap::new(theta_rad, self.focal_px, cx, cy)
    }

    /// Position `k`'s model as a frame `delta` further sees it, into `here`
    /// (and where it has data into `valid`).
    fn model_into_here(&mut self, k: usize, delta: f64) {
        let to_model = self.map(-delta);
        let size = (self.w, self.h);
        warp_rgb(
            &self.positions[k].rgb,
            &to_model,
            1.0,
            size,
            &mut self.here,
            &mut self.valid,
        );
    }

    /// Starts the models from a chain's first pair, restored by the pair
    /// pipeline: each frame is its position's first model, the pair's
    /// moving objects not learned.
    pub fn start_from_pair(&mut self, r: &Restoration, reference_deg: f64, rotated_deg: f64) {
        self.clear();
        let (w, h) = (self.w, self.h);
        let theta = r.pan_deg.to_radians();
        let reference = r.corrected_reference.as_raw();
        let rotated = r.corrected_rotated.as_raw();
        let mut a = SceneModel::new(reference_deg, 0.0, reference, 1.0);
        for (f, &m) in a.foreground.iter_mut().zip(r.moving.iter()) {
            *f = u8::from(m != 0);
        }
        // The reference as the rotated frame sees it: its exposure, and the
        // first pair's glass evidence.
        warp_rgb(
            reference,
            &self.map(-theta),
            1.0,
            (w, h),
            &mut self.here,
            &mut self.valid,
        );
        self.glass.fill(0);
        let gain =
            scene::exposure_gain(rotated, &self.here, &self.valid, &self.glass, w).unwrap_or(1.0);
        let mut b = SceneModel::new(rotated_deg, theta, rotated, gain);
        warp_nearest(&a.foreground, &self.map(-theta), w, h, &mut b.foreground);
        // Each frame's own movers are not scene: the other view, which saw
        // the scene there, stands in for them in the model (otherwise the
        // model holds a slow walker where he stood, and each position's
        // ghost test defers to the other's objects, which hold him too).
        // Where the pair could not tell which frame an object was in,
        // neither view saw the scene: the model keeps what it has.
        let movers_in = |side| {
            r.regions
                .iter()
                .filter(move |g| g.kind == RegionKind::Moving && g.frame == Some(side))
        };
        // `here` still holds the reference as the rotated frame sees it.
        for bbox in movers_in(FrameSide::Rotated).filter_map(|g| g.bbox_rotated) {
            replace_in_box(&mut b.rgb, &self.here, &self.valid, &b.foreground, bbox, w);
        }
        let to_rotated = self.map(theta);
        warp_rgb(
            rotated,
            &to_rotated,
            1.0 / gain,
            (w, h),
            &mut self.here,
            &mut self.valid,
        );
        for region in movers_in(FrameSide::Reference) {
            replace_in_box(
                &mut a.rgb,
                &self.here,
                &self.valid,
                &a.foreground,
                region.bbox,
                w,
            );
        }
        // The pair's objects: where one overlapped itself from one frame to
        // the other, neither view saw the scene and each model holds the
        // object; where the pair was wrong, the model holds the other view.
        a.start_held = boxes_of(&a.foreground, &mut self.labels, (w, h));
        b.start_held = boxes_of(&b.foreground, &mut self.labels, (w, h));
        self.positions = vec![a, b];
        self.ghost.fill(0);
        let level = glass::brightness_level(rotated);
        self.vote_glass(rotated, reference, 1.0 / gain, (theta, 0.0), level);
        // No glass mask is made from one pair: the next frame's votes judge
        // their twins by the evidence alone.
        self.ghost.fill(0);
        self.prev_angle_rad = theta;
        self.prev_gain = gain;
        self.prev_position = 1;
    }

    /// One pair's glass votes: this frame (`frame`, at angle `angle`) against
    /// the previous one (`prev`, at `prev_angle`, brightness times
    /// `prev_scale` to match); `self.glass` holds the pixels where something
    /// arrived ([`glass::PairMeasurements::arrived`]), `self.ghost` the
    /// previous frame's glass mask (0/1; all 0 for a chain's first pair);
    /// `level` is the frame's [`glass::brightness_level`].
    fn vote_glass(
        &mut self,
        frame: &[u8],
        prev: &[u8],
        prev_scale: f32,
        (angle, prev_angle): (f64, f64),
        level: f32,
    ) {
        let (w, h) = (self.w, self.h);
        // The earlier frame's glass is its mask (`ghost` on entry), not the
        // raw evidence alone: a drop's evidence is speckled inside (its
        // refracted view changes with the pan), and a pixel whose twin fell
        // in a gap would vote glass-like on the drop's difference: a false
        // drop one pan away from the real one, hiding its only clean view.
        let (to_prev, from_prev) = (self.map(prev_angle - angle), self.map(angle - prev_angle));
        // Only whether the twin's evidence reaches glass::GLASS_AT counts
        // (glass::update_evidence): the earlier frame's glass as that value,
        // 0 elsewhere, is a sparse mask, whose warp passes most of the frame
        // by (a nearest warp maps 0 to 0, so thresholding after it is the
        // same).
        for (g, &e) in self.ghost.iter_mut().zip(&self.evidence) {
            let held = (*g != 0) | (e >= glass::GLASS_AT);
            *g = if held { glass::GLASS_AT } else { 0 };
        }
        warp_nearest(&self.ghost, &to_prev, w, h, &mut self.protect);
        // Unregistered: the same sensor pixel.
        abs_diff_box_means(frame, prev, prev_scale, (w, h), &mut self.same);
        // Registered: the same scene point, tolerant of the registration's
        // sub-pixel error at the texture's edges, as the moving objects'
        // test is. Resampled a row at a time: `here` keeps the model.
        // Both ways: this frame's pixel against the earlier frame's range,
        // and the earlier frame's sample against this frame's range. Where
        // the earlier frame has data goes to `moving`, scratch until the
        // moving objects are found, so that `valid` keeps the model's.
        scene::registered_disagreement(
            frame,
            scene::Resampled {
                src: prev,
                to_src: &self.map(prev_angle - angle),
                scale: prev_scale,
            },
            (w, h),
            &mut self.moving,
            &mut self.registered,
        );
        // `ghost` holds where the views agree at this very pixel, before
        // the smoothing spreads a drop's difference onto the scene around
        // it ([`trim_agreeing_rim`]).
        let agree = glass::AGREE_L1 * level;
        for (a, &r) in self.ghost.iter_mut().zip(&self.registered) {
            *a = u8::from(r < agree);
        }
        box3_in_place(&mut self.registered, &mut self.tmp, w, h);
        // At each pixel's twins: the evidence at the earlier frame's pixel
        // that saw its scene point, and the registered difference at the
        // later frame's pixel that sees what the earlier frame saw here.
        // The twins' differences are read only where this pixel's own
        // difference is large enough to count ([`glass::needs_twin`]).
        warp_nearest_f32_where(
            &self.registered,
            &from_prev,
            (w, h),
            &mut self.tmp,
            glass::twin_wanted(&self.registered, level),
        );
        glass::update_evidence(
            &mut self.evidence,
            glass::PairMeasurements {
                same: &self.same,
                registered: &self.registered,
                twin_registered: &self.tmp,
                valid: &self.moving,
                twin_evidence: &self.protect,
                arrived: &self.glass,
                level,
            },
        );
        self.age += 1;
    }

    /// Restores `frame` (corrected RGB8) taken at `position_deg`, which
    /// [`Self::ready_for`] accepted. A restored frame becomes its
    /// position's last frame by buffer: `frame` then holds the one it
    /// replaces (stale pixels, the frame's size, for the next correction);
    /// on a break it is left as it was.
    pub fn restore(
        &mut self,
        frame: &mut RgbImage,
        position_deg: f64,
        index: u64,
    ) -> Result<FrameOutput, ModelBreak> {
        let (w, h) = (self.w, self.h);
        let cur = frame.as_raw();
        let k = self
            .position_of(position_deg)
            .expect("ready_for accepted the position");
        let j = self.prev_position;

        // 1. Registration and exposure, glass and recent movers left out.
        for ((s, &e), &r) in self
            .protect
            .iter_mut()
            .zip(&self.evidence)
            .zip(&self.recent_moving)
        {
            *s = u8::from((e | r) != 0);
        }
        let model_angle = self.positions[k].angle_rad;
        let delta = scene::register(
            cur,
            &self.positions[k].rgb,
            &self.protect,
            (w, h),
            self.focal_px,
        )
        .ok_or(ModelBreak::Reset(ResetReason::SceneJump))?;
        let angle = model_angle + delta;
        let (prev_angle, prev_gain) = (self.prev_angle_rad, self.prev_gain);
        self.model_into_here(k, delta);
        let gain = scene::exposure_gain(cur, &self.here, &self.valid, &self.protect, w)
            .filter(|g| {
                let ratio = g / prev_gain;
                ratio < EXPOSURE_JUMP && ratio > 1.0 / EXPOSURE_JUMP
            })
            .ok_or(ModelBreak::Reset(ResetReason::ExposureJump))?;

        // 2. What disagrees with this position's model (a moving object, a
        // drop too new for the model, or a ghost the model still holds).
        scene::disagreement(
            cur,
            &self.here,
            Some(&self.valid),
            gain,
            (w, h),
            &mut self.tmp,
        );
        // `learn_as` holds the weak disagreement until step 4.
        strong_and_weak(&self.tmp, &mut self.disagree, &mut self.learn_as);
        let disagreeing = fraction_set(&self.disagree);
        let in_view = fraction_set(&self.valid).max(1e-9);
        if disagreeing > SCENE_JUMP_FRACTION * in_view {
            return Err(ModelBreak::Reset(ResetReason::SceneJump));
        }

        // 3. Glass: this frame against the previous one. A pixel that
        // disagrees with its model now but agreed at the same sensor pixel
        // in the previous frame is something that arrived there: not
        // glass-like in this pair (an object whose motion cancels the pan
        // arrives at new sensor pixels every other frame; a drop does not).
        // (The previous frame's disagreement is taken as its moving objects.)
        // So is a pixel whose scene point the previous frame saw as an
        // object: its registered difference is that object, which has left
        // (the sky behind it agrees at the same sensor pixel, as at glass).
        // (Kept for the glass outline, the doubts and the fills, so that
        // `moving` is scratch until the moving objects are found.)
        let mut last_objects = vec![0u8; w * h];
        warp_nearest(
            &self.positions[j].foreground,
            &self.map(prev_angle - angle),
            w,
            h,
            &mut last_objects,
        );
        arrived(
            &mut self.glass,
            &self.disagree,
            &self.positions[j].foreground,
            &last_objects,
        );
        let prev = std::mem::take(&mut self.positions[j].last);
        // The frame's brightness, measured once for every test it scales.
        let level = glass::brightness_level(cur);
        self.vote_glass(cur, &prev, gain / prev_gain, (angle, prev_angle), level);
        self.positions[j].last = prev;
        glass::glass_mask(&self.evidence, &mut self.glass);
        trim_agreeing_rim(&mut self.glass, &self.ghost, &mut self.protect, w, h);
        // A drop's evidence is speckled inside (its refracted view changes
        // with the pan): closed, then its holes filled.
        morphology::dilate(&mut self.glass, w, h, GLASS_CLOSING_PX);
        morphology::erode(&mut self.glass, w, h, GLASS_CLOSING_PX);
        glass_regions(&mut self.glass, &mut self.labels, w, h);
        let to_prev = self.map(prev_angle - angle);
        let behind = Behind {
            prev: &self.positions[j].last,
            to_prev: &to_prev,
            scale: gain / prev_gain,
        };
        trim_half_contrast_rim(&mut self.glass, cur, behind, &mut self.protect, (w, h));
        // Never grown onto what may be an object: what disagrees with the
        // model, what the previous frame saw as one, a recent one.
        for (((f, &d), &o), &r) in self
            .ghost
            .iter_mut()
            .zip(&self.disagree)
            .zip(&last_objects)
            .zip(&self.recent_moving)
        {
            *f = u8::from((d | o | r) != 0);
        }
        grow_by_colour(
            &mut self.glass,
            cur,
            behind,
            level,
            &self.ghost,
            &mut self.protect,
            (w, h),
        );

        // 4. Moving: what disagrees with this position's model, outside the
        // glass and a ring around it (the registration's residue at its
        // rim), whole regions at a time; a region that the other
        // position's last frame sees as it is here, with no object there,
        // is a ghost the model still holds, not an object. (`here` and
        // `valid` kept the model through the glass votes.)
        // The glass is final: grown by every distance a later step needs,
        // each from the one before (square dilations add up), instead of
        // each from the glass.
        // (The glass's bounds found once, each dilation's grown from them.)
        let mut bounds = morphology::set_bounds(&self.glass, w);
        let near_source = dilated(&self.glass, fill::SOURCE_MARGIN_PX, (w, h), &mut bounds);
        self.protect.copy_from_slice(&near_source);
        if let Some(b) = bounds.as_mut() {
            let by = RIM_PX - fill::SOURCE_MARGIN_PX;
            *b = morphology::dilate_within(&mut self.protect, w, h, by, *b);
        }
        let inpaint_reach = dilated(
            &self.protect,
            FILL_DILATION_PX - RIM_PX,
            (w, h),
            &mut bounds,
        );
        let fill_ring = dilated(
            &inpaint_reach,
            fill::FILL_RING_PX - FILL_DILATION_PX,
            (w, h),
            &mut bounds,
        );
        let mut doubt_ring = dilated(&fill_ring, 1, (w, h), &mut bounds);
        for (((m, weak), &d), &g) in self
            .moving
            .iter_mut()
            .zip(self.learn_as.iter_mut())
            .zip(&self.disagree)
            .zip(&self.protect)
        {
            *m = u8::from(d != 0) & u8::from(g == 0);
            *weak = u8::from(*weak != 0) & u8::from(g == 0);
        }
        grow_into(&mut self.moving, &self.learn_as, &mut self.labels, w, h);
        let other = &self.positions[j];
        mark_ghosts(
            GhostInputs {
                frame: cur,
                gain,
                own: &self.positions[k],
                other,
                other_moving: &other.foreground,
                glass: &self.protect,
                to_other: &self.map(other.angle_rad - angle),
                size: (w, h),
            },
            &self.moving,
            &mut self.ghost,
        );
        ghost_regions(&mut self.moving, &mut self.ghost, &mut self.labels, w, h);
        // What disagrees is not learned fast, cleaned up or not; glass and
        // ghosts are learned as they are, so that what a position sees
        // agrees with its model from the next visit on.
        for (((l, &m), &g), &o) in self
            .learn_as
            .iter_mut()
            .zip(&self.moving)
            .zip(&self.glass)
            .zip(&self.ghost)
        {
            *l = if g != 0 || o != 0 {
                scene::LEARN_AS_GLASS
            } else {
                m
            };
        }
        objects_of(&mut self.moving, &mut self.labels, w, h);

        // 5. Doubts: noise to be filled that may hide an object. On the
        // glass, the frame is compared with the last frame taken here,
        // sensor pixel to sensor pixel (the glass stays put; the model holds
        // it where the scene was, blurred by the pan unit's jitter), minding
        // the clipped values (a drop's highlight); beside it, with the
        // registered model (the scene moves with the jitter).
        let mut doubtful = std::mem::take(&mut self.ghost);
        doubtful.copy_from_slice(&doubt_ring);
        let here = &self.positions[k];
        // The comparison with the last frame is needed only at the doubtful
        // pixels on the glass and its 2 px rim (`protect`): the rows that
        // hold one.
        let mut on_glass_rows = vec![false; h];
        for ((wanted, d), (g, v)) in on_glass_rows
            .iter_mut()
            .zip(doubtful.chunks_exact(w))
            .zip(self.protect.chunks_exact(w).zip(self.valid.chunks_exact(w)))
        {
            // The whole row, without an early exit: it vectorises.
            *wanted = d
                .iter()
                .zip(g.iter().zip(v))
                .fold(0u8, |any, (&d, (&g, &v))| {
                    any | (u8::from(d != 0) & (u8::from(g != 0) | u8::from(v == 0)))
                })
                != 0;
        }
        scene::disagreement_on_rows(
            cur,
            &here.last,
            gain / here.last_gain,
            (w, h),
            &on_glass_rows,
            &mut self.same,
        );
        // Only the doubtful pixels are visited (the mask is mostly empty).
        for_each_set_mut(&mut doubtful, w, |i, d| {
            let on_glass = self.protect[i] != 0 || self.valid[i] == 0;
            let differs = if on_glass {
                self.same[i] > MOVING_L1
                    && clipped_excess(cur, &here.last, gain / here.last_gain, i, (w, h))
                        .is_none_or(|e| e > MOVING_L1)
            } else {
                self.disagree[i] != 0
            };
            *d = u8::from(differs);
        });
        // The last frame's objects at the scene points they held (step 3),
        // less those this frame shows were never there (`ghosts`: their
        // pixels).
        let ghosts = drop_still_regions(
            &mut last_objects,
            StillInputs {
                registered: &self.registered,
                agree: glass::AGREE_L1 * level,
                disagree: &self.disagree,
                glass: &self.glass,
            },
            &mut self.labels,
            (w, h),
        );
        // A drop no object comes near hides none: what differs on it is
        // the drop's refracted view of something elsewhere.
        // (`protect` is scratch from here to step 6.)
        for ((o, &l), &m) in self.protect.iter_mut().zip(&last_objects).zip(&self.moving) {
            *o = l | m;
        }
        drop_doubts_far_from_objects(
            &mut doubtful,
            &self.glass,
            &mut doubt_ring,
            &mut self.protect,
            &mut self.labels,
            (w, h),
        );
        morphology::dilate(&mut doubtful, w, h, 2);

        // 6. Protection: this frame's objects with a margin, and recent ones
        // at the scene points where they were.
        let to_prev = self.map(prev_angle - angle);
        warp_nearest(&self.recent_moving, &to_prev, w, h, &mut self.protect);
        std::mem::swap(&mut self.recent_moving, &mut self.protect);
        // The last frame's objects this frame shows were never there are
        // not protected either (the recent protection holds them, grown).
        if !ghosts.is_empty() {
            self.protect.fill(0);
            for &i in &ghosts {
                self.protect[i] = 1;
            }
            morphology::dilate(&mut self.protect, w, h, PROTECT_MARGIN_PX);
            let mut kept = last_objects.clone();
            morphology::dilate(&mut kept, w, h, PROTECT_MARGIN_PX);
            for ((r, &g), &k) in self.recent_moving.iter_mut().zip(&self.protect).zip(&kept) {
                if g != 0 && k == 0 {
                    *r = 0;
                }
            }
        }
        self.protect.copy_from_slice(&self.moving);
        morphology::dilate(&mut self.protect, w, h, PROTECT_MARGIN_PX);
        for (r, &p) in self.recent_moving.iter_mut().zip(&self.protect) {
            *r = if p != 0 {
                RECENT_FRAMES
            } else {
                r.saturating_sub(1)
            };
        }
        // On the glass, the last frame's objects (protected from then, below
        // RECENT_FRAMES now) are protected only where a drop could hide one
        // whole: a larger one under a drop shows the rest of itself beside
        // it, found as this frame's object (margin and all). Off the glass
        // the margin stands (this frame may see the object there unfound).
        let mut hidable = last_objects;
        drop_objects_no_drop_hides(&mut hidable, &self.glass, &mut self.labels, (w, h));
        let mut restored = frame.clone();
        let mut to_fill = fill_ring;
        // The objects of this frame and of the last one, at the scene points
        // they held, may go on under a drop beside them.
        // (The last frame's, only those a drop beside them could hide whole.)
        // (`protect` is scratch until the fills.)
        for ((t, &o), &m) in self.protect.iter_mut().zip(&hidable).zip(&self.moving) {
            *t = o | m;
        }
        keep_regions_objects_reach(
            &mut to_fill,
            &self.glass,
            &mut self.protect,
            &mut self.labels,
            (w, h),
        );
        // The protected pixels are not filled (`protected`).
        let hidable_margin = {
            morphology::dilate(&mut hidable, w, h, PROTECT_MARGIN_PX);
            hidable
        };
        keep_unprotected(
            &mut to_fill,
            Protection {
                recent: &self.recent_moving,
                doubtful: &doubtful,
                glass: &self.glass,
                near_hidable: &hidable_margin,
            },
        );
        let mut near_glass = doubtful;
        // Fill sources: the other position's last frame, away from its glass
        // (which is at the same sensor pixels) by a margin for the drops'
        // soft rims; where it saw a moving object the pixel is kept
        // ([`fill::fill_from_view`]).
        let mut unknown = std::mem::take(&mut self.protect);
        unknown.fill(0);
        // The view's objects, less those found above to be ghosts.
        // (Borrowed as it is when there are none, as in most frames.)
        let mut view_moving = std::borrow::Cow::Borrowed(&self.positions[j].foreground[..]);
        if !ghosts.is_empty() {
            let mut ghost_mask = vec![0u8; w * h];
            for &i in &ghosts {
                ghost_mask[i] = 1;
            }
            let mut at_view = vec![0u8; w * h];
            warp_nearest(
                &ghost_mask,
                &self.map(angle - prev_angle),
                w,
                h,
                &mut at_view,
            );
            drop_touched_regions(view_moving.to_mut(), &at_view, &mut self.labels, w, h);
        }
        let other = &self.positions[j];
        fill::fill_from_view(
            restored.as_mut(),
            &to_fill,
            &fill::View {
                last: &other.last,
                scale: gain / other.last_gain,
                to_view: &self.map(other.angle_rad - angle),
                unusable: &near_source,
                moving: &view_moving,
            },
            (w, h),
            &mut unknown,
        );
        // What no view covers beyond the inpainting's reach is left as the
        // camera saw it. (Only pixels to fill are set: rows of zeros are
        // passed by.)
        for_each_set_mut(&mut unknown, w, |i, u| *u &= inpaint_reach[i]);
        let inpainted = mask_image(&unknown, w, h);
        fill::inpaint_harmonic(restored.as_mut(), &mut unknown, w, h);
        // `ghost` keeps this frame's glass for the next frame's votes.
        near_glass.copy_from_slice(&self.glass);
        (self.disagree, self.ghost, self.protect) = (to_fill, near_glass, unknown);

        // 7. Learn the frame into its position's model.
        scene::learn(&mut self.here, &self.valid, cur, gain, &self.learn_as);
        let model = &mut self.positions[k];
        std::mem::swap(&mut model.rgb, &mut self.here);
        model.foreground.copy_from_slice(&self.moving);
        model.angle_rad = angle;
        model.visits += 1;
        // A start-held object gone from here (a ghost learned away, the
        // object walked off) is let go, and every one after a while.
        let visits = model.visits;
        let moving = &self.moving;
        model.start_held.retain(|&[x0, y0, x1, y1]| {
            visits <= START_HELD_VISITS
                && (y0..=y1).any(|y| {
                    let row = y as usize * w;
                    moving[row + x0 as usize..=row + x1 as usize]
                        .iter()
                        .any(|&m| m != 0)
                })
        });
        let corrected = frame.clone();
        // The frame is the position's last frame from now on: its buffer
        // moves there (no copy), the old last's comes back in its place.
        let old_last = std::mem::replace(&mut model.last, std::mem::take(frame).into_raw());
        *frame = RgbImage::from_raw(w as u32, h as u32, old_last).expect("a frame's size");
        model.last_gain = gain;
        self.prev_angle_rad = angle;
        self.prev_gain = gain;
        self.prev_position = k;

        let noise = mask_image(&self.glass, w, h);
        let moving = mask_image(&self.moving, w, h);
        Ok(FrameOutput {
            index,
            status: FrameStatus::Restored,
            corrected,
            restored,
            fills_withheld: None,
            noise_fraction: fraction_set(&self.glass),
            noise,
            movers: movers_in(&self.moving, w, h, &mut self.labels),
            moving,
            inpainted,
            estimated_pan_deg: Some((angle - prev_angle).to_degrees()),
            model_age: self.age,
            reset: None,
        })
    }
}

/// The glass's rim (its dilation) where moving objects are not looked
/// for: the registration's residue, pixels.
const RIM_PX: u32 = 2;
// The chain of the glass's dilations in `Models::restore` grows each from
// the one before.
const _: () = assert!(
    fill::SOURCE_MARGIN_PX <= RIM_PX
        && RIM_PX <= FILL_DILATION_PX
        && FILL_DILATION_PX <= fill::FILL_RING_PX
);

/// `mask` (`w`×`h`) dilated `by` times more, as a new mask; `bounds` hold
/// its set pixels (`None`: it has none), then the new mask's.
fn dilated(
    mask: &[u8],
    by: u32,
    (w, h): (usize, usize),
    bounds: &mut Option<morphology::Bounds>,
) -> Vec<u8> {
    let mut out = mask.to_vec();
    if let Some(b) = bounds.as_mut() {
        *b = morphology::dilate_within(&mut out, w, h, by, *b);
    }
    out
}

/// A `w`×`h` mask (non-zero = set) as an image, 255 where set, as
/// [`crate::pipeline::write_mask`] writes it, without zeroing a new image
/// first.
fn mask_image(mask: &[u8], w: usize, h: usize) -> GrayImage {
    GrayImage::from_raw(w as u32, h as u32, mask_bytes(mask)).expect("a mask of the frame's size")
}

/// [`mask_image`]'s pixels (compiled for AVX2 too).
#[multiversion(targets("x86_64+avx2+fma"))]
fn mask_bytes(mask: &[u8]) -> Vec<u8> {
    mask.iter().map(|&v| if v != 0 { 255 } else { 0 }).collect()
}

/// Where the disagreement `values` is beyond [`MOVING_L1`] (`strong`, 0/1)
/// and beyond [`MOVING_WEAK_L1`] (`weak`, 0/1): one flat pass over the
/// plane (compiled for AVX2 too).
#[multiversion(targets("x86_64+avx2+fma"))]
fn strong_and_weak(values: &[f32], strong: &mut [u8], weak: &mut [u8]) {
    let n = values.len();
    let (strong, weak) = (&mut strong[..n], &mut weak[..n]);
    for i in 0..n {
        strong[i] = u8::from(values[i] > MOVING_L1);
        weak[i] = u8::from(values[i] > MOVING_WEAK_L1);
    }
}

/// Clears the regions (8-connected) of `to_fill` (0/1) whose glass (`glass`,
/// 0/1) a set pixel of `objects` (0/1, overwritten) comes within
/// [`OCCLUSION_REACH_PX`] of: the object may go on under the drop, and what
/// the drop hides of it is no fill's. An object farther off has the scene
/// between it and the drop, so the drop hides none of it (its margin is
/// protected apart). `labels` is scratch.
fn keep_regions_objects_reach(
    to_fill: &mut [u8],
    glass: &[u8],
    objects: &mut [u8],
    labels: &mut Vec<u32>,
    (w, h): (usize, usize),
) {
    morphology::dilate(objects, w, h, OCCLUSION_REACH_PX);
    for (o, &g) in objects.iter_mut().zip(glass) {
        *o &= g;
    }
    drop_touched_regions(to_fill, objects, labels, w, h);
}

/// Whether a pixel to fill is protected (step 6 of [`Models::restore`]):
/// `recent` frames left of its protection ([`RECENT_FRAMES`] where this
/// frame's object or its margin is, fewer from an earlier frame's), a
/// doubt, on the glass, near (within the margin of) a last-frame object a
/// drop could hide whole. An earlier object's protection does not stand on
/// the glass but near such an object: a larger one, gone on under the drop,
/// shows the rest of itself beside it, found as this frame's object.
/// (Bitwise, without a branch: the frame's loop over it vectorises.)
#[inline(always)]
fn protected(recent: u8, doubt: bool, on_glass: bool, near_hidable: bool) -> bool {
    let earlier = (recent > 0) & (recent < RECENT_FRAMES);
    let lifted = earlier & on_glass & !near_hidable;
    ((recent > 0) & !lifted) | doubt
}

/// Step 6's masks of [`protected`]'s inputs, per pixel of the frame.
struct Protection<'a> {
    /// Frames left of each pixel's protection (`Models::recent_moving`).
    recent: &'a [u8],
    doubtful: &'a [u8],
    glass: &'a [u8],
    /// Within the margin of a last-frame object a drop could hide whole.
    near_hidable: &'a [u8],
}

/// Clears the pixels of `to_fill` (0/1) that are [`protected`]: one flat
/// pass (it vectorises, compiled for AVX2 too).
#[multiversion(targets("x86_64+avx2+fma"))]
fn keep_unprotected<'a>(to_fill: &mut [u8], p: Protection<'a>) {
    let n = to_fill.len();
    let (recent, doubtful) = (&p.recent[..n], &p.doubtful[..n]);
    let (glass, near) = (&p.glass[..n], &p.near_hidable[..n]);
    for i in 0..n {
        let kept = protected(recent[i], doubtful[i] != 0, glass[i] != 0, near[i] != 0);
        to_fill[i] = u8::from(to_fill[i] != 0) & u8::from(!kept);
    }
}

/// Step 3's pixels where something arrived (into `glass`, 0/1): what
/// disagrees with the model (`disagree`) where the previous frame saw no
/// object at the same sensor pixel (`prev_objects`), and where the
/// previous frame saw an object at the same scene point (`prev_at_scene`,
/// 0/1). One flat pass.
#[multiversion(targets("x86_64+avx2+fma"))]
fn arrived(glass: &mut [u8], disagree: &[u8], prev_objects: &[u8], prev_at_scene: &[u8]) {
    let n = glass.len();
    let (d, p, o) = (&disagree[..n], &prev_objects[..n], &prev_at_scene[..n]);
    for i in 0..n {
        glass[i] = (u8::from(d[i] != 0) & u8::from(p[i] == 0)) | o[i];
    }
}

/// Clears the regions (8-connected) of `objects` (0/1: the last frame's
/// objects, at this frame's pixels) that no glass region (`glass`, 0/1)
/// within [`OCCLUSION_REACH_PX`] of them could hide whole: each is wider or
/// taller than it. Such an object, gone on under a drop, shows the rest of
/// itself beside it in this frame, where this frame's own objects are found
/// (and keep the drop, [`keep_regions_objects_reach`]); when it shows
/// nothing there, it went elsewhere. An object the last frame saw only in
/// part (beside a drop that hid the rest) looks smaller: kept, the safe
/// side. `labels` is scratch.
fn drop_objects_no_drop_hides(
    objects: &mut [u8],
    glass: &[u8],
    labels: &mut Vec<u32>,
    (w, h): (usize, usize),
) {
    if !objects.contains(&1) {
        return;
    }
    // The objects' regions as lists of their pixels (a few small ones),
    // so that the one scratch map can then hold the drops' labels, instead
    // of a second map zeroed a frame.
    let blobs = label_scratch(objects, w, h, labels);
    let regions: Vec<(Vec<usize>, [u32; 4])> = blobs
        .iter()
        .enumerate()
        .map(|(k, b)| {
            let mut pixels = Vec::with_capacity(b.pixels as usize);
            region_for_each(labels, b, label::Regions::id(k), w, |i| pixels.push(i));
            (pixels, b.bbox())
        })
        .collect();
    label::clear(labels, &blobs, w);
    let drops = label_scratch(glass, w, h, labels);
    let r = OCCLUSION_REACH_PX as usize;
    for (pixels, [_, _, ow, oh]) in regions {
        // The reach is a square, as the dilation of keep_regions_objects_reach.
        let hidable = pixels.iter().any(|&i| {
            let (x, y) = (i % w, i / w);
            (y.saturating_sub(r)..(y + r + 1).min(h)).any(|yy| {
                labels[yy * w + x.saturating_sub(r)..yy * w + (x + r + 1).min(w)]
                    .iter()
                    .any(|&d| {
                        d != 0 && {
                            let [_, _, dw, dh] = drops[d as usize - 1].bbox();
                            ow <= dw && oh <= dh
                        }
                    })
            })
        });
        if !hidable {
            for i in pixels {
                objects[i] = 0;
            }
        }
    }
    label::clear(labels, &drops, w);
}

/// Clears the doubts (`doubtful`, 0/1) within the fill ring (and the
/// doubts' own 1 px more) of each glass region (`glass`, 0/1) that no set
/// pixel of `objects` (0/1, overwritten) comes within [`DOUBT_REACH_PX`]
/// of; regions are those of the glass grown by the ring (`ring`: the glass
/// dilated by [`fill::FILL_RING_PX`] + 1, overwritten), so two drops whose
/// rings meet go together. `labels` is scratch.
fn drop_doubts_far_from_objects(
    doubtful: &mut [u8],
    glass: &[u8],
    ring: &mut [u8],
    objects: &mut [u8],
    labels: &mut Vec<u32>,
    (w, h): (usize, usize),
) {
    morphology::dilate(objects, w, h, DOUBT_REACH_PX);
    for (o, &g) in objects.iter_mut().zip(glass) {
        *o &= g;
    }
    let far = ring;
    drop_touched_regions(far, objects, labels, w, h);
    for (d, &f) in doubtful.iter_mut().zip(far.iter()) {
        *d = if f != 0 { 0 } else { *d };
    }
}

/// What [`drop_still_regions`] compares.
struct StillInputs<'a> {
    /// This frame's registered difference with the last frame.
    registered: &'a [f32],
    /// Below it the two agree.
    agree: f32,
    /// 1 where this frame disagrees with its own model.
    disagree: &'a [u8],
    glass: &'a [u8],
}

/// Clears the regions (8-connected) of `last` (0/1: the last frame's
/// objects, at this frame's pixels) where this frame, off the glass, both
/// sees what the last frame saw and agrees with its own model, at
/// [`GHOST_REGION_FRACTION`] of the region's pixels or more: nothing moved
/// there, the last frame's object was its model's ghost. (An object that
/// stayed disagrees with the model; one that left, with the last frame.)
/// Returns the pixels cleared (a few, if any: no mask of them is made).
fn drop_still_regions(
    last: &mut [u8],
    t: StillInputs<'_>,
    labels: &mut Vec<u32>,
    (w, h): (usize, usize),
) -> Vec<usize> {
    let mut cleared = Vec::new();
    let blobs = label_scratch(last, w, h, labels);
    // Each region's pixels lie in its box: only the boxes are visited.
    for (k, b) in blobs.iter().enumerate() {
        let id = label::Regions::id(k);
        let (mut n, mut still) = (0u32, 0u32);
        region_for_each(labels, b, id, w, |i| {
            if t.glass[i] == 0 {
                n += 1;
                still += u32::from(t.registered[i] < t.agree && t.disagree[i] == 0);
            }
        });
        if n > 0 && still as f64 >= GHOST_REGION_FRACTION * n as f64 {
            region_for_each(labels, b, id, w, |i| {
                last[i] = 0;
                cleared.push(i);
            });
        }
    }
    label::clear(labels, &blobs, w);
    cleared
}

/// Values from this on may be clipped: the sensor saw this much or more.
pub const CLIPPED_LEVEL: u8 = 254;

/// [`scene::disagreement`] of pixel `i` of `frame` with `reference` (both
/// RGB8, `w`×`h`, the reference's brightness times `ratio` to match), aware
/// of clipping: a clipped value only bounds the light from below, so a
/// clipped frame value is never too dark, and a reference range holding a
/// clipped value has no top (a drop's highlight clips, and the exposure's
/// flicker cannot be scaled out of it). `None` where neither pixel nor the
/// reference's 3×3 holds a clipped value (the plain disagreement stands).
fn clipped_excess(
    frame: &[u8],
    reference: &[u8],
    ratio: f32,
    i: usize,
    (w, h): (usize, usize),
) -> Option<f32> {
    let (x, y) = (i % w, i / w);
    let around = || {
        (y.saturating_sub(1)..(y + 2).min(h))
            .flat_map(move |yy| (x.saturating_sub(1)..(x + 2).min(w)).map(move |xx| yy * w + xx))
    };
    let clipped = |v: u8| v >= CLIPPED_LEVEL;
    let here = &frame[3 * i..3 * i + 3];
    if !here.iter().any(|&v| clipped(v))
        && !around().any(|j| reference[3 * j..3 * j + 3].iter().any(|&v| clipped(v)))
    {
        return None;
    }
    let mut excess = 0.0;
    for (c, &f) in here.iter().enumerate() {
        let (lo, hi) = around().fold((u8::MAX, u8::MIN), |(lo, hi), j| {
            let v = reference[3 * j + c];
            (lo.min(v), hi.max(v))
        });
        let f = f as f32;
        let brighter = if clipped(hi) {
            0.0
        } else {
            f - hi as f32 * ratio
        };
        let darker = if clipped(here[c]) {
            0.0
        } else {
            lo as f32 * ratio - f
        };
        excess += brighter.max(darker).max(0.0);
    }
    Some(excess)
}

/// The boxes of `mask`'s regions (8-connected), grown by
/// [`START_HELD_MARGIN_PX`] within the frame, as [`SceneModel::start_held`]
/// keeps them. `labels` is scratch.
fn boxes_of(mask: &[u8], labels: &mut Vec<u32>, (w, h): (usize, usize)) -> Vec<[u32; 4]> {
    let blobs = label_scratch(mask, w, h, labels);
    label::clear(labels, &blobs, w);
    let m = START_HELD_MARGIN_PX;
    blobs
        .iter()
        .map(|b| {
            [
                b.x0.saturating_sub(m),
                b.y0.saturating_sub(m),
                (b.x1 + m).min(w as u32 - 1),
                (b.y1 + m).min(h as u32 - 1),
            ]
        })
        .collect()
}

/// Copies `source` (interleaved RGB, where `valid`) into `model` at the
/// pixels of `mask` inside `bbox` (`[x, y, w, h]`).
fn replace_in_box(
    model: &mut [f32],
    source: &[f32],
    valid: &[u8],
    mask: &[u8],
    [bx, by, bw, bh]: [u32; 4],
    w: usize,
) {
    let h = mask.len() / w;
    let (x0, y0) = (bx as usize, by as usize);
    let (x1, y1) = ((x0 + bw as usize).min(w), (y0 + bh as usize).min(h));
    for y in y0..y1 {
        for x in x0..x1 {
            let i = y * w + x;
            if mask[i] != 0 && valid[i] != 0 {
                model[3 * i..3 * i + 3].copy_from_slice(&source[3 * i..3 * i + 3]);
            }
        }
    }
}

/// What [`mark_ghosts`] compares.
struct GhostInputs<'a> {
    /// The frame, corrected RGB8, and its exposure.
    frame: &'a [u8],
    gain: f32,
    /// This position's model: where it holds the start's objects, its last
    /// frame is a witness too.
    own: &'a SceneModel,
    /// The other position's model, whose last frame is the witness.
    other: &'a SceneModel,
    /// The other last frame's moving objects, with a margin (its pixels).
    other_moving: &'a [u8],
    /// The glass with its rim, sensor pixels: the other frame's too.
    glass: &'a [u8],
    /// The frame's pixels to the other model's pixels.
    to_other: &'a PanMap,
    size: (usize, usize),
}

/// Marks (1) the pixels of `candidates` (those that disagree with their own
/// model) that agree, within the 3×3 range, with the other position's last
/// frame at the same scene point, where that frame saw no moving object:
/// the model may be wrong there, not the frame; [`UNWITNESSED`] where that
/// frame's view of the point was on the glass.
fn mark_ghosts(g: GhostInputs<'_>, candidates: &[u8], ghost: &mut [u8]) {
    let (w, h) = g.size;
    let scale = g.gain / g.other.last_gain;
    let own_scale = g.gain / g.own.last_gain;
    let inner = |x: f64, y: f64| x >= 1.0 && y >= 1.0 && x < (w - 1) as f64 && y < (h - 1) as f64;
    ghost.fill(0);
    // Only the candidates are visited (the mask is mostly empty).
    for_each_set(candidates, |i| {
        let (x, y) = ((i % w) as f64, (i / w) as f64);
        // Where this model holds the start's objects, a pixel the frame
        // shows as the last visit here did (the same sensor pixel) is scene
        // the start got wrong: a false mover of the first pair, whose model
        // pixels came from the other view, or a start object gone.
        if inner(x, y)
            && g.own.held_since_start(x as u32, y as u32)
            && range_excess(g.frame, i, &g.own.last, i, own_scale, w) <= GHOST_AGREE_L1
        {
            ghost[i] = 1;
            return;
        }
        let Some((sx, sy)) = g.to_other.apply(x, y) else {
            return;
        };
        let (sx, sy) = (sx.round(), sy.round());
        if !inner(sx, sy) {
            return;
        }
        let s = sy as usize * w + sx as usize;
        if g.glass[s] != 0 {
            ghost[i] = UNWITNESSED;
            return;
        }
        // An object the other frame saw is no witness of the scene, unless
        // it is the ghost of one its model holds since the start.
        if g.other_moving[s] != 0 && !g.other.held_since_start(sx as u32, sy as u32) {
            return;
        }
        ghost[i] = u8::from(range_excess(g.frame, i, &g.other.last, s, scale, w) <= GHOST_AGREE_L1);
    });
}

/// How far `frame`'s pixel `i` falls outside the 3×3 range about pixel `s`
/// (not on the border) of `last` times `scale`, per channel, summed.
#[inline]
fn range_excess(frame: &[u8], i: usize, last: &[u8], s: usize, scale: f32, w: usize) -> f32 {
    let around = [
        s - w - 1,
        s - w,
        s - w + 1,
        s - 1,
        s,
        s + 1,
        s + w - 1,
        s + w,
        s + w + 1,
    ];
    let mut excess = 0.0;
    for c in 0..3 {
        let (lo, hi) = around.iter().fold((f32::MAX, f32::MIN), |(lo, hi), &t| {
            let v = last[3 * t + c] as f32 * scale;
            (lo.min(v), hi.max(v))
        });
        let v = frame[3 * i + c] as f32;
        excess += (v - hi).max(lo - v).max(0.0);
    }
    excess
}

/// Splits the regions (8-connected) of `moving` (0/1) into objects and
/// ghosts, whole regions at a time: a region witnessed for at least
/// [`GHOST_WITNESSED_FRACTION`] of its pixels whose witnessed pixels are
/// ghost-like ([`mark_ghosts`]) for at least [`GHOST_REGION_FRACTION`] of
/// them is a ghost (cleared from `moving`, all of it set in `ghost`); any
/// other region is an object, all of it (its ghost-like pixels are the
/// inside of a slow object that overlaps itself from frame to frame).
/// `labels` is scratch.
fn ghost_regions(moving: &mut [u8], ghost: &mut [u8], labels: &mut Vec<u32>, w: usize, h: usize) {
    let blobs = label_scratch(moving, w, h, labels);
    // Each region's pixels lie in its box: only the boxes are visited.
    let is_ghost: Vec<bool> = blobs
        .iter()
        .enumerate()
        .map(|(k, b)| {
            let (mut ghostly, mut unwitnessed) = (0u32, 0u32);
            region_for_each(labels, b, label::Regions::id(k), w, |i| {
                ghostly += u32::from(ghost[i] == 1);
                unwitnessed += u32::from(ghost[i] == UNWITNESSED);
            });
            let witnessed = f64::from(b.pixels - unwitnessed);
            witnessed >= GHOST_WITNESSED_FRACTION * f64::from(b.pixels)
                && f64::from(ghostly) >= GHOST_REGION_FRACTION * witnessed
        })
        .collect();
    ghost.fill(0);
    for (k, b) in blobs.iter().enumerate().filter(|&(k, _)| is_ghost[k]) {
        region_for_each(labels, b, label::Regions::id(k), w, |i| {
            ghost[i] = 1;
            moving[i] = 0;
        });
    }
    label::clear(labels, &blobs, w);
}

/// Hysteresis: `seeds` (0/1) grows to every region (8-connected) of `weak`
/// (0/1) that holds a seed; seeds outside `weak` stay. `labels` is scratch.
fn grow_into(seeds: &mut [u8], weak: &[u8], labels: &mut Vec<u32>, w: usize, h: usize) {
    let blobs = label_scratch(weak, w, h, labels);
    for (k, b) in blobs.iter().enumerate() {
        let id = label::Regions::id(k);
        if region_any(labels, b, id, w, |i| seeds[i] != 0) {
            region_for_each(labels, b, id, w, |i| seeds[i] = 1);
        }
    }
    label::clear(labels, &blobs, w);
}

/// Clears the outer ring (1 px) of `mask` (0/1) where `agree` is set: the
/// evidence is smoothed over 3×3, so a drop's difference reaches a pixel
/// beyond its edge, where the two views themselves agree. `scratch` is
/// any buffer of the mask's size.
fn trim_agreeing_rim(mask: &mut [u8], agree: &[u8], scratch: &mut [u8], w: usize, h: usize) {
    scratch.copy_from_slice(mask);
    morphology::erode(scratch, w, h, 1);
    for ((m, &a), &inner) in mask.iter_mut().zip(agree).zip(scratch.iter()) {
        // Branch-free (it vectorises).
        *m = if (a != 0) & (inner == 0) { 0 } else { *m };
    }
}

/// The glass regions of a closed glass mask (0/1): specks smaller than
/// [`MIN_GLASS_PIXELS`] dropped, the holes of the rest filled (a drop on a
/// texture it reproduces is found at its rim only).
fn glass_regions(mask: &mut [u8], labels: &mut Vec<u32>, w: usize, h: usize) {
    let mut blobs = label_scratch(mask, w, h, labels);
    drop_small_regions(mask, labels, &mut blobs, MIN_GLASS_PIXELS, w);
    morphology::fill_holes(mask, labels, &mut blobs, w);
    // The small regions' labels are zeroed, fill_holes labels inside boxes.
    label::clear(labels, &blobs, w);
}

/// Clears the regions of fewer than `min` pixels from `mask` and `labels`
/// (as [`label::label`] left them), and empties their blobs.
fn drop_small_regions(
    mask: &mut [u8],
    labels: &mut [u32],
    blobs: &mut [label::Blob],
    min: u32,
    w: usize,
) {
    for (k, b) in blobs.iter_mut().enumerate() {
        if b.pixels < min {
            let id = k as u32 + 1;
            for y in b.y0 as usize..=b.y1 as usize {
                for x in b.x0 as usize..=b.x1 as usize {
                    if labels[y * w + x] == id {
                        mask[y * w + x] = 0;
                        labels[y * w + x] = 0;
                    }
                }
            }
            // Too small to hold a hole: fill_holes passes it by.
            (b.pixels, b.x1, b.y1) = (0, b.x0, b.y0);
        }
    }
}

/// Keeps the objects of a disagreement mask (0/1): speckle opened away,
/// regions too small for an object dropped, holes filled, then grown by a
/// pixel so that the silhouette's rim goes with it.
fn objects_of(mask: &mut [u8], labels: &mut Vec<u32>, w: usize, h: usize) {
    morphology::open(mask, w, h, 1);
    let mut blobs = label_scratch(mask, w, h, labels);
    let min = min_mover_pixels(w as u32, h as u32);
    drop_small_regions(mask, labels, &mut blobs, min, w);
    morphology::fill_holes(mask, labels, &mut blobs, w);
    label::clear(labels, &blobs, w);
    morphology::dilate(mask, w, h, 1);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A speck of glass is dropped; a drop found as a ring (a texture it
    /// reproduces) is kept, its hole filled.
    #[test]
    fn a_mask_image_is_the_written_mask() {
        let (w, h) = (7, 5);
        let mask: Vec<u8> = (0..w * h).map(|i| [0, 1, 0, 2, 255][i % 5]).collect();
        let mut want = GrayImage::new(1, 1);
        crate::pipeline::write_mask(&mut want, &mask, w as u32, h as u32);
        assert_eq!(mask_image(&mask, w, h), want);
    }

    proptest::proptest! {
        /// The flat passes of `restore` are their per-pixel definitions.
        #[test]
        fn the_frames_flat_passes_are_their_definitions(
            px in proptest::collection::vec(
                (0u8..4, 0u8..3, 0u8..=RECENT_FRAMES + 1, 0u8..2, 0u8..2, -5.0f32..40.0),
                0..300,
            ),
        ) {
            let n = px.len();
            let byte = |k: usize, v: u8| -> Vec<u8> {
                px.iter()
                    .map(|p| [p.0, p.1, p.2, p.3, p.4][k].min(v))
                    .collect()
            };
            let (a, b, recent, c, d) = (byte(0, 9), byte(1, 9), byte(2, 9), byte(3, 1), byte(4, 1));
            let values: Vec<f32> = px.iter().map(|p| p.5).collect();
            // Strong and weak disagreement.
            let (mut strong, mut weak) = (vec![7u8; n], vec![7u8; n]);
            strong_and_weak(&values, &mut strong, &mut weak);
            for i in 0..n {
                proptest::prop_assert_eq!(strong[i], u8::from(values[i] > MOVING_L1));
                proptest::prop_assert_eq!(weak[i], u8::from(values[i] > MOVING_WEAK_L1));
            }
            // Arrivals: disagreeing where no object was, or where one left.
            let mut glass = vec![7u8; n];
            arrived(&mut glass, &a, &b, &c);
            for i in 0..n {
                let want = (a[i] != 0 && b[i] == 0) || c[i] != 0;
                proptest::prop_assert_eq!(glass[i], u8::from(want));
            }
            // The unprotected pixels to fill.
            let mut to_fill = a.clone();
            let p = Protection { recent: &recent, doubtful: &b, glass: &c, near_hidable: &d };
            keep_unprotected(&mut to_fill, p);
            for i in 0..n {
                let kept = protected(recent[i], b[i] != 0, c[i] != 0, d[i] != 0);
                proptest::prop_assert_eq!(to_fill[i], u8::from(a[i] != 0 && !kept));
            }
            // Mask images: 255 where set.
            let want: Vec<u8> = a.iter().map(|&v| if v != 0 { 255 } else { 0 }).collect();
            proptest::prop_assert_eq!(mask_bytes(&a), want);
        }
    }

    /// The bitwise protection test is the logical one, at every input.
    #[test]
    fn protection_is_its_logical_definition() {
        for recent in 0..=u8::MAX {
            for bits in 0..8u8 {
                let (doubt, on_glass, near) = (bits & 1 != 0, bits & 2 != 0, bits & 4 != 0);
                let earlier = recent > 0 && recent < RECENT_FRAMES;
                let lifted = earlier && on_glass && !near;
                let want = (recent > 0 && !lifted) || doubt;
                assert_eq!(protected(recent, doubt, on_glass, near), want);
            }
        }
    }

    #[test]
    fn glass_regions_drop_specks_and_fill_rings() {
        let (w, h) = (30usize, 20usize);
        let mut mask = vec![0u8; w * h];
        // A 2x2 speck at (2, 2).
        for (x, y) in [(2, 2), (3, 2), (2, 3), (3, 3)] {
            mask[y * w + x] = 1;
        }
        // A 7x7 ring (24 pixels) at (15..22, 5..12), hollow inside.
        for y in 5..12 {
            for x in 15..22 {
                if y == 5 || y == 11 || x == 15 || x == 21 {
                    mask[y * w + x] = 1;
                }
            }
        }
        let mut labels = Vec::new();
        glass_regions(&mut mask, &mut labels, w, h);
        assert_eq!(mask[2 * w + 2], 0, "the speck is gone");
        assert_eq!(
            mask.iter().filter(|&&m| m != 0).count(),
            49,
            "the ring is a disc"
        );
        assert_eq!(mask[8 * w + 18], 1, "its hole is filled");
        // The scratch labels are left zeros (the hole's label and the
        // speck's included), and a second labelling over them agrees.
        assert!(labels.iter().all(|&l| l == 0));
        let once = mask.clone();
        glass_regions(&mut mask, &mut labels, w, h);
        assert_eq!(mask, once);
    }

    /// The ghosts of `frame` (40×30) where every pixel disagrees with its
    /// own model, the other position's last frame a smooth ramp seen from
    /// the same angle.
    fn ghosts_of(frame: &[u8], other_moving: &[u8]) -> Vec<u8> {
        let none = Witnesses {
            glass: vec![0u8; other_moving.len()],
            other_held: Vec::new(),
            own: None,
        };
        ghosts_seen(frame, other_moving, none)
    }

    /// What [`ghosts_seen`] is told beyond the frame and the other view's
    /// objects.
    struct Witnesses {
        /// The glass, sensor pixels.
        glass: Vec<u8>,
        /// The boxes the other model holds since the start.
        other_held: Vec<[u32; 4]>,
        /// This position's last frame and its start boxes.
        own: Option<(Vec<u8>, Vec<[u32; 4]>)>,
    }

    /// [`ghosts_of`] with more witnesses.
    fn ghosts_seen(frame: &[u8], other_moving: &[u8], witnesses: Witnesses) -> Vec<u8> {
        let (w, h, f) = (40usize, 30usize, 50.0);
        let ramp: Vec<u8> = (0..w * h)
            .flat_map(|i| {
                let v = (60 + 3 * (i % w) + (i / w)) as u8;
                [v, v, v]
            })
            .collect();
        let mut other = SceneModel::new(5.0, 0.0, &ramp, 1.0);
        other.last_gain = 1.0;
        other.start_held = witnesses.other_held;
        let mut own = SceneModel::new(0.0, 0.0, frame, 1.0);
        if let Some((last, held)) = witnesses.own {
            own.last = last;
            own.start_held = held;
        }
        let (cx, cy) = principal_point(w as u32, h as u32);
        let to_other = PanMap::new(0.0, f, cx, cy);
        let mut ghost = vec![9u8; w * h];
        mark_ghosts(
            GhostInputs {
                frame,
                gain: 1.0,
                own: &own,
                other: &other,
                other_moving,
                glass: &witnesses.glass,
                to_other: &to_other,
                size: (w, h),
            },
            &vec![1u8; w * h],
            &mut ghost,
        );
        ghost
    }

    /// A disc of `r` pixels about (20, 15) in a 40×30 mask.
    fn disc(r: f64) -> Vec<u8> {
        (0..40 * 30)
            .map(|i| {
                let (x, y) = ((i % 40) as f64 - 20.0, (i / 40) as f64 - 15.0);
                u8::from(x * x + y * y <= r * r)
            })
            .collect()
    }

    #[test]
    fn clipped_values_bound_the_light_from_below_only() {
        let (w, h) = (5usize, 5usize);
        let centre = 2 * w + 2;
        let grey = |v: u8| vec![v; 3 * w * h];
        let with = |mut img: Vec<u8>, v: u8| {
            img[3 * centre..3 * centre + 3].fill(v);
            img
        };
        let excess = |frame: &[u8], reference: &[u8], ratio| {
            clipped_excess(frame, reference, ratio, centre, (w, h))
        };
        // Nothing clipped: the plain disagreement stands.
        assert_eq!(excess(&grey(100), &grey(200), 1.0), None);
        // A highlight clipped in both frames, the exposure 15 % lower now:
        // scaled, the reference would be 217, but the light was 255 or more.
        assert_eq!(excess(&grey(255), &grey(255), 0.85), Some(0.0));
        // A clipped frame is never too dark...
        assert_eq!(excess(&with(grey(120), 255), &grey(255), 1.2), Some(0.0));
        // ...but may be too bright: 255 against 150 × 1.2 = 180.
        let e = excess(&with(grey(150), 255), &grey(150), 1.2).unwrap();
        assert!((e - 3.0 * 75.0).abs() < 1e-3, "{e}");
        // A clipped reference, brighter now, yet the frame shows 230: the
        // light fell (the reference would show 255 × 1.1 or more).
        let e = excess(&grey(230), &grey(255), 1.1).unwrap();
        assert!((e - 3.0 * (280.5 - 230.0)).abs() < 1e-3, "{e}");
        // One clipped neighbour lifts the range's top only.
        let mut reference = grey(100);
        reference[3 * (w + 1)..3 * (w + 2)].fill(255);
        let e = excess(&grey(60), &reference, 1.0).unwrap();
        assert!((e - 3.0 * 40.0).abs() < 1e-3, "{e}");
        assert_eq!(excess(&grey(200), &reference, 1.0), Some(0.0));
    }

    #[test]
    fn a_drop_is_kept_whole_only_where_an_object_comes_within_reach() {
        let (w, h) = (60usize, 30usize);
        let r = OCCLUSION_REACH_PX as usize;
        // Two drops, columns 10-19 and 40-49 of rows 10-19, each filled with
        // a ring of 3 px: two regions.
        let mut glass = vec![0u8; w * h];
        for y in 10..20 {
            for x in (10..20).chain(40..50) {
                glass[y * w + x] = 1;
            }
        }
        let mut ring = glass.clone();
        morphology::dilate(&mut ring, w, h, 3);
        // An object's column just within reach of the left drop, another
        // just out of reach of the right one.
        let object = |x: usize| {
            let mut o = vec![0u8; w * h];
            for y in 12..18 {
                o[y * w + x] = 1;
            }
            o
        };
        let run = |x: usize| {
            let mut to_fill = ring.clone();
            let mut labels = Vec::new();
            keep_regions_objects_reach(&mut to_fill, &glass, &mut object(x), &mut labels, (w, h));
            to_fill
        };
        let left = run(20 + r - 1);
        assert!((0..w * h).all(|i| left[i] == u8::from(i % w >= 30 && ring[i] != 0)));
        assert_eq!(run(50 + r), ring);
        // Above the drop, within reach diagonally (chessboard distance).
        let mut to_fill = ring.clone();
        let mut above = vec![0u8; w * h];
        above[(10 - r) * w + 20 - 1 + r] = 1;
        keep_regions_objects_reach(&mut to_fill, &glass, &mut above, &mut Vec::new(), (w, h));
        assert!(to_fill[15 * w + 15] == 0 && to_fill[15 * w + 45] == 1);
    }

    #[test]
    fn an_earlier_objects_protection_stands_on_the_glass_only_near_one_a_drop_hides() {
        for on_glass in [false, true] {
            for near in [false, true] {
                // This frame's objects and the doubts: always; none: never.
                assert!(protected(RECENT_FRAMES, false, on_glass, near));
                assert!(protected(0, true, on_glass, near));
                assert!(!protected(0, false, on_glass, near));
                // An earlier frame's: off the glass, or near one a drop could hide.
                assert_eq!(protected(1, false, on_glass, near), !on_glass || near);
                assert!(protected(1, true, on_glass, near));
            }
        }
    }

    #[test]
    fn only_an_object_a_drop_beside_it_could_hide_whole_is_kept() {
        let (w, h) = (80usize, 60usize);
        let r = OCCLUSION_REACH_PX as usize;
        // A drop 10x10 (columns 20-29, rows 20-29) and a wide one 30x6
        // (columns 45-74, rows 5-10).
        let mut glass = vec![0u8; w * h];
        for y in 20..30 {
            for x in 20..30 {
                glass[y * w + x] = 1;
            }
        }
        for y in 5..11 {
            for x in 45..75 {
                glass[y * w + x] = 1;
            }
        }
        let rect = |x0: usize, x1: usize, y0: usize, y1: usize| {
            let mut o = vec![0u8; w * h];
            for y in y0..y1 {
                for x in x0..x1 {
                    o[y * w + x] = 1;
                }
            }
            o
        };
        let run = |o: &[u8]| {
            let mut o = o.to_vec();
            drop_objects_no_drop_hides(&mut o, &glass, &mut Vec::new(), (w, h));
            o
        };
        // Beside the small drop: 4x10 fits under it; 4x11 (too tall) and
        // 11x4 (too wide) do not.
        let x0 = 30 + r - 1;
        let fits = rect(x0, x0 + 4, 20, 30);
        assert_eq!(run(&fits), fits);
        assert!(!run(&rect(x0, x0 + 4, 19, 30)).contains(&1));
        assert!(!run(&rect(x0, x0 + 11, 22, 26)).contains(&1));
        // The same 4x11 out of reach of every drop: no drop hides it.
        assert!(!run(&rect(x0 + 1, x0 + 5, 19, 30)).contains(&1));
        // A wide flat object under the wide drop fits it, not the small one;
        // both objects at once are judged each on its own.
        let flat = rect(50, 70, 12 + r - 1 - 1, 12 + r - 1 + 1);
        let mut both = flat.clone();
        for (b, &t) in both.iter_mut().zip(&rect(x0, x0 + 4, 19, 30)) {
            *b |= t;
        }
        assert_eq!(run(&both), flat);
    }

    #[test]
    fn doubts_stand_only_beside_a_drop_an_object_comes_near() {
        let (w, h) = (80usize, 30usize);
        let reach = DOUBT_REACH_PX as usize;
        // Two drops, columns 10-19 and 50-59 of rows 10-19, doubtful all
        // over, their rings and a pixel more.
        let mut glass = vec![0u8; w * h];
        for y in 10..20 {
            for x in (10..20).chain(50..60) {
                glass[y * w + x] = 1;
            }
        }
        let mut ring = glass.clone();
        morphology::dilate(&mut ring, w, h, fill::FILL_RING_PX + 1);
        // An object just within reach of the left drop, another just out of
        // reach of the right one.
        let mut objects = vec![0u8; w * h];
        for y in 12..18 {
            objects[y * w + 19 + reach] = 1;
            objects[y * w + 60 + reach] = 1;
        }
        let mut doubtful = ring.clone();
        drop_doubts_far_from_objects(
            &mut doubtful,
            &glass,
            &mut ring.clone(),
            &mut objects,
            &mut Vec::new(),
            (w, h),
        );
        assert!((0..w * h).all(|i| doubtful[i] == u8::from(i % w < 40 && ring[i] != 0)));
    }

    /// Three of the last frame's objects: a ghost (this frame sees what the
    /// last one saw, and its model agrees), one that left (this frame
    /// differs from the last one) and one that stayed (this frame differs
    /// from its model); only the ghost goes, though part of it is on glass.
    #[test]
    fn the_last_frames_ghosts_go_and_its_objects_stay() {
        let (w, h) = (60usize, 20usize);
        let mut last = vec![0u8; w * h];
        let (mut registered, mut disagree) = (vec![0.0f32; w * h], vec![0u8; w * h]);
        let mut glass = vec![0u8; w * h];
        for y in 5..15 {
            for x in (5..15).chain(25..35).chain(45..55) {
                last[y * w + x] = 1;
            }
            // The ghost's right part is on glass, where this frame differs.
            for x in 12..15 {
                glass[y * w + x] = 1;
                registered[y * w + x] = 50.0;
            }
            for x in 25..35 {
                registered[y * w + x] = 50.0;
            }
            for x in 45..55 {
                disagree[y * w + x] = 1;
            }
        }
        // A few pixels of the ghost off the glass differ (noise): under
        // 1 − GHOST_REGION_FRACTION of them.
        registered[5 * w + 5] = 50.0;
        let t = StillInputs {
            registered: &registered,
            agree: 9.0,
            disagree: &disagree,
            glass: &glass,
        };
        let before = last.clone();
        let mut cleared = drop_still_regions(&mut last, t, &mut Vec::new(), (w, h));
        cleared.sort_unstable();
        let want: Vec<usize> = (0..w * h)
            .filter(|&i| before[i] != 0 && last[i] == 0)
            .collect();
        assert_eq!(cleared, want, "the pixels cleared are returned");
        for i in 0..w * h {
            assert_eq!(
                last[i],
                u8::from(before[i] != 0 && i % w >= 20),
                "pixel {i}"
            );
        }
    }

    #[test]
    fn a_drop_smoothed_a_pixel_wide_is_trimmed_back_to_its_edge() {
        let (w, h) = (40usize, 30usize);
        let drop = disc(8.0);
        // The smoothing's mask: the drop and a pixel around it.
        let mut found = drop.clone();
        morphology::dilate(&mut found, w, h, 1);
        assert!(found.iter().zip(&drop).any(|(&f, &d)| f > d));
        // The views agree outside the drop, and at a few pixels inside it
        // (its refracted view matches the scene there): those stay.
        let mut agree: Vec<u8> = drop.iter().map(|&d| 1 - d).collect();
        agree[15 * w + 20] = 1;
        agree[15 * w + 13] = 1;
        let mut scratch = vec![0u8; w * h];
        trim_agreeing_rim(&mut found, &agree, &mut scratch, w, h);
        assert_eq!(found, drop);
        // A mask that agrees nowhere stays as it is.
        let mut grown = drop.clone();
        morphology::dilate(&mut grown, w, h, 1);
        let before = grown.clone();
        trim_agreeing_rim(&mut grown, &vec![0u8; w * h], &mut scratch, w, h);
        assert_eq!(grown, before);
    }

    /// A walker's silhouette (a body and two legs) of which only the head
    /// and a few pixels of one leg disagree strongly with the model, the rest
    /// weakly; a patch of weak speckle apart.
    #[test]
    fn a_walker_seen_weakly_but_for_his_head_is_recalled_whole() {
        let (w, h) = (30usize, 40usize);
        let mut silhouette = vec![0u8; w * h];
        let set = |m: &mut [u8], (x0, x1, y0, y1): (usize, usize, usize, usize)| {
            for y in y0..y1 {
                for x in x0..x1 {
                    m[y * w + x] = 1;
                }
            }
        };
        set(&mut silhouette, (12, 16, 2, 6)); // head
        set(&mut silhouette, (10, 18, 6, 22)); // body
        set(&mut silhouette, (10, 12, 22, 36)); // left leg
        set(&mut silhouette, (16, 18, 22, 36)); // right leg
        let mut speckle = vec![0u8; w * h];
        set(&mut speckle, (2, 5, 30, 33));
        let weak: Vec<u8> = silhouette
            .iter()
            .zip(&speckle)
            .map(|(&a, &b)| a | b)
            .collect();
        let mut strong = vec![0u8; w * h];
        set(&mut strong, (12, 16, 2, 6));
        strong[34 * w + 17] = 1;
        let mut labels = Vec::new();
        grow_into(&mut strong, &weak, &mut labels, w, h);
        assert_eq!(strong, silhouette);
    }

    proptest::proptest! {
        #[test]
        fn growth_keeps_the_seeds_and_adds_only_seeded_weak_regions(
            seeds in proptest::collection::vec(0u8..=1, 16 * 12),
            weak in proptest::collection::vec(0u8..=1, 16 * 12),
        ) {
            let (w, h) = (16usize, 12usize);
            let mut grown = seeds.clone();
            let mut labels = Vec::new();
            grow_into(&mut grown, &weak, &mut labels, w, h);
            proptest::prop_assert!(labels.iter().all(|&l| l == 0));
            let blobs = label::label(&weak, w, h, &mut labels);
            let mut seeded = vec![false; blobs.len() + 1];
            for (&l, &s) in labels.iter().zip(&seeds) {
                seeded[l as usize] |= s != 0 && l != 0;
            }
            for i in 0..w * h {
                let want = seeds[i] != 0 || seeded[labels[i] as usize];
                proptest::prop_assert_eq!(grown[i] != 0, want, "pixel {}", i);
            }
        }
    }

    proptest::proptest! {
        #[test]
        fn ghost_regions_are_their_definition(
            moving in proptest::collection::vec(0u8..=1, 16 * 12),
            ghostly in proptest::collection::vec(proptest::bool::weighted(0.8), 16 * 12),
            blind in proptest::collection::vec(proptest::bool::weighted(0.3), 16 * 12),
        ) {
            let (w, h) = (16usize, 12usize);
            let (mut got_moving, mut got_ghost) = (moving.clone(), vec![0u8; w * h]);
            for (i, g) in got_ghost.iter_mut().enumerate() {
                *g = match (moving[i] != 0, blind[i], ghostly[i]) {
                    (false, _, _) => 0,
                    (true, true, _) => UNWITNESSED,
                    (true, false, t) => u8::from(t),
                };
            }
            let ghost_in = got_ghost.clone();
            let mut labels = Vec::new();
            ghost_regions(&mut got_moving, &mut got_ghost, &mut labels, w, h);
            proptest::prop_assert!(labels.iter().all(|&l| l == 0));
            // Per region: a ghost when enough of its pixels are ghost-like.
            let blobs = label::label(&moving, w, h, &mut labels);
            let (mut count, mut seen) = (vec![0u32; blobs.len() + 1], vec![0u32; blobs.len() + 1]);
            for (&l, &g) in labels.iter().zip(&ghost_in) {
                count[l as usize] += u32::from(g == 1);
                seen[l as usize] += u32::from(g != UNWITNESSED);
            }
            for i in 0..w * h {
                let l = labels[i] as usize;
                let whole = l != 0
                    && seen[l] as f64 >= GHOST_WITNESSED_FRACTION * blobs[l - 1].pixels as f64
                    && count[l] as f64 >= GHOST_REGION_FRACTION * seen[l] as f64;
                proptest::prop_assert_eq!(got_ghost[i], u8::from(whole), "pixel {}", i);
                proptest::prop_assert_eq!(got_moving[i], if whole { 0 } else { moving[i] });
            }
        }
    }

    #[test]
    fn a_ghost_is_what_the_other_view_sees_with_no_object_near() {
        let (w, h) = (40usize, 30usize);
        let frame: Vec<u8> = (0..w * h)
            .flat_map(|i| {
                let v = (60 + 3 * (i % w) + (i / w)) as u8;
                [v, v, v]
            })
            .collect();
        let clear = vec![0u8; w * h];
        let g = ghosts_of(&frame, &clear);
        // Inside (the border has no 3×3 range): every pixel is a ghost.
        assert!((1..h - 1).all(|y| (1..w - 1).all(|x| g[y * w + x] == 1)));
        assert_eq!(g[0], 0);
        // An object the other view saw there: not a ghost.
        let mut near = clear.clone();
        near[15 * w + 20] = 1;
        assert_eq!(ghosts_of(&frame, &near)[15 * w + 20], 0);
        assert_eq!(ghosts_of(&frame, &near)[15 * w + 10], 1);
        // The frame shows something the other view does not: not a ghost.
        let mut person = frame.clone();
        person[3 * (15 * w + 20)..3 * (15 * w + 20) + 3].copy_from_slice(&[255, 0, 255]);
        let g = ghosts_of(&person, &clear);
        assert_eq!(g[15 * w + 20], 0);
        assert_eq!(g[15 * w + 10], 1);
        // The other view's object is the ghost of one its model holds since
        // the start: the other view is a witness there.
        let other_held = |held| Witnesses {
            glass: clear.clone(),
            other_held: vec![held],
            own: None,
        };
        let held = ghosts_seen(&frame, &near, other_held([18, 13, 22, 17]));
        assert_eq!(held[15 * w + 20], 1);
        let elsewhere = ghosts_seen(&frame, &near, other_held([0, 0, 5, 5]));
        assert_eq!(elsewhere[15 * w + 20], 0);
        // Where the other view saw the point through its glass (the same
        // sensor pixels as this frame's): no witness.
        let mut glass = clear.clone();
        glass[15 * w + 20] = 1;
        let behind_glass = |own| Witnesses {
            glass: glass.clone(),
            other_held: Vec::new(),
            own,
        };
        let g = ghosts_seen(&person, &clear, behind_glass(None));
        assert_eq!(g[15 * w + 20], UNWITNESSED);
        assert_eq!(g[15 * w + 10], 1);
        // Where this model holds a start object, this position's last frame
        // is a witness: the same pixel then as now is scene...
        let seen_before = Some((person.clone(), vec![[18, 13, 22, 17]]));
        let g = ghosts_seen(&person, &clear, behind_glass(seen_before));
        assert_eq!(g[15 * w + 20], 1);
        // ...but not beyond the start's objects, nor where it changed.
        let elsewhere = Some((person.clone(), vec![[0, 0, 5, 5]]));
        let g = ghosts_seen(&person, &clear, behind_glass(elsewhere));
        assert_eq!(g[15 * w + 20], UNWITNESSED);
        let changed = Some((frame.clone(), vec![[18, 13, 22, 17]]));
        let g = ghosts_seen(&person, &clear, behind_glass(changed));
        assert_eq!(g[15 * w + 20], UNWITNESSED);
    }

    /// A first pair of a 40×30 ramp, a person (a magenta box) in the
    /// frame on `side`, the pair's region for him said to be there.
    fn started_with_person_in(side: FrameSide) -> (Models, Vec<u8>) {
        let (w, h) = (40u32, 30u32);
        let ramp = image::RgbImage::from_fn(w, h, |x, y| {
            let v = (60 + 3 * x + y) as u8;
            image::Rgb([v, v, v])
        });
        let bbox = [10, 8, 6, 12];
        let mut person = ramp.clone();
        let mut moving = GrayImage::new(w, h);
        for y in 8..20 {
            for x in 10..16 {
                person.put_pixel(x, y, image::Rgb([255, 0, 255]));
                moving.put_pixel(x, y, image::Luma([255]));
            }
        }
        let (corrected_reference, corrected_rotated) = match side {
            FrameSide::Rotated => (ramp.clone(), person),
            _ => (person, ramp.clone()),
        };
        let r = Restoration {
            corrected_reference,
            corrected_rotated,
            moving,
            regions: vec![crate::pipeline::Region {
                kind: RegionKind::Moving,
                bbox,
                pixels: 72,
                e_reference: 0.0,
                e_rotated: 0.0,
                frame: Some(side),
                bbox_rotated: Some(bbox),
            }],
            ..Restoration::default()
        };
        let mut models = Models::new(w, h, 50.0);
        models.start_from_pair(&r, 0.0, 10.0);
        (models, ramp.into_raw())
    }

    #[test]
    fn the_first_pair_models_the_scene_behind_each_frames_own_movers() {
        let at = 3 * (14 * 40 + 12);
        for (side, k) in [(FrameSide::Reference, 0), (FrameSide::Rotated, 1)] {
            let (models, ramp) = started_with_person_in(side);
            let (model, other) = (&models.positions[k], &models.positions[1 - k]);
            // The mover's frame: the scene from the other view, at its
            // exposure; the other frame's model untouched.
            for c in 0..3 {
                let scene = ramp[at + c] as f32;
                assert!((model.rgb[at + c] - scene).abs() < 1.0, "{side:?}");
                assert!((other.rgb[at + c] - scene).abs() < 1.0, "{side:?}");
            }
            // Still not a fill source: its last frame holds him.
            assert_eq!(model.foreground[at / 3], 1);
        }
        // Which frame he was in unknown: neither view saw the scene there.
        let (models, _) = started_with_person_in(FrameSide::Unknown);
        assert_eq!(models.positions[0].rgb[at + 1], 0.0);
    }
}
