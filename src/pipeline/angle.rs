//! Stage 5: rotation-angle estimation, θ_opt = argmin S(θ) (eq. 8–10).
//!
//! S(θ) is the mean RGB distance between the reference and the rotated image
//! registered at θ (positional, then chromatic registration), over their
//! common field of view. The search is coarse to fine over an image pyramid:
//! an exhaustive grid at the coarsest level over the whole search range, then
//! parabolic refinement level by level. One evaluation redoes both
//! registrations, as the paper asks, and allocates nothing.

use super::geometry::PanMap;
use super::registration::{NO_TAP, bilinear4, map_row};
use super::simd::{F4, fill_rgb_row};
use multiversion::multiversion;
use std::ops::Range;

/// One pyramid level of a corrected pair.
#[derive(Debug, Clone, Default)]
pub struct Level {
    pub width: u32,
    pub height: u32,
    pub focal_px: f64,
    pub reference: Vec<f32>,
    pub rotated: Vec<f32>,
    pub ref_valid: Vec<u8>,
    pub rot_valid: Vec<u8>,
}

impl Level {
    /// Sizes the buffers for a `width`×`height` level (no-op when they fit).
    pub fn resize(&mut self, width: u32, height: u32, focal_px: f64) {
        let n = (width * height) as usize;
        self.width = width;
        self.height = height;
        self.focal_px = focal_px;
        self.reference.resize(3 * n, 0.0);
        self.rotated.resize(3 * n, 0.0);
        self.ref_valid.resize(n, 0);
        self.rot_valid.resize(n, 0);
    }

    /// Fills this level as the 2×2 box-filtered half of `finer`, pixels and
    /// validity. Pixel centres line up so that the principal point stays the
    /// centre of the image and the image distance halves.
    pub fn downsample_from(&mut self, finer: &Level) {
        self.resize(finer.width / 2, finer.height / 2, finer.focal_px / 2.0);
        let (w, h, fw) = (
            self.width as usize,
            self.height as usize,
            finer.width as usize,
        );
        halve_validity(&finer.ref_valid, &mut self.ref_valid, w, h, fw);
        halve_validity(&finer.rot_valid, &mut self.rot_valid, w, h, fw);
        self.downsample_pixels_from(finer);
    }

    /// [`Self::downsample_from`] for the pixels only, the validity being
    /// already there: it depends on the camera alone, so a pipeline halves
    /// it once, not every pair.
    pub fn downsample_pixels_from(&mut self, finer: &Level) {
        self.downsample_rows_from(finer, 0..finer.height / 2);
    }

    /// [`Self::downsample_pixels_from`] for this level's rows `rows` only
    /// (sized already), which read `finer`'s rows `2·rows.start` to
    /// `2·rows.end`.
    pub fn downsample_rows_from(&mut self, finer: &Level, rows: Range<u32>) {
        let (w, h) = (finer.width / 2, finer.height / 2);
        self.resize(w, h, finer.focal_px / 2.0);
        let fw = finer.width as usize;
        let rows = rows.start as usize..(rows.end.min(h)) as usize;
        for (src, dst) in [
            (&finer.reference, &mut self.reference),
            (&finer.rotated, &mut self.rotated),
        ] {
            halve(src, dst, w as usize, rows.clone(), fw);
        }
    }
}

/// 2×2 reduction of a validity mask `fw` pixels wide into `w`×`h`: a pixel
/// is valid where all four are.
fn halve_validity(src: &[u8], dst: &mut [u8], w: usize, h: usize, fw: usize) {
    for y in 0..h {
        let (v0, v1) = (
            &src[2 * y * fw..(2 * y + 1) * fw],
            &src[(2 * y + 1) * fw..(2 * y + 2) * fw],
        );
        for (x, v) in dst[y * w..(y + 1) * w].iter_mut().enumerate() {
            *v = v0[2 * x]
                .min(v0[2 * x + 1])
                .min(v1[2 * x])
                .min(v1[2 * x + 1]);
        }
    }
}

/// 2×2 box filter of an interleaved RGB f32 image `fw` pixels wide into
/// rows `rows` of one `w` pixels wide.
#[multiversion(targets("x86_64+avx2+fma"))]
fn halve(src: &[f32], dst: &mut [f32], w: usize, rows: Range<usize>, fw: usize) {
    let quarter = F4::splat(0.25);
    for y in rows {
        let r0 = &src[6 * y * fw..6 * y * fw + 3 * fw];
        let r1 = &src[(6 * y + 3) * fw..(6 * y + 3) * fw + 3 * fw];
        // Lane 3 carries the next pixel's red along: fill_rgb_row overwrites
        // it. Seven samples a pixel where the row has them, six at its end.
        let px = |row: &[f32], j: usize| match row.get(j..j + 7) {
            Some(s) => F4::load(&s[..4]) + F4::load(&s[3..]),
            None => pair_at_row_end(row, j),
        };
        fill_rgb_row(&mut dst[3 * y * w..3 * (y + 1) * w], |x| {
            ((px(r0, 6 * x) + px(r1, 6 * x)) * quarter).to_array()
        });
    }
}

