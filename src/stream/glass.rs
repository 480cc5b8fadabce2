//! The glass model: per sensor pixel, evidence that it looks through
//! something stuck on the glass.
//!
//! Between two frames taken at different pan angles, glass noise stays at
//! the same sensor pixel while the scene moves by the pan. So at a glass
//! pixel the two frames agree *unregistered* ("same" small) and disagree
//! *registered* ("registered" large); at a scene pixel it is the other way
//! round, and where both disagree something changed (a moving object, a
//! drop landing or running). Each pair of frames moves a pixel's evidence
//! one step up (glass-like) or down (clean or changed); the pixel is glass
//! from [`GLASS_AT`] steps. Two glass-like pairs in a row are needed: an
//! object whose own motion cancels the pan looks glass-like in one pair,
//! and changed in the next (the pan reverses, it does not), so it never
//! reaches the mark.

use std::ops::Range;

/// Evidence at or above which a pixel is glass noise.
pub const GLASS_AT: u8 = 2;
/// Most evidence a pixel keeps: a drop that runs or dries leaves the model
/// after `GLASS_CAP − GLASS_AT + 1` pairs.
pub const GLASS_CAP: u8 = 3;
/// Registered difference (L1 over RGB, 3×3 mean) below which the two views
/// agree: no visible glass there.
pub const AGREE_L1: f32 = 9.0;
/// Registered difference from which a pixel may be glass.
pub const DIFFER_L1: f32 = 15.0;
/// A glass pixel's unregistered difference is at most this fraction of its
/// registered one (unless its twin confirms it).
pub const SAME_FRACTION: f32 = 0.75;

/// What a pair of frames says about one pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PairVote {
    /// Stays put across the pan, unlike the scene.
    GlassLike,
    /// The registered views agree, or both comparisons differ.
    NotGlass,
    /// Too weak to tell, or outside the common view.
    Abstain,
}

/// What a pair of frames measured at one pixel of the later frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelDifferences {
    /// Against the earlier frame's same sensor pixel.
    pub same: f32,
    /// Against the earlier frame's pixel that saw the same scene point.
    pub registered: f32,
    /// `registered` at the twin: the later frame's pixel that shows the
    /// scene point the earlier frame saw at this sensor pixel. Glass here
    /// differs there too (the paper's existence test, eq. 12–13).
    pub twin_registered: f32,
}

/// The vote of one pixel. Glass-like: the registered views differ, and
/// either the unregistered ones agree (a drop over a plain background) or
/// the twin differs too (a drop over texture, whose refracted view changes
/// with the pan).
#[inline]
pub fn vote(d: PixelDifferences) -> PairVote {
    let r = d.registered;
    if r < AGREE_L1 {
        PairVote::NotGlass
    } else if r >= DIFFER_L1 && (d.same <= SAME_FRACTION * r || d.twin_registered >= DIFFER_L1) {
        PairVote::GlassLike
    } else if d.same > SAME_FRACTION * r {
        PairVote::NotGlass
    } else {
        PairVote::Abstain
    }
}

/// One pair's measurements over a frame, per pixel.
#[derive(Debug, Clone, Copy)]
pub struct PairMeasurements<'a> {
    pub same: &'a [f32],
    pub registered: &'a [f32],
    pub twin_registered: &'a [f32],
    /// 0 = outside the common view (abstains).
    pub valid: &'a [u8],
    /// The evidence, before this pair, at the earlier frame's pixel that
    /// saw this pixel's scene point: where that pixel is glass, the
    /// registered difference is its drop, not this pixel's, and this pixel
    /// abstains from being glass-like.
    pub twin_evidence: &'a [u8],
    /// 1 where something arrived at this sensor pixel: it disagrees with
    /// this position's scene model now and the previous frame saw nothing
    /// new there. A drop that lands stays at its pixels; an object whose
    /// motion cancels the pan arrives at new pixels every other frame: a
    /// pixel where something arrived abstains from being glass-like.
    pub arrived: &'a [u8],
    /// The view's brightness relative to a mid-grey one, in
    /// [[`MIN_LEVEL`], 1]: a drop on a dark scene changes it by fewer
    /// levels, so the differences are judged at this scale.
    pub level: f32,
}

/// The least [`PairMeasurements::level`]: below it sensor noise would
/// pass for glass.
pub const MIN_LEVEL: f32 = 0.3;

