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
/// registered one.
pub const SAME_FRACTION: f32 = 0.5;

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

/// The vote of one pixel from its unregistered (`same`) and registered
/// (`registered`) differences.
#[inline]
pub fn vote(same: f32, registered: f32) -> PairVote {
    if registered < AGREE_L1 {
        PairVote::NotGlass
    } else if same > SAME_FRACTION * registered {
        PairVote::NotGlass
    } else if registered >= DIFFER_L1 {
        PairVote::GlassLike
    } else {
        PairVote::Abstain
    }
}

/// One pair's votes into the evidence. `valid` 0 = outside the common view
/// (abstains). `twin` is the evidence, before this pair, at the previous
/// frame's pixel that shows this pixel's scene point: where that pixel is
/// glass, the registered difference is its drop, not this pixel's (the
/// paper's twin), and the pixel abstains from being glass-like.
pub fn update_evidence(
    evidence: &mut [u8],
    same: &[f32],
    registered: &[f32],
    valid: &[u8],
    twin: &[u8],
) {
    assert!(evidence.len() == same.len() && same.len() == registered.len());
    assert!(valid.len() == evidence.len() && twin.len() == evidence.len());
    for ((((e, &s), &r), &v), &t) in evidence
        .iter_mut()
        .zip(same)
        .zip(registered)
        .zip(valid)
        .zip(twin)
    {
        if v == 0 {
            continue;
        }
        *e = match vote(s, r) {
            PairVote::GlassLike if t >= GLASS_AT => *e,
            PairVote::GlassLike => (*e + 1).min(GLASS_CAP),
            PairVote::NotGlass => e.saturating_sub(1),
            PairVote::Abstain => *e,
        };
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
    use super::*;
    use proptest::prelude::*;

    fn run(votes: &[(f32, f32)]) -> Vec<bool> {
        let mut e = [0u8];
        votes
            .iter()
            .map(|&(s, r)| {
                update_evidence(&mut e, &[s], &[r], &[1], &[0]);
                e[0] >= GLASS_AT
            })
            .collect()
    }

    const GLASS: (f32, f32) = (4.0, 40.0);
    const CHANGED: (f32, f32) = (40.0, 40.0);
    const CLEAN: (f32, f32) = (30.0, 3.0);

    #[test]
    fn a_new_drop_is_glass_after_two_glass_like_pairs() {
        // It lands (both comparisons change), then stays put.
        assert_eq!(
            run(&[CLEAN, CHANGED, GLASS, GLASS]),
            [false, false, false, true]
        );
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
        fn evidence_stays_in_its_range(votes in proptest::collection::vec((0.0f32..80.0, 0.0f32..80.0), 1..60)) {
            let mut e = [0u8];
            for (s, r) in votes {
                update_evidence(&mut e, &[s], &[r], &[1], &[0]);
                prop_assert!(e[0] <= GLASS_CAP);
            }
        }

        #[test]
        fn a_pixel_that_looks_different_unregistered_is_never_glass_like(r in 0.0f32..255.0, k in 0.51f32..5.0) {
            prop_assert_ne!(vote(k * r, r), PairVote::GlassLike);
        }
    }

    #[test]
    fn outside_the_common_view_evidence_holds() {
        let mut e = [2u8];
        update_evidence(&mut e, &[50.0], &[2.0], &[0], &[0]);
        assert_eq!(e[0], 2);
    }

    #[test]
    fn the_twin_of_known_glass_is_not_glass() {
        // Sky at this pixel in both frames, the drop at its registered twin.
        let mut e = [0u8];
        for _ in 0..5 {
            update_evidence(&mut e, &[GLASS.0], &[GLASS.1], &[1], &[GLASS_AT]);
        }
        assert_eq!(e[0], 0);
    }
}
