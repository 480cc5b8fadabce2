//! Stage 7: labelling and noise judgment (eq. 12–13, Tables 1 and 2).
//!
//! A drop on the glass sits at the same raw pixel in both frames, so after
//! registration it shows twice in H: at p on the reference image and at
//! M⁻¹(p) on the transformed one, M being the pan map reference → rotated.
//! For each region the existence rate is measured under both hypotheses by
//! looking up H where the region's twin would be:
//! - noise on the reference image at p: twin at M⁻¹(p);
//! - noise on the transformed image at p: twin at M(p).
//!
//! Score 1 where H = 1, 0 where H = 0, 0.5 outside the common view (Table 1).
//! Written with M and M⁻¹ the rule needs no left/right swap for θ < 0.

use super::extract::rgb_distance;
use super::geometry::Twins;
use super::label::{Blob, Regions};
use super::registration::map_row;
use super::simd::truncate;
use super::{FrameSide, RegionKind};

/// What the judgment reads of a registered pair: full frames, in reference
/// pixels except `rotated`.
#[derive(Debug, Clone, Copy)]
pub struct Evidence<'a> {
    /// The corrected reference frame, interleaved RGB.
    pub reference: &'a [f32],
    /// The corrected rotated frame, in its own pixels.
    pub rotated: &'a [f32],
    /// Eq. 7's gain, rotated → reference brightness.
    pub gain: f32,
    /// The rotated frame registered onto the reference (gain applied).
    pub transformed: &'a [f32],
    /// D, the difference image.
    pub d: &'a [f32],
    /// H, 1 in a region.
    pub h_mask: &'a [u8],
    /// The common view.
    pub common: &'a [u8],
    pub twins: &'a Twins,
}

/// The judgment of every region (index `k` for label `k + 1`): its kind,
/// its existence rates, and the frame a moving one is on, measured at most
/// once per region ([`Judgment::side`]).
#[derive(Debug, Clone, Default)]
pub struct Judgment {
    pub kinds: Vec<RegionKind>,
    pub rates: Vec<(f32, f32)>,
    sides: Vec<Option<FrameSide>>,
}

impl Judgment {
    /// Regions of `kinds` with their `rates`, no side measured yet.
    pub fn new(kinds: Vec<RegionKind>, rates: Vec<(f32, f32)>) -> Judgment {
        let sides = vec![None; kinds.len()];
        Judgment {
            kinds,
            rates,
            sides,
        }
    }

    /// [`moving_side`] of region `k`, measured on its first call and kept
    /// until [`split_mixed`] changes the region.
    pub fn side(&mut self, k: usize, regions: &Regions, evidence: &Evidence<'_>) -> FrameSide {
        *self.sides[k].get_or_insert_with(|| {
            moving_side(regions, Regions::id(k), &regions.blobs[k], evidence)
        })
    }

    fn push(&mut self, kind: RegionKind, rates: (f32, f32)) {
        self.kinds.push(kind);
        self.rates.push(rates);
        self.sides.push(None);
    }
}