/// [`PairMeasurements::level`] of a corrected RGB8 frame: its mean over
/// every eighth pixel, relative to 128, within [[`MIN_LEVEL`], 1].
pub fn brightness_level(frame: &[u8]) -> f32 {
    let (sum, n) = frame
        .chunks_exact(3)
        .step_by(8)
        .fold((0u64, 0u64), |(s, n), p| {
            (s + p.iter().map(|&v| v as u64).sum::<u64>(), n + 3)
        });
    let mean = sum as f32 / n.max(1) as f32;
    (mean / 128.0).clamp(MIN_LEVEL, 1.0)
}

/// What [`update_evidence`] multiplies the differences by at `level`.
fn inv_level(level: f32) -> f32 {
    1.0 / level.clamp(MIN_LEVEL, 1.0)
}

/// Whether [`vote`] can depend on `twin_registered` for a pixel whose
/// `registered` is this: below [`DIFFER_L1`] it cannot.
#[inline]
pub fn needs_twin(registered: f32) -> bool {
    registered >= DIFFER_L1
}

/// Whether [`update_evidence`] at `level` can depend on `twin_registered`
/// at any pixel of a span of indices ([`needs_twin`]): elsewhere the twins
/// need not be measured. Each span's pixels are all tested, without an
/// early exit, so that the test vectorises.
pub fn twin_wanted(registered: &[f32], level: f32) -> impl Fn(Range<usize>) -> bool + '_ {
    let inv = inv_level(level);
    move |span| {
        registered[span]
            .iter()
            .fold(false, |any, &r| any | needs_twin(r * inv))
    }
}

/// One pair's votes into the evidence.
pub fn update_evidence(evidence: &mut [u8], m: PairMeasurements<'_>) {
    let n = evidence.len();
    assert!(m.same.len() == n && m.registered.len() == n && m.twin_registered.len() == n);
    assert!(m.valid.len() == n && m.twin_evidence.len() == n && m.arrived.len() == n);
    update_evidence_of(evidence, m, inv_level(m.level));
}

/// The loop of [`update_evidence`], without a branch a pixel (each
/// pixel's new evidence is computed, then kept where it holds data), so
/// that it vectorises.
#[multiversion::multiversion(targets("x86_64+avx2+fma"))]
fn update_evidence_of<'a>(evidence: &mut [u8], m: PairMeasurements<'a>, inv_level: f32) {
    for (i, e) in evidence.iter_mut().enumerate() {
        let d = PixelDifferences {
            same: m.same[i] * inv_level,
            registered: m.registered[i] * inv_level,
            twin_registered: m.twin_registered[i] * inv_level,
        };
        let held = (m.twin_evidence[i] >= GLASS_AT) | (m.arrived[i] != 0);
        let new = match vote(d) {
            PairVote::GlassLike if held => *e,
            PairVote::GlassLike => (*e + 1).min(GLASS_CAP),
            PairVote::NotGlass => e.saturating_sub(1),
            PairVote::Abstain => *e,
        };
        *e = if m.valid[i] != 0 { new } else { *e };
    }
}

/// The glass mask (1 = glass) from the evidence.
pub fn glass_mask(evidence: &[u8], mask: &mut [u8]) {
    for (m, &e) in mask.iter_mut().zip(evidence) {
        *m = u8::from(e >= GLASS_AT);
    }
}

#[cfg(test)]
mod tests {
    use super::super::scene;
    use super::*;
    use crate::pipeline::geometry::PanMap;
    use proptest::prelude::*;

    fn one(e: &mut [u8; 1], v: (f32, f32, f32), twin_evidence: u8) {
        one_at(e, v, (twin_evidence, 0), 1.0);
    }

    /// One pair's vote with (twin evidence, arrived) at brightness `level`.
    fn one_at(
        e: &mut [u8; 1],
        (s, r, t): (f32, f32, f32),
        (twin_evidence, arrived): (u8, u8),
        level: f32,
    ) {
        let m = PairMeasurements {
            same: &[s],
            registered: &[r],
            twin_registered: &[t],
            valid: &[1],
            twin_evidence: &[twin_evidence],
            arrived: &[arrived],
            level,
        };
        update_evidence(e, m);
    }

    fn run(votes: &[(f32, f32, f32)]) -> Vec<bool> {
        let mut e = [0u8];
        votes
            .iter()
            .map(|&v| {
                one(&mut e, v, 0);
                e[0] >= GLASS_AT
            })
            .collect()
    }

    /// (same, registered, twin_registered)
    const GLASS: (f32, f32, f32) = (4.0, 40.0, 3.0);
    const GLASS_ON_TEXTURE: (f32, f32, f32) = (35.0, 40.0, 30.0);
    const CHANGED: (f32, f32, f32) = (40.0, 40.0, 3.0);
    const CLEAN: (f32, f32, f32) = (30.0, 3.0, 40.0);