/// The sum of the pixel pair at sample `j` of `row`, the row's last pair:
/// six samples, not seven. Out of line, so that the hot loop does not
/// prepare this path for every pixel.
#[cold]
#[inline(never)]
fn pair_at_row_end(row: &[f32], j: usize) -> F4 {
    F4::load_rgb(&row[j..]) + F4::load_rgb(&row[j + 3..])
}

/// Preallocated storage for S(θ) evaluations: the sampled pairs, reference
/// and registered rotated pixel as four lanes each (R, G, B, 0).
#[derive(Debug, Clone, Default)]
pub struct ScoreScratch {
    pairs: Vec<[[f32; 4]; 2]>,
    xs: Vec<f32>,
    ys: Vec<f32>,
    taps: Vec<u32>,
}

impl ScoreScratch {
    /// Makes room for evaluating `level` at `stride` without allocating.
    pub fn reserve_for(&mut self, level: &Level, stride: u32) {
        let n = (level.width.div_ceil(stride) * level.height.div_ceil(stride)) as usize;
        if self.pairs.len() < n {
            self.pairs.resize(n, [[0.0; 4]; 2]);
        }
        let nx = level.width.div_ceil(stride) as usize;
        if self.xs.len() < nx {
            self.xs.resize(nx, 0.0);
            self.ys.resize(nx, 0.0);
            self.taps.resize(nx, 0);
        }
    }
}

/// S(θ) (eq. 9) on `level`, sampling every `stride`-th pixel in each
/// direction: positional registration at `theta_rad`, chromatic registration
/// (eq. 7) over the common view, then the mean RGB distance (eq. 8).
/// Returns S and the chromatic gain (eq. 7) it used; `None` when the views do
/// not overlap.
#[multiversion(targets("x86_64+avx2+fma"))]
pub fn score(
    level: &Level,
    theta_rad: f64,
    stride: u32,
    scratch: &mut ScoreScratch,
) -> Option<(f64, f32)> {
    let (w, h) = (level.width as usize, level.height as usize);
    let cx = (w as f64 - 1.0) / 2.0;
    let cy = (h as f64 - 1.0) / 2.0;
    let map = PanMap::new(theta_rad, level.focal_px, cx, cy);
    let step = stride as usize;
    let row_px = 3 * w;
    let (xmax, ymax) = ((w - 1) as f32, (h - 1) as f32);
    let (rot, refi) = (&level.rotated[..], &level.reference[..]);
    scratch.reserve_for(level, stride);
    let ScoreScratch {
        pairs,
        xs,
        ys,
        taps,
    } = scratch;
    let mut n = 0usize;
    let (mut sum_ref, mut sum_rot) = (0.0f64, 0.0f64);

    // Pass 1: register positionally and gather the pairs over the common
    // view, with both brightness sums for eq. 7.
    let nx = w.div_ceil(step);
    for y in (0..h).step_by(step) {
        map_row(&map, y, 0, step, &mut xs[..nx], &mut ys[..nx]);
        let (mut row_ref, mut row_rot) = (F4::splat(0.0), F4::splat(0.0));
        let ref_row = &level.ref_valid[y * w..(y + 1) * w];
        let ref_px = &refi[3 * y * w..3 * (y + 1) * w];
        // The row's taps first, in a loop of plain arithmetic that the
        // compiler vectorises: the top-left source pixel, or NO_TAP outside
        // the rotated frame; `xs`, `ys` become the bilinear fractions.
        let taps = &mut taps[..nx];
        for ((sx, sy), tap) in xs[..nx].iter_mut().zip(&mut ys[..nx]).zip(taps.iter_mut()) {
            let inside = *sx >= 0.0 && *sy >= 0.0 && *sx < xmax && *sy < ymax;
            let (x0, y0) = (*sx as i32, *sy as i32);
            *tap = if inside {
                (y0 * w as i32 + x0) as u32
            } else {
                NO_TAP
            };
            *sx -= x0 as f32;
            *sy -= y0 as f32;
        }
        for (k, ((&fx, &fy), &tap)) in xs[..nx].iter().zip(&ys[..nx]).zip(taps.iter()).enumerate() {
            let x = k * step;
            let j = tap as usize;
            if tap == NO_TAP || ref_row[x] == 0 || level.rot_valid[j] == 0 {
                continue;
            }
            let t = bilinear4(rot, 3 * j, row_px, fx, fy).rgb();
            let r = F4::load_rgb(&ref_px[3 * x..]);
            row_ref = row_ref + r;
            row_rot = row_rot + t;
            pairs[n] = [r.to_array(), t.to_array()];
            n += 1;
        }
        let (a, b) = (row_ref.to_array(), row_rot.to_array());
        sum_ref += (a[0] + a[1] + a[2]) as f64;
        sum_rot += (b[0] + b[1] + b[2]) as f64;
    }
    if n < 16 || sum_rot <= 0.0 {
        return None;
    }

    // Pass 2: chromatic registration and the mean distance. Squared
    // distances eight at a time, so that the square roots go to a vector;
    // chunk totals added up in f64.
    let gain_factor = (sum_ref / sum_rot) as f32;
    let gain = F4::splat(gain_factor);
    let squared = |p: &[[f32; 4]; 2]| {
        let d = F4::load(&p[0]) - gain * F4::load(&p[1]);
        (d * d).sum3()
    };
    let mut total = 0.0f64;
    for chunk in pairs[..n].chunks(1024) {
        let mut part = [0.0f32; 8];
        let mut eights = chunk.chunks_exact(8);
        for e in &mut eights {
            let mut q = [0.0f32; 8];
            for (q, p) in q.iter_mut().zip(e) {
                *q = squared(p);
            }
            for (p, q) in part.iter_mut().zip(q) {
                *p += q.sqrt();
            }
        }
        let rest: f32 = eights.remainder().iter().map(|p| squared(p).sqrt()).sum();
        total += (part.iter().sum::<f32>() + rest) as f64;
    }
    Some((total / n as f64, gain_factor))
}

