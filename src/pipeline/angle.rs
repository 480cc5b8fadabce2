//! Stage 5: rotation-angle estimation, θ_opt = argmin S(θ) (eq. 8–10).
//!
//! S(θ) is the mean RGB distance between the reference and the rotated image
//! registered at θ (positional, then chromatic registration), over their
//! common field of view. The search is coarse to fine over an image pyramid:
//! an exhaustive grid at the coarsest level over the whole search range, then
//! parabolic refinement level by level. One evaluation redoes both
//! registrations, as the paper asks, and allocates nothing.

use super::geometry::PanMap;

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

    /// Fills this level as the 2×2 box-filtered half of `finer`. Pixel centres
    /// line up so that the principal point stays the centre of the image and
    /// the image distance halves.
    pub fn downsample_from(&mut self, finer: &Level) {
        let (w, h) = (finer.width / 2, finer.height / 2);
        self.resize(w, h, finer.focal_px / 2.0);
        let fw = finer.width as usize;
        for (src, dst, valid_src, valid_dst) in [
            (&finer.reference, &mut self.reference, &finer.ref_valid, &mut self.ref_valid),
            (&finer.rotated, &mut self.rotated, &finer.rot_valid, &mut self.rot_valid),
        ] {
            for y in 0..h as usize {
                let (r0, r1) = (2 * y * fw, (2 * y + 1) * fw);
                for x in 0..w as usize {
                    let taps = [r0 + 2 * x, r0 + 2 * x + 1, r1 + 2 * x, r1 + 2 * x + 1];
                    let o = y * w as usize + x;
                    for c in 0..3 {
                        let s: f32 = taps.iter().map(|&t| src[3 * t + c]).sum();
                        dst[3 * o + c] = 0.25 * s;
                    }
                    valid_dst[o] = if taps.iter().all(|&t| valid_src[t] != 0) { 255 } else { 0 };
                }
            }
        }
    }
}

/// Preallocated storage for S(θ) evaluations.
#[derive(Debug, Clone, Default)]
pub struct ScoreScratch {
    pairs: Vec<[f32; 6]>,
}

impl ScoreScratch {
    /// Makes room for evaluating `level` at `stride` without allocating.
    pub fn reserve_for(&mut self, level: &Level, stride: u32) {
        let n = (level.width.div_ceil(stride) * level.height.div_ceil(stride)) as usize;
        if self.pairs.capacity() < n {
            self.pairs.reserve(n - self.pairs.len());
        }
    }
}

