//! Stage 6: noise-region extraction (eq. 11), with automatic thresholds and
//! hysteresis.
//!
//! H = 1 where D > T1, then a morphological opening removes speckle. Beyond
//! the paper: T1 is chosen from the pair's own difference statistics when not
//! given, and the opened seeds grow into connected pixels above a lower
//! threshold, so that a drop's faint rim is taken with its core; enclosed holes
//! (a drop whose centre happens to match the scene) are filled.

use super::label::{Blob, label_cleared};
use super::morphology;
use multiversion::multiversion;

/// D(u, v) (eq. 8) between the reference and the registered (positionally
/// and chromatically) transformed image, 0 outside the common view.
/// `unreliable` comes in holding the rotated frame's clipped pixels carried
/// into reference coordinates, and leaves marking the differences that
/// clipping would explain. Clipping only ever lowers a value, so that is
/// where the clipped frame is the darker (`ref_clipped` marks the
/// reference's clipped pixels).
#[multiversion(targets("x86_64+avx2+fma"))]
pub fn difference(
    reference: &[f32],
    transformed: &[f32],
    common: &[u8],
    ref_clipped: &[u8],
    unreliable: &mut [u8],
    d: &mut [f32],
) {
    let pixels = d
        .iter_mut()
        .zip(reference.chunks_exact(3))
        .zip(transformed.chunks_exact(3))
        .zip(common.iter().zip(ref_clipped))
        .zip(unreliable.iter_mut());
    for ((((o, r), t), (&c, &rc)), u) in pixels {
        let (x, y, z) = (r[0] - t[0], r[1] - t[1], r[2] - t[2]);
        let dist = (x * x + y * y + z * z).sqrt();
        *o = if c != 0 { dist } else { 0.0 };
        let darker = x + y + z;
        *u = ((*u != 0 && darker > 0.0) || (rc != 0 && darker < 0.0)) as u8 & (c != 0) as u8;
    }
}

/// The RGB distance of eq. 8 between pixel `a` and pixel `b` scaled by
/// `gain` (chromatic registration).
#[inline]
pub fn rgb_distance(a: &[f32], b: &[f32], gain: f32) -> f32 {
    let (x, y, z) = (a[0] - gain * b[0], a[1] - gain * b[1], a[2] - gain * b[2]);
    (x * x + y * y + z * z).sqrt()
}

/// Robust statistics of D over the common view: median and scaled MAD, from
/// every `row_step`-th row of an image `w` wide.
#[multiversion(targets("x86_64+avx2+fma"))]
pub fn robust_stats(d: &[f32], common: &[u8], w: usize, row_step: usize) -> (f32, f32) {
    const BIN: f32 = 0.125;
    const BINS: usize = 2048;
    // Four histograms filled in turn, added up after: D clusters in a few
    // bins, and one histogram would chain each increment on the last.
    let mut hists = [[0u32; BINS]; 4];
    let bin = |v: f32| (v * (1.0 / BIN)).min((BINS - 1) as f32) as i32 as usize;
    for (d, common) in d.chunks(w).zip(common.chunks(w)).step_by(row_step.max(1)) {
        let mut quads = d.chunks_exact(4).zip(common.chunks_exact(4));
        for (v, c) in &mut quads {
            for k in 0..4 {
                hists[k][bin(v[k])] += (c[k] != 0) as u32;
            }
        }
        let tail = d.len() / 4 * 4;
        for (&v, &c) in d[tail..].iter().zip(&common[tail..]) {
            hists[0][bin(v)] += (c != 0) as u32;
        }
    }
    let mut hist = [0u32; BINS];
    for (i, h) in hist.iter_mut().enumerate() {
        *h = hists[0][i] + hists[1][i] + hists[2][i] + hists[3][i];
    }
    let n: u32 = hist.iter().sum();
    if n == 0 {
        return (0.0, 0.0);
    }
    let quantile = |hist: &[u32], q: f64| -> f32 {
        let target = (q * n as f64).ceil().max(1.0) as u32;
        let mut acc = 0;
        for (i, &c) in hist.iter().enumerate() {
            acc += c;
            if acc >= target {
                return (i as f32 + 0.5) * BIN;
            }
        }
        BINS as f32 * BIN
    };
    let median = quantile(&hist, 0.5);
    // MAD from the same histogram: widen a window around the median's bin
    // until it holds half the samples.
    let m = ((median / BIN) as usize).min(BINS - 1);
    let half = n.div_ceil(2);
    let mut inside = hist[m];
    let mut r = 0usize;
    while inside < half && (r < m || m + r + 1 < BINS) {
        r += 1;
        if r <= m {
            inside += hist[m - r];
        }
        if m + r < BINS {
            inside += hist[m + r];
        }
    }
    (median, 1.4826 * r as f32 * BIN)
}