/// Existence rates `(E_reference, E_rotated)` of every labelled region.
pub fn existence_rates(regions: &Regions, evidence: &Evidence<'_>) -> Vec<(f32, f32)> {
    let (labels, blobs, w, h) = (
        &regions.labels[..],
        &regions.blobs[..],
        regions.width,
        regions.height,
    );
    let (h_mask, common) = (evidence.h_mask, evidence.common);
    let Twins { map, inverse } = evidence.twins;
    // The twin of a noise region is another region: a pan wider than the
    // drop separates the two. A twin position inside the region itself is
    // the region overlapping its own shifted copy, as a slow object whose two
    // positions merged does, and scores 0.
    let score = |x: f32, y: f32, id: u32| -> f32 {
        // Nearest pixel; positions behind the camera come as NaN.
        let (xr, yr) = (x + 0.5, y + 0.5);
        if !(xr >= 0.0 && yr >= 0.0 && xr < w as f32 && yr < h as f32) {
            return 0.5;
        }
        let j = truncate(yr) as usize * w + truncate(xr) as usize;
        if common[j] == 0 {
            0.5
        } else if h_mask[j] != 0 && labels[j] != id {
            1.0
        } else {
            0.0
        }
    };
    // Twin positions a row of a bounding box at a time.
    let mut buf = vec![0.0f32; 4 * w];
    blobs
        .iter()
        .enumerate()
        .map(|(k, b)| {
            let id = k as u32 + 1;
            let (x0, bw) = (b.x0 as usize, (b.x1 - b.x0 + 1) as usize);
            let (ix, rest) = buf.split_at_mut(w);
            let (iy, rest) = rest.split_at_mut(w);
            let (mx, my) = rest.split_at_mut(w);
            let (mut n_ref, mut n_rot) = (0.0f64, 0.0f64);
            for y in b.y0 as usize..=b.y1 as usize {
                map_row(inverse, y, x0, 1, &mut ix[..bw], &mut iy[..bw]);
                map_row(map, y, x0, 1, &mut mx[..bw], &mut my[..bw]);
                let (mut row_ref, mut row_rot) = (0.0f32, 0.0f32);
                for (k, &l) in labels[y * w + x0..y * w + x0 + bw].iter().enumerate() {
                    if l == id {
                        row_ref += score(ix[k], iy[k], id);
                        row_rot += score(mx[k], my[k], id);
                    }
                }
                n_ref += row_ref as f64;
                n_rot += row_rot as f64;
            }
            let n = b.pixels.max(1) as f64;
            ((n_ref / n) as f32, (n_rot / n) as f32)
        })
        .collect()
}

/// Table 2, for either sign of θ.
pub fn decide(e_reference: f32, e_rotated: f32, t2: f32) -> RegionKind {
    if e_reference < t2 && e_rotated < t2 {
        RegionKind::Moving
    } else if e_reference >= t2 && e_reference > e_rotated {
        RegionKind::NoiseReference
    } else {
        RegionKind::NoiseRotated
    }
}

/// Bounds of the automatic T2. Its upper end is 0.5 so that noise whose twin
/// lies entirely outside the common view (rate 0.5 by Table 1) is still noise.
pub const T2_RANGE: (f32, f32) = (0.3, 0.5);

/// T2 chosen from the pair: the middle of the widest gap between the regions'
/// best existence rates inside [`T2_RANGE`].
pub fn auto_t2(rates: &[(f32, f32)]) -> f32 {
    let (lo, hi) = T2_RANGE;
    let mut v: Vec<f32> = rates
        .iter()
        .map(|&(a, b)| a.max(b))
        .filter(|&m| m > lo && m < hi)
        .collect();
    v.push(lo);
    v.push(hi);
    v.sort_by(f32::total_cmp);
    let (mut best_gap, mut t2) = (-1.0f32, 0.5 * (lo + hi));
    for pair in v.windows(2) {
        if pair[1] - pair[0] > best_gap {
            best_gap = pair[1] - pair[0];
            t2 = 0.5 * (pair[0] + pair[1]);
        }
    }
    t2
}

/// Smallest part (pixels) of a moving region that [`split_mixed`] takes out
/// as noise.
pub const MIN_SPLIT_PX: u32 = 25;

/// Below this existence rate the shape test alone is weak evidence of noise:
/// an object that moved about as far as the pan shifted the glass matches its
/// own shifted copy partly, and the raw pixels decide ([`weak_noise_is_moving`]).
pub const E_CONFIDENT: f32 = 0.7;