/// S(θ) (eq. 9) on `level`, sampling every `stride`-th pixel in each
/// direction: positional registration at `theta_rad`, chromatic registration
/// (eq. 7) over the common view, then the mean RGB distance (eq. 8).
/// `None` when the views do not overlap.
pub fn score(level: &Level, theta_rad: f64, stride: u32, scratch: &mut ScoreScratch) -> Option<f64> {
    let (w, h) = (level.width, level.height);
    let cx = (w as f64 - 1.0) / 2.0;
    let cy = (h as f64 - 1.0) / 2.0;
    let hm = PanMap::new(theta_rad, level.focal_px, cx, cy).h;
    let stride_px = 3 * w as usize;
    let (xmax, ymax) = ((w - 1) as f32, (h - 1) as f32);
    let rot = &level.rotated;
    let refi = &level.reference;
    scratch.pairs.clear();
    let (mut sum_ref, mut sum_rot) = (0.0f64, 0.0f64);

    for y in (0..h).step_by(stride as usize) {
        let yf = y as f64;
        let (ax, bx) = (hm[0], hm[1] * yf + hm[2]);
        let (ay, by) = (hm[3], hm[4] * yf + hm[5]);
        let (aw, bw) = (hm[6], hm[7] * yf + hm[8]);
        let mut row_ref = 0.0f32;
        let mut row_rot = 0.0f32;
        for x in (0..w).step_by(stride as usize) {
            let i = (y * w + x) as usize;
            if level.ref_valid[i] == 0 {
                continue;
            }
            let xf = x as f64;
            let inv = 1.0 / (aw * xf + bw);
            let sx = ((ax * xf + bx) * inv) as f32;
            let sy = ((ay * xf + by) * inv) as f32;
            if !(sx >= 0.0 && sy >= 0.0 && sx < xmax && sy < ymax) {
                continue;
            }
            let (x0, y0) = (sx as usize, sy as usize);
            let j = y0 * w as usize + x0;
            if level.rot_valid[j] == 0 {
                continue;
            }
            let (fx, fy) = (sx - x0 as f32, sy - y0 as f32);
            let k = 3 * j;
            let mut t = [0.0f32; 3];
            for (c, tc) in t.iter_mut().enumerate() {
                let top = rot[k + c] + fx * (rot[k + 3 + c] - rot[k + c]);
                let bot = rot[k + stride_px + c] + fx * (rot[k + stride_px + 3 + c] - rot[k + stride_px + c]);
                *tc = top + fy * (bot - top);
            }
            let r = [refi[3 * i], refi[3 * i + 1], refi[3 * i + 2]];
            row_ref += r[0] + r[1] + r[2];
            row_rot += t[0] + t[1] + t[2];
            // Within capacity (reserve_for): no allocation here.
            scratch.pairs.push([r[0], r[1], r[2], t[0], t[1], t[2]]);
        }
        sum_ref += row_ref as f64;
        sum_rot += row_rot as f64;
    }
    let n = scratch.pairs.len();
    if n < 16 || sum_rot <= 0.0 {
        return None;
    }
    let gain = (sum_ref / sum_rot) as f32;
    let mut total = 0.0f64;
    for chunk in scratch.pairs.chunks(1024) {
        let mut part = 0.0f32;
        for p in chunk {
            let d0 = p[0] - gain * p[3];
            let d1 = p[1] - gain * p[4];
            let d2 = p[2] - gain * p[5];
            part += (d0 * d0 + d1 * d1 + d2 * d2).sqrt();
        }
        total += part as f64;
    }
    Some(total / n as f64)
}

/// The result of an angle search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AngleEstimate {
    pub theta_rad: f64,
    /// S(θ_opt) at the finest level.
    pub score: f64,
    /// How many times S(θ) was evaluated.
    pub evaluations: u32,
}

/// Sampling stride used at the finest level; coarser levels use every pixel.
pub const FINEST_STRIDE: u32 = 2;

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
    let stride_of = |l: usize| if l == 0 { FINEST_STRIDE } else { 1 };
    let top = levels.len() - 1;
    let mut eval = |l: usize, th: f64, scratch: &mut ScoreScratch| {
        evaluations += 1;
        score(&levels[l], th, stride_of(l), scratch).unwrap_or(f64::INFINITY)
    };

    // Exhaustive grid at half-pixel steps at the coarsest level: the only
    // stage that sees the whole range, so repetitive texture cannot trap it
    // in a neighbouring minimum of a local search.
    let step = 0.5 / coarsest.focal_px;
    let n = (range_rad / step).ceil() as i64;
    let (mut best_th, mut best_s) = (commanded_rad, f64::INFINITY);
    for k in -n..=n {
        let th = commanded_rad + k as f64 * step;
        let s = eval(top, th, scratch);
        if s < best_s {
            best_s = s;
            best_th = th;
        }
    }
    if !best_s.is_finite() {
        return None;
    }
    let left = eval(top, best_th - step, scratch);
    let right = eval(top, best_th + step, scratch);
    let mut theta = best_th + parabola_offset(left, best_s, right, step);

    // Refine on every level, finest last, with steps of a fraction of a pixel.
    for l in (0..levels.len()).rev() {
        let fractions: &[f64] = if l == 0 { &[0.35, 0.12] } else { &[0.5] };
        for &frac in fractions {
            let step = frac / levels[l].focal_px;
            let mut centre = eval(l, theta, scratch);
            // Walk downhill until the centre is the lowest of three.
            for _ in 0..6 {
                let left = eval(l, theta - step, scratch);
                let right = eval(l, theta + step, scratch);
                if left < centre && left <= right {
                    theta -= step;
                    centre = left;
                } else if right < centre {
                    theta += step;
                    centre = right;
                } else {
                    theta += parabola_offset(left, centre, right, step);
                    break;
                }
            }
        }
    }
    let score = eval(0, theta, scratch);
    Some(AngleEstimate { theta_rad: theta, score, evaluations })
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
}