/// T1 and the hysteresis threshold chosen from the pair: far enough above the
/// background's spread that sensor noise and interpolation residue stay out.
/// The statistics come from every other row of the `w`-wide D: hundreds of
/// thousands of samples at camera resolutions, at half the cost.
pub fn auto_thresholds(d: &[f32], common: &[u8], w: usize) -> (f32, f32) {
    let (median, sigma) = robust_stats(d, common, w, 2);
    let t1 = (median + 9.0 * sigma).clamp(14.0, 80.0);
    let low = (median + 4.5 * sigma).clamp(8.0, t1);
    (t1, low)
}

/// The noise-region mask H and its labelled regions.
#[derive(Debug, Clone)]
pub struct Extraction {
    /// H: 1 in a region, 0 elsewhere.
    pub mask: Vec<u8>,
    /// Region label per pixel (0 = none; region k has label k + 1).
    pub labels: Vec<u32>,
    pub blobs: Vec<Blob>,
}

/// D with the masks that say where it means something, each `width·height`.
#[derive(Debug, Clone, Copy)]
pub struct Difference<'a> {
    pub d: &'a [f32],
    /// The common view: D is 0 outside it.
    pub common: &'a [u8],
    /// Pixels whose difference clipping would explain.
    pub unreliable: &'a [u8],
    pub width: usize,
    pub height: usize,
}

/// How far (pixels) hysteresis may grow a region beyond its seed: enough for
/// a drop's faint rim, too little to flood an area that differs for another
/// reason (clipped highlights, a shadow).
pub const GROW_PX: u32 = 16;

/// Extracts H: threshold at `t1` outside the `unreliable` pixels (clipped in
/// either frame), `opening` iterations of 3×3 opening, growth into connected
/// pixels with D > `t_low` at most [`GROW_PX`] steps from the seeds, a second opening
/// against threads the growth leaves along edges, labelling, hole filling.
/// `labels` is the buffer for the region labels: `w·h` zeros (as
/// [`super::label::clear`] leaves it) or, of any other length, resized.
pub fn extract(
    difference: &Difference<'_>,
    (t1, t_low): (f32, f32),
    opening: u32,
    mut labels: Vec<u32>,
) -> Extraction {
    let Difference {
        d,
        common,
        unreliable,
        width: w,
        height: h,
    } = *difference;
    let mut mask: Vec<u8> = d
        .iter()
        .zip(common)
        .zip(unreliable)
        .map(|((&v, &c), &u)| (c != 0 && u == 0 && v > t1) as u8)
        .collect();
    morphology::open(&mut mask, w, h, opening);
    grow(&mut mask, d, common, w, h, t_low, GROW_PX);
    morphology::open(&mut mask, w, h, opening);
    if labels.len() != w * h {
        labels.clear();
        labels.resize(w * h, 0);
    }
    let mut blobs = label_cleared(&mask, w, h, &mut labels);
    morphology::fill_holes(&mut mask, &mut labels, &mut blobs, w);
    Extraction {
        mask,
        labels,
        blobs,
    }
}