/// How much the raw pixel that a noise hypothesis puts on the glass changed
/// between the frames, against D: the median over the region of
/// |reference(r) − gain·rotated(r)| / D, with r = p for noise on the
/// reference and r = M(p) for noise on the rotated image. Glass stays put:
/// well below 1 for mud, mostly below [`RAW_CHANGE_MAX`] for drops (their
/// refracted view shifts a little with the pan); about 1 for an object or
/// the scene.
pub fn raw_change_ratio(
    regions: &Regions,
    k: usize,
    kind: RegionKind,
    evidence: &Evidence<'_>,
) -> Option<f32> {
    let (labels, blob, w, h) = (
        &regions.labels[..],
        &regions.blobs[k],
        regions.width,
        regions.height,
    );
    let id = Regions::id(k);
    let Evidence {
        reference,
        rotated,
        gain,
        d,
        ..
    } = *evidence;
    let map = &evidence.twins.map;
    let mut ratios = Vec::with_capacity(blob.pixels as usize);
    for y in blob.y0 as usize..=blob.y1 as usize {
        for x in blob.x0 as usize..=blob.x1 as usize {
            let i = y * w + x;
            if labels[i] != id || d[i] <= 0.0 {
                continue;
            }
            let r = match kind {
                RegionKind::NoiseReference => i,
                RegionKind::NoiseRotated => match twin_raw(map.apply(x as f64, y as f64), w, h) {
                    Some(r) => r,
                    None => continue,
                },
                RegionKind::Moving => return None,
            };
            let change = rgb_distance(
                &reference[3 * r..3 * r + 3],
                &rotated[3 * r..3 * r + 3],
                gain,
            );
            ratios.push(change / d[i]);
        }
    }
    if ratios.is_empty() {
        return None;
    }
    let mid = ratios.len() / 2;
    Some(*ratios.select_nth_unstable_by(mid, f32::total_cmp).1)
}

/// Whether a region judged noise on weak shape evidence (its best existence
/// rate below [`E_CONFIDENT`]) is a moving object after all: its raw pixels
/// changed like the scene's rather than like glass, or the frame that shows
/// a contour along the region's border ([`moving_side`]) is not the frame
/// the noise was put on.
pub fn weak_noise_is_moving(
    kind: RegionKind,
    rates: (f32, f32),
    raw_ratio: Option<f32>,
    side: FrameSide,
) -> bool {
    let contradicts = matches!(
        (kind, side),
        (RegionKind::NoiseReference, FrameSide::Rotated)
            | (RegionKind::NoiseRotated, FrameSide::Reference)
    );
    rates.0.max(rates.1) < E_CONFIDENT
        && (contradicts || raw_ratio.is_some_and(|r| r > RAW_CHANGE_MAX))
}

/// A pixel of a moving region is taken for glass noise without a twin in
/// another region when its raw pixel changed by less than this fraction of D.
pub const RAW_CHANGE_MAX: f32 = 0.5;