/// The result of an angle search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AngleEstimate {
    pub theta_rad: f64,
    /// S at the finest level's last centre, next to θ_opt.
    pub score: f64,
    /// The chromatic gain (eq. 7) of that evaluation: the reference's mean
    /// brightness over the transformed image's, on the common view.
    pub gain: f32,
    /// How many times S(θ) was evaluated.
    pub evaluations: u32,
}

/// About how many pixels one S(θ) evaluation samples on a refinement level:
/// enough that S is smooth at a hundredth of a pixel, few enough to be cheap.
pub const REFINE_SAMPLES: u32 = 10_000;

/// The sampling stride of `level` (index `l`, 0 finest, `top` coarsest):
/// every pixel on the coarsest level, where the grid search needs every bit
/// of texture; about [`REFINE_SAMPLES`] pixels on the others.
pub fn stride_for(level: &Level, l: usize, top: usize) -> u32 {
    if l == top {
        return 1;
    }
    let pixels = (level.width * level.height) as f64;
    ((pixels / REFINE_SAMPLES as f64).sqrt().round() as u32).max(1)
}

/// Searches θ_opt in `[commanded − range, commanded + range]` (radians).
/// `levels[0]` is the finest, the last the coarsest.
pub fn estimate(
    levels: &[Level],
    commanded_rad: f64,
    range_rad: f64,
    scratch: &mut ScoreScratch,
) -> Option<AngleEstimate> {
    let coarsest = levels.last()?;
    let mut evaluations = 0u32;
    let top = levels.len() - 1;
    let stride_of = |l: usize| stride_for(&levels[l], l, top);
    let mut eval = |l: usize, th: f64, scratch: &mut ScoreScratch| {
        evaluations += 1;
        score(&levels[l], th, stride_of(l), scratch).unwrap_or((f64::INFINITY, 1.0))
    };

    // Exhaustive grid at one-pixel steps at the coarsest level (where a
    // pixel is several at full size and the box-filtered S(θ) is smooth):
    // the only stage that sees the whole range, so repetitive texture cannot
    // trap it in a neighbouring minimum of a local search.
    const GRID_MAX: usize = 41;
    let mut step = 1.0 / coarsest.focal_px;
    let half = ((range_rad / step).ceil() as usize).max(1);
    let half = if 2 * half + 1 > GRID_MAX {
        step = range_rad / ((GRID_MAX - 1) / 2) as f64;
        (GRID_MAX - 1) / 2
    } else {
        half
    };
    let mut grid = [f64::INFINITY; GRID_MAX];
    let mut gains = [1.0f32; GRID_MAX];
    let mut best = 0;
    for k in 0..=2 * half {
        (grid[k], gains[k]) = eval(
            top,
            commanded_rad + (k as f64 - half as f64) * step,
            scratch,
        );
        if grid[k] < grid[best] {
            best = k;
        }
    }
    if !grid[best].is_finite() {
        return None;
    }
    let at = |k: usize| grid.get(k).copied().unwrap_or(f64::INFINITY);
    let left = if best == 0 {
        f64::INFINITY
    } else {
        at(best - 1)
    };
    // The grid rounds the window up to whole steps and the walks below may
    // wander further: θ is kept inside the window the caller asked for, so
    // a minimum beyond it (the truth lies outside) is reported at its edge.
    let window = commanded_rad - range_rad..=commanded_rad + range_rad;
    let inside = |th: f64| th.clamp(*window.start(), *window.end());
    let mut theta = inside(
        commanded_rad
            + (best as f64 - half as f64) * step
            + parabola_offset(left, grid[best], at(best + 1), step),
    );

    // Refine on the finer levels, finest last, in steps of a fraction of
    // their pixel (the grid's parabola already placed θ within the coarsest
    // level's pixel).
    let (mut score, mut gain) = (grid[best], gains[best]);
    for l in (0..top).rev() {
        let step = if l == 0 { 0.25 } else { 0.5 } / levels[l].focal_px;
        let mut centre = eval(l, theta, scratch);
        // Walk downhill until the centre is the lowest of three.
        for _ in 0..6 {
            let left = eval(l, theta - step, scratch);
            let right = eval(l, theta + step, scratch);
            if left.0 < centre.0 && left.0 <= right.0 && window.contains(&(theta - step)) {
                theta -= step;
                centre = left;
            } else if right.0 < centre.0 && window.contains(&(theta + step)) {
                theta += step;
                centre = right;
            } else {
                theta = inside(theta + parabola_offset(left.0, centre.0, right.0, step));
                break;
            }
        }
        (score, gain) = centre;
    }
    Some(AngleEstimate {
        theta_rad: theta,
        score,
        gain,
        evaluations,
    })
}