/// Hysteresis: adds every pixel above `t_low` inside the common view that
/// is connected (8-neighbours) to the current mask by a path of at most
/// `max_steps` such pixels. Grown breadth first, one ring per step, so the
/// work is proportional to what is added.
pub fn grow(
    mask: &mut [u8],
    d: &[f32],
    common: &[u8],
    w: usize,
    h: usize,
    t_low: f32,
    max_steps: u32,
) {
    // The seeds, skipping empty mask eight bytes at a time.
    let mut ring: Vec<usize> = Vec::new();
    for (c, chunk) in mask.chunks(8).enumerate() {
        if chunk.iter().any(|&m| m != 0) {
            ring.extend(
                (0..chunk.len())
                    .filter(|&k| chunk[k] != 0)
                    .map(|k| 8 * c + k),
            );
        }
    }
    let mut next = Vec::new();
    let take = |j: usize, mask: &mut [u8], next: &mut Vec<usize>| {
        if mask[j] == 0 && common[j] != 0 && d[j] > t_low {
            mask[j] = 1;
            next.push(j);
        }
    };
    for _ in 0..max_steps {
        if ring.is_empty() {
            break;
        }
        next.clear();
        for &i in &ring {
            let (x, y) = (i % w, i / w);
            if x > 0 && y > 0 && x + 1 < w && y + 1 < h {
                // Inside the frame: all eight neighbours exist.
                for j in morphology::neighbours8(i, w) {
                    take(j, mask, &mut next);
                }
                continue;
            }
            for ny in y.saturating_sub(1)..(y + 2).min(h) {
                for nx in x.saturating_sub(1)..(x + 2).min(w) {
                    take(ny * w + nx, mask, &mut next);
                }
            }
        }
        std::mem::swap(&mut ring, &mut next);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn difference_is_the_rgb_distance_with_its_clipping_test() {
        let r = [
            10.0, 20.0, 30.0, 0.0, 0.0, 0.0, 50.0, 50.0, 50.0, 50.0, 50.0, 50.0,
        ];
        let t = [
            13.0, 24.0, 30.0, 9.0, 9.0, 9.0, 60.0, 60.0, 60.0, 60.0, 60.0, 60.0,
        ];
        let mut d = [0.0; 4];
        // Pixel 2: the rotated frame clipped yet is the brighter, not a
        // difference clipping explains; pixel 3: the reference clipped and
        // is the darker, one it explains.
        let mut unreliable = [0, 0, 1, 0];
        difference(
            &r,
            &t,
            &[255, 0, 255, 255],
            &[0, 0, 0, 1],
            &mut unreliable,
            &mut d,
        );
        assert_eq!(d[..2], [5.0, 0.0]);
        assert_eq!(unreliable, [0, 0, 0, 1]);
        // Clipped and darker: explained by clipping.
        let mut u2 = [1];
        difference(&r[6..9], &[30.0; 3], &[255], &[0], &mut u2, &mut d[..1]);
        assert_eq!(u2, [1]);
    }

    #[test]
    fn robust_stats_of_a_known_distribution() {
        // Values 0..1000 uniformly spread in [0, 10): median 5, MAD 2.5.
        let d: Vec<f32> = (0..1000).map(|i| i as f32 / 100.0).collect();
        let c = vec![1u8; d.len()];
        let (m, s) = robust_stats(&d, &c, 1000, 1);
        // Every other row: a second row of zeros is left out.
        let d2 = [&d[..], &[0.0; 1000][..]].concat();
        let (m2, s2) = robust_stats(&d2, &[&c[..], &c[..]].concat(), 1000, 2);
        assert_eq!((m2, s2), (m, s));
        assert!((m - 5.0).abs() < 0.2, "median {m}");
        assert!((s - 1.4826 * 2.5).abs() < 0.3, "sigma {s}");
    }

    #[test]
    fn hysteresis_takes_the_faint_rim_with_the_core() {
        // A disc with a strong core (D = 50) and a faint rim (D = 12) in a
        // background of D = 2, and an isolated faint blob that must stay out.
        let (w, h) = (40usize, 40usize);
        let mut d = vec![2.0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let r = ((x as f32 - 15.0).powi(2) + (y as f32 - 15.0).powi(2)).sqrt();
                if r < 5.0 {
                    d[y * w + x] = 50.0;
                } else if r < 8.0 {
                    d[y * w + x] = 12.0;
                }
                let r2 = ((x as f32 - 32.0).powi(2) + (y as f32 - 32.0).powi(2)).sqrt();
                if r2 < 4.0 {
                    d[y * w + x] = 12.0;
                }
            }
        }
        let c = vec![1u8; w * h];
        let none = vec![0u8; w * h];
        let difference = Difference {
            d: &d,
            common: &c,
            unreliable: &none,
            width: w,
            height: h,
        };
        let m = extract(&difference, (30.0, 8.0), 1, Vec::new()).mask;
        let rim_in = (0..w * h)
            .filter(|&i| d[i] == 12.0 && m[i] != 0 && i % w < 25)
            .count();
        let rim_all = (0..w * h).filter(|&i| d[i] == 12.0 && i % w < 25).count();
        assert_eq!(rim_in, rim_all, "the whole rim is kept");
        assert_eq!(m[32 * w + 32], 0, "the faint blob without a core is not");
        assert_eq!(m[15 * w + 15], 1);
        assert_eq!(m[2 * w + 2], 0);
    }
}