    #[test]
    fn a_new_drop_is_glass_after_two_glass_like_pairs() {
        // It lands (both comparisons change), then stays put.
        assert_eq!(
            run(&[CLEAN, CHANGED, GLASS, GLASS]),
            [false, false, false, true]
        );
    }

    #[test]
    fn a_drop_over_texture_is_glass_when_its_twin_differs_too() {
        assert_eq!(run(&[GLASS_ON_TEXTURE, GLASS_ON_TEXTURE]), [false, true]);
    }

    #[test]
    fn an_object_cancelling_the_pan_every_other_pair_never_becomes_glass() {
        let alternating: Vec<_> = (0..40)
            .map(|k| if k % 2 == 0 { GLASS } else { CHANGED })
            .collect();
        assert!(run(&alternating).iter().all(|&g| !g));
    }

    #[test]
    fn a_drop_that_dries_leaves_within_two_pairs() {
        let mut seq = vec![GLASS; 10];
        seq.extend([CLEAN, CLEAN, CLEAN]);
        let got = run(&seq);
        assert!(got[9]);
        assert!(!got[11], "{got:?}");
    }

    proptest! {
        #[test]
        fn evidence_stays_in_its_range(votes in proptest::collection::vec((0.0f32..80.0, 0.0f32..80.0, 0.0f32..80.0), 1..60)) {
            let mut e = [0u8];
            for v in votes {
                one(&mut e, v, 0);
                prop_assert!(e[0] <= GLASS_CAP);
            }
        }

        #[test]
        fn a_pixel_that_differs_unregistered_and_not_at_its_twin_is_never_glass_like(
            r in 0.0f32..255.0, k in (SAME_FRACTION + 0.01)..5.0, t in 0.0f32..DIFFER_L1,
        ) {
            let d = PixelDifferences { same: k * r, registered: r, twin_registered: t };
            prop_assert_ne!(vote(d), PairVote::GlassLike);
        }

        #[test]
        fn the_vote_ignores_the_twin_where_it_is_not_needed(
            r in 0.0f32..255.0, s in 0.0f32..255.0, t in 0.0f32..255.0, u in 0.0f32..255.0,
        ) {
            let d = |twin_registered| PixelDifferences { same: s, registered: r, twin_registered };
            if !needs_twin(r) {
                prop_assert_eq!(vote(d(t)), vote(d(u)));
            }
            // And the twin is needed where it can turn the vote.
            if r >= DIFFER_L1 && s > SAME_FRACTION * r {
                prop_assert!(needs_twin(r));
                prop_assert_ne!(vote(d(0.0)), vote(d(DIFFER_L1)));
            }
        }

        #[test]
        fn a_span_is_wanted_where_one_of_its_pixels_needs_its_twin(
            registered in proptest::collection::vec(0.0f32..40.0, 1..40),
            level in 0.1f32..1.0,
            cut in any::<proptest::sample::Index>(),
        ) {
            let wanted = twin_wanted(&registered, level);
            let (a, b) = (cut.index(registered.len()), registered.len());
            let want = registered[a..b].iter().any(|&r| needs_twin(r * inv_level(level)));
            prop_assert_eq!(wanted(a..b), want);
        }

        #[test]
        fn a_pixel_whose_views_agree_registered_is_never_glass_like(r in 0.0f32..AGREE_L1, s in 0.0f32..255.0, t in 0.0f32..255.0) {
            let d = PixelDifferences { same: s, registered: r, twin_registered: t };
            prop_assert_eq!(vote(d), PairVote::NotGlass);
        }
    }

    /// [`scene::reverse_warped_disagreement`] of `frame` with `src`.
    fn reverse(
        frame: &[u8],
        src: &[u8],
        map: &PanMap,
        scale: f32,
        size: (usize, usize),
        out: &mut [f32],
    ) {
        let source = scene::Resampled {
            src,
            to_src: map,
            scale,
        };
        scene::reverse_warped_disagreement(frame, source, size, out);
    }

    /// A 20×12 frame of vertical stripes (black and white, 1 px), and the
    /// identity map.
    fn stripes() -> (Vec<u8>, PanMap) {
        let (w, h) = (20usize, 12usize);
        let frame = (0..w * h)
            .flat_map(|i| [if i % 2 == 0 { 0 } else { 250 }; 3])
            .collect();
        (frame, PanMap::new(0.0, 30.0, 9.5, 5.5))
    }