/// Offset of the vertex of the parabola through (−h, a), (0, b), (h, c),
/// clamped to ±h; 0 when the three do not make a bowl.
fn parabola_offset(a: f64, b: f64, c: f64, h: f64) -> f64 {
    let den = a - 2.0 * b + c;
    if !(a.is_finite() && c.is_finite()) || den <= 0.0 {
        return 0.0;
    }
    (0.5 * h * (a - c) / den).clamp(-h, h)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parabola_vertex() {
        // y = (x − 0.3)² sampled at −1, 0, 1.
        let f = |x: f64| (x - 0.3) * (x - 0.3);
        assert!((parabola_offset(f(-1.0), f(0.0), f(1.0), 1.0) - 0.3).abs() < 1e-12);
        assert_eq!(parabola_offset(1.0, 0.5, f64::INFINITY, 1.0), 0.0);
    }

    #[test]
    fn downsampling_keeps_the_principal_point() {
        // A level whose value is the centred u coordinate; after halving it
        // must hold 2·u' for the coarse centred coordinate u'.
        let mut fine = Level::default();
        fine.resize(16, 8, 100.0);
        for y in 0..8 {
            for x in 0..16 {
                let i = (y * 16 + x) as usize;
                let u = x as f32 - 7.5;
                fine.reference[3 * i..3 * i + 3].fill(u);
                fine.ref_valid[i] = 255;
                fine.rot_valid[i] = 255;
            }
        }
        let mut coarse = Level::default();
        coarse.downsample_from(&fine);
        assert_eq!((coarse.width, coarse.height, coarse.focal_px), (8, 4, 50.0));
        for x in 0..8 {
            let u = x as f32 - 3.5;
            assert!((coarse.reference[3 * x] - 2.0 * u).abs() < 1e-6);
        }
    }

    #[test]
    fn halving_in_bands_of_rows_equals_halving_the_whole() {
        let mut fine = Level::default();
        fine.resize(14, 11, 20.0);
        for (i, v) in fine.reference.iter_mut().enumerate() {
            *v = (i * 37 % 101) as f32;
        }
        for (i, v) in fine.rotated.iter_mut().enumerate() {
            *v = (i * 53 % 89) as f32;
        }
        fine.ref_valid.fill(255);
        fine.rot_valid.fill(255);
        let mut whole = Level::default();
        whole.downsample_from(&fine);
        let mut banded = whole.clone();
        banded.reference.fill(-1.0);
        banded.rotated.fill(-1.0);
        for rows in [3..5, 0..3, 5..9] {
            banded.downsample_rows_from(&fine, rows);
        }
        assert_eq!(banded.reference, whole.reference);
        assert_eq!(banded.rotated, whole.rotated);
        assert_eq!(whole.height, 5);
    }
}