/// Splits noise out of regions judged moving. A drop touching a moving
/// object merges with it in H, and the merged region fails the shape test as
/// a whole; so does a chain of drops close enough to merge with each other's
/// twins. Each pixel of a moving region is tested on its own, under both
/// hypotheses: it is noise when its twin lies in H in another region, or
/// anywhere in H while its raw pixel (the glass spot the hypothesis names)
/// barely changed between the frames, as glass does and a moving object does
/// not. Each connected set of at least [`MIN_SPLIT_PX`] such pixels becomes a
/// region of its own. Updates `regions` and `judgment` in place; a moving
/// region left with no pixels keeps its entry with `pixels == 0`.
pub fn split_mixed(regions: &mut Regions, judgment: &mut Judgment, evidence: &Evidence<'_>) {
    let (w, h) = (regions.width, regions.height);
    let Evidence {
        reference,
        rotated,
        gain,
        d,
        h_mask,
        common,
        ..
    } = *evidence;
    let Twins { map, inverse } = evidence.twins;
    // The nearest pixel to a mapped position (NaN behind the camera).
    let nearest = |x: f32, y: f32| -> Option<usize> {
        let (xr, yr) = (x + 0.5, y + 0.5);
        (xr >= 0.0 && yr >= 0.0 && xr < w as f32 && yr < h as f32)
            .then(|| truncate(yr) as usize * w + truncate(xr) as usize)
    };
    // The twin's pixel index, where it lies in H inside the common view.
    let twin = |x: f32, y: f32| -> Option<usize> {
        nearest(x, y).filter(|&j| common[j] != 0 && h_mask[j] != 0)
    };
    // Twin positions under both hypotheses, a row of a bounding box at a time.
    let (mut ix, mut iy, mut mx, mut my) = (
        vec![0.0f32; w],
        vec![0.0f32; w],
        vec![0.0f32; w],
        vec![0.0f32; w],
    );
    let raw_change = |r: usize| {
        rgb_distance(
            &reference[3 * r..3 * r + 3],
            &rotated[3 * r..3 * r + 3],
            gain,
        )
    };
    let original = regions.blobs.len();
    let mut local = Vec::new();
    let mut local_labels = Vec::new();
    for k in 0..original {
        if judgment.kinds[k] != RegionKind::Moving {
            continue;
        }
        let id = Regions::id(k);
        let b = regions.blobs[k];
        let (labels, kinds) = (&regions.labels, &judgment.kinds);
        let (bw, bh) = ((b.x1 - b.x0 + 1) as usize, (b.y1 - b.y0 + 1) as usize);
        // 1: noise on the reference, 2: noise on the rotated image.
        local.clear();
        local.resize(bw * bh, 0u8);
        for ly in 0..bh {
            let y = b.y0 as usize + ly;
            map_row(inverse, y, b.x0 as usize, 1, &mut ix[..bw], &mut iy[..bw]);
            map_row(map, y, b.x0 as usize, 1, &mut mx[..bw], &mut my[..bw]);
            for lx in 0..bw {
                let i = y * w + b.x0 as usize + lx;
                if labels[i] != id {
                    continue;
                }
                let mut best: Option<(u8, f32)> = None;
                for (class, (px, py)) in [(1u8, (ix[lx], iy[lx])), (2u8, (mx[lx], my[lx]))] {
                    let Some(j) = twin(px, py) else { continue };
                    // The raw pixel that would be on the glass.
                    let glass = if class == 1 { Some(i) } else { nearest(px, py) };
                    let change = glass.map(raw_change).unwrap_or(f32::INFINITY);
                    // A twin in another region counts unless that region is a
                    // moving object (whose parts match each other's shifts).
                    let other = labels[j] != id
                        && (labels[j] == 0 || kinds[labels[j] as usize - 1] != RegionKind::Moving);
                    let still = change < RAW_CHANGE_MAX * d[i];
                    if (other || still) && best.is_none_or(|(_, c)| change < c) {
                        // Bit 4: taken on raw stillness alone.
                        best = Some((if other { class } else { class | 4 }, change));
                    }
                }
                if let Some((class, _)) = best {
                    local[ly * bw + lx] = class;
                }
            }
        }
        for (class, kind) in [
            (1u8, RegionKind::NoiseReference),
            (2u8, RegionKind::NoiseRotated),
        ] {
            let mask: Vec<u8> = local.iter().map(|&c| (c & 3 == class) as u8).collect();
            let parts = super::label::label(&mask, bw, bh, &mut local_labels);
            for (pk, part) in parts.iter().enumerate() {
                if part.pixels < MIN_SPLIT_PX {
                    continue;
                }
                let new_id = regions.blobs.len() as u32 + 1;
                let relabel = |labels: &mut [u32], to: u32| {
                    for ly in part.y0 as usize..=part.y1 as usize {
                        for lx in part.x0 as usize..=part.x1 as usize {
                            if local_labels[ly * bw + lx] == pk as u32 + 1 {
                                labels[(b.y0 as usize + ly) * w + b.x0 as usize + lx] = to;
                            }
                        }
                    }
                };
                relabel(&mut regions.labels, new_id);
                let blob = Blob {
                    pixels: part.pixels,
                    x0: b.x0 + part.x0,
                    y0: b.y0 + part.y0,
                    x1: b.x0 + part.x1,
                    y1: b.y0 + part.y1,
                };
                // The part must show its contour on the frame it is noise on:
                // an object that moved by about the pan matches its own shift
                // in flat surroundings, but its contour is on the other frame.
                let side = moving_side(regions, new_id, &blob, evidence);
                let expected = if class == 1 {
                    FrameSide::Reference
                } else {
                    FrameSide::Rotated
                };
                let on_stillness = (0..bw * bh)
                    .filter(|&li| local_labels[li] == pk as u32 + 1 && local[li] & 4 != 0)
                    .count() as u32;
                // Stillness alone is weak in flat surroundings: then the
                // contour must confirm the frame.
                let unconfirmed = side == FrameSide::Unknown && 2 * on_stillness <= part.pixels;
                let wrong = side != expected && !unconfirmed;
                if wrong {
                    relabel(&mut regions.labels, id);
                    continue;
                }
                regions.blobs.push(blob);
                judgment.push(kind, if class == 1 { (1.0, 0.0) } else { (0.0, 1.0) });
            }
        }
        // What is left of the moving region.
        let mut rest = Blob {
            pixels: 0,
            x0: u32::MAX,
            y0: u32::MAX,
            x1: 0,
            y1: 0,
        };
        for y in b.y0..=b.y1 {
            for x in b.x0..=b.x1 {
                if regions.labels[y as usize * w + x as usize] == id {
                    rest.pixels += 1;
                    rest.x0 = rest.x0.min(x);
                    rest.y0 = rest.y0.min(y);
                    rest.x1 = rest.x1.max(x);
                    rest.y1 = rest.y1.max(y);
                }
            }
        }
        let rest = if rest.pixels == 0 {
            Blob {
                x0: b.x0,
                y0: b.y0,
                x1: b.x0,
                y1: b.y0,
                ..rest
            }
        } else {
            rest
        };
        // A region that lost pixels shows another border: measure again.
        if rest != b {
            judgment.sides[k] = None;
        }
        regions.blobs[k] = rest;
    }
}