    #[test]
    fn mud_on_a_contrasted_texture_differs_seen_from_the_texture() {
        let (w, h) = (20usize, 12usize);
        let (texture, map) = stripes();
        // Grey mud over the middle: within every 3×3 range of the stripes.
        let mut muddy = texture.clone();
        for y in 3..9 {
            for x in 6..14 {
                muddy[3 * (y * w + x)..3 * (y * w + x) + 3].fill(120);
            }
        }
        let mut back = vec![0.0; w * h];
        reverse(&muddy, &texture, &map, 1.0, (w, h), &mut back);
        // Inside the mud the stripes' pixel is 120 (or 130) levels per
        // channel outside the mud's range.
        let centre = back[6 * w + 10].min(back[6 * w + 9]);
        assert!(centre >= 3.0 * 119.0, "{centre}");
        // Far from the mud the two views are the same: no difference.
        assert_eq!(back[w + 2], 0.0);
        // Mud-free views, the same frame: nothing anywhere.
        reverse(&texture, &texture, &map, 1.0, (w, h), &mut back);
        assert!(back.iter().all(|&d| d == 0.0));
    }

    #[test]
    fn an_edge_shifted_by_under_a_pixel_is_no_difference() {
        // A step edge, the earlier frame's view of it shifted by 0.6 px:
        // its bilinear sample lies between the step's two sides.
        let (w, h) = (20usize, 12usize);
        let step: Vec<u8> = (0..w * h)
            .flat_map(|i| [if i % w < 10 { 30 } else { 200 }; 3])
            .collect();
        let f = 30.0;
        let shift = PanMap::new((0.6f64 / f).atan(), f, 9.5, 5.5);
        let mut back = vec![9.0; w * h];
        reverse(&step, &step, &shift, 1.0, (w, h), &mut back);
        assert!(back.iter().all(|&d| d == 0.0), "{back:?}");
        // The earlier frame darker by a factor: its samples scaled back.
        let dark: Vec<u8> = step.iter().map(|&v| v / 2).collect();
        reverse(&step, &dark, &shift, 2.0, (w, h), &mut back);
        assert!(back.iter().all(|&d| d < 1e-3), "{back:?}");
    }

    #[test]
    fn outside_the_common_view_evidence_holds() {
        let mut e = [2u8];
        let m = PairMeasurements {
            same: &[50.0],
            registered: &[2.0],
            twin_registered: &[0.0],
            valid: &[0],
            twin_evidence: &[0],
            arrived: &[0],
            level: 1.0,
        };
        update_evidence(&mut e, m);
        assert_eq!(e[0], 2);
    }

    #[test]
    fn where_something_arrived_a_glass_like_pair_abstains() {
        // An object cancelling the pan in one pair has just arrived at its
        // pixels: the vote holds the evidence where it was.
        for start in 0..=GLASS_CAP {
            let mut e = [start];
            one_at(&mut e, GLASS, (0, 1), 1.0);
            assert_eq!(e[0], start);
        }
    }

    #[test]
    fn a_faint_drop_on_a_dark_scene_is_judged_at_its_level() {
        // Half the levels of a drop that is glass-like on a mid-grey scene.
        let faint = (GLASS.0 / 2.0, DIFFER_L1 * 0.6, GLASS.2 / 2.0);
        let judged = |faint: (f32, f32, f32), level: f32| {
            let mut e = [0u8];
            for _ in 0..2 {
                one_at(&mut e, faint, (0, 0), level);
            }
            e[0] >= GLASS_AT
        };
        assert!(!judged(faint, 1.0), "too faint for a bright scene");
        assert!(judged(faint, 0.5), "a drop on a dark scene");
        // Sensor noise's few levels are never glass, however dark.
        let noise = (1.0, AGREE_L1 * MIN_LEVEL * 0.9, 1.0);
        assert!(!judged(noise, MIN_LEVEL) && !judged(noise, 0.01));
    }

    #[test]
    fn the_level_is_the_mean_brightness_within_its_range() {
        assert_eq!(brightness_level(&[64u8; 3 * 100]), 0.5);
        assert_eq!(brightness_level(&[250u8; 3 * 100]), 1.0);
        assert_eq!(brightness_level(&[5u8; 3 * 100]), MIN_LEVEL);
    }

    #[test]
    fn the_twin_of_known_glass_is_not_glass() {
        // Sky at this pixel in both frames, the drop at its registered twin.
        let mut e = [0u8];
        for _ in 0..5 {
            one(&mut e, GLASS, GLASS_AT);
        }
        assert_eq!(e[0], 0);
    }
}