/// The pixel index nearest to `pos`, inside the image.
fn twin_raw(pos: Option<(f64, f64)>, w: usize, h: usize) -> Option<usize> {
    let (x, y) = pos?;
    let (xi, yi) = (x.round(), y.round());
    (xi >= 0.0 && yi >= 0.0 && xi < w as f64 && yi < h as f64)
        .then(|| yi as usize * w + xi as usize)
}

/// Which frame a moving region shows its object in. The frame that holds the
/// object shows a contour along the region's border; the other frame shows
/// background continuing across it. Compares the mean colour step across the
/// border in both frames. `blob` is the region labelled `id` in `regions`
/// (which may not list it yet).
pub fn moving_side(regions: &Regions, id: u32, blob: &Blob, evidence: &Evidence<'_>) -> FrameSide {
    let (labels, w, h) = (&regions.labels[..], regions.width, regions.height);
    let Evidence {
        reference,
        transformed,
        common,
        ..
    } = *evidence;
    let dist = |img: &[f32], i: usize, j: usize| {
        rgb_distance(&img[3 * i..3 * i + 3], &img[3 * j..3 * j + 3], 1.0) as f64
    };
    let (mut c_ref, mut c_rot, mut n) = (0.0f64, 0.0f64, 0u32);
    let x_end = (blob.x1 as usize + 1).min(w - 1);
    let y_end = (blob.y1 as usize + 1).min(h - 1);
    for y in (blob.y0 as usize).saturating_sub(1)..=y_end {
        for x in (blob.x0 as usize).saturating_sub(1)..=x_end {
            let i = y * w + x;
            if labels[i] != id {
                continue;
            }
            // Outer neighbours two pixels out, so the step spans the border's blur.
            for (dx, dy) in [(2isize, 0isize), (-2, 0), (0, 2), (0, -2)] {
                let (nx, ny) = (x as isize + dx, y as isize + dy);
                if nx < 0 || ny < 0 || nx >= w as isize || ny >= h as isize {
                    continue;
                }
                let j = ny as usize * w + nx as usize;
                let k = (y as isize + dy / 2) as usize * w + (x as isize + dx / 2) as usize;
                if labels[j] == 0 && labels[k] == 0 && common[j] != 0 {
                    c_ref += dist(reference, i, j);
                    c_rot += dist(transformed, i, j);
                    n += 1;
                }
            }
        }
    }
    if n < 8 {
        return FrameSide::Unknown;
    }
    if c_ref > 1.3 * c_rot {
        FrameSide::Reference
    } else if c_rot > 1.3 * c_ref {
        FrameSide::Rotated
    } else {
        FrameSide::Unknown
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_drop_and_its_twin_have_the_rates_of_their_hypotheses() {
        // Drop A on the reference at p; its twin B where the transformed image
        // shows it, M⁻¹(p). A must score 1 as reference noise and 0 as
        // rotated noise; B the other way round. Outside the common view, ½.
        let (w, h, f) = (120usize, 80usize, 100.0);
        let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
        let map = super::super::geometry::PanMap::new(0.1, f, cx, cy);
        let inverse = super::super::geometry::PanMap::inverse(0.1, f, cx, cy);
        let (tx, ty) = inverse.apply(60.0, 40.0).unwrap();
        let mut mask = vec![0u8; w * h];
        for y in 0..h {
            for x in 0..w {
                let (xf, yf) = (x as f64, y as f64);
                let disc = |cx: f64, cy: f64| (xf - cx).powi(2) + (yf - cy).powi(2) <= 16.0;
                mask[y * w + x] = (disc(60.0, 40.0) || disc(tx, ty)) as u8;
            }
        }
        let mut labels = Vec::new();
        let blobs = super::super::label::label(&mask, w, h, &mut labels);
        assert_eq!(blobs.len(), 2);
        let a = labels[40 * w + 60] as usize - 1;
        let b = labels[ty.round() as usize * w + tx.round() as usize] as usize - 1;
        let regions = Regions {
            labels,
            blobs,
            width: w,
            height: h,
        };
        let twins = Twins { map, inverse };
        let common = vec![255u8; w * h];
        let flat = vec![0.0f32; 3 * w * h];
        let evidence = |common| Evidence {
            reference: &flat,
            rotated: &flat,
            gain: 1.0,
            transformed: &flat,
            d: &flat[..w * h],
            h_mask: &mask,
            common,
            twins: &twins,
        };
        let rates = existence_rates(&regions, &evidence(&common));
        assert!(rates[a].0 > 0.9 && rates[a].1 < 0.1, "{:?}", rates[a]);
        assert!(rates[b].1 > 0.9 && rates[b].0 < 0.1, "{:?}", rates[b]);
        let none = vec![0u8; w * h];
        let rates = existence_rates(&regions, &evidence(&none));
        assert_eq!(rates[a], (0.5, 0.5));
    }

    #[test]
    fn table_two() {
        assert_eq!(decide(0.1, 0.2, 0.5), RegionKind::Moving);
        assert_eq!(decide(0.9, 0.1, 0.5), RegionKind::NoiseReference);
        assert_eq!(decide(0.1, 0.9, 0.5), RegionKind::NoiseRotated);
        assert_eq!(decide(0.7, 0.7, 0.5), RegionKind::NoiseRotated);
        assert_eq!(decide(0.5, 0.0, 0.5), RegionKind::NoiseReference);
    }

    #[test]
    fn auto_t2_splits_the_widest_gap() {
        let t = auto_t2(&[(0.95, 0.0), (0.05, 0.32), (0.0, 0.9), (0.35, 0.1)]);
        assert!((t - 0.425).abs() < 1e-6, "{t}");
        assert_eq!(auto_t2(&[]), 0.4);
    }
}
