//! Correspondences between two frames by normalised cross-correlation of
//! textured patches on a grid.
//!
//! The current model predicts where each patch of frame A lies in frame B
//! and how it is deformed there (the local affine map of the transfer), so
//! the search only has to find the small remaining offset. NCC ignores the
//! brightness and contrast changes of shading and exposure. Drops stay at
//! their pixel and walkers move on their own: neither follows the pan, so
//! their patches either fail to match or become outliers of the fit.

use super::gray::Gray;
use super::lens::{Lens, from_level};

/// How patches are matched.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PatchSearch {
    /// The patch is (2·half + 1)² pixels.
    pub half: i32,
    /// The offset from the prediction is searched within ± this, pixels.
    pub radius: i32,
    /// Grid step between patch centres, pixels.
    pub step: u32,
    /// Least NCC that counts as a match.
    pub min_ncc: f32,
    /// Least standard deviation of the patch, grey levels: flatter patches
    /// (sky, walls) carry no position.
    pub min_std: f32,
}

/// One matched patch: the same scene point in two frames, full-size pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correspondence {
    pub in_a: (f64, f64),
    pub in_b: (f64, f64),
    /// The pyramid scale it was measured at (its error grows with it).
    pub scale: f64,
    pub ncc: f32,
}

/// A patch's pixels, normalised to zero mean and unit norm.
fn normalised(values: &mut [f32]) -> Option<f32> {
    let n = values.len() as f32;
    let mean = values.iter().sum::<f32>() / n;
    let mut ss = 0.0f32;
    for v in values.iter_mut() {
        *v -= mean;
        ss += *v * *v;
    }
    let std = (ss / n).sqrt();
    if ss <= 0.0 {
        return None;
    }
    let inv = 1.0 / ss.sqrt();
    values.iter_mut().for_each(|v| *v *= inv);
    Some(std)
}

/// Finds patch `centre` of `a` in `b` near `predicted`, with `jacobian`
/// (row-major 2×2) mapping offsets in A to offsets in B. Returns the
/// sub-pixel position in B and the NCC there.
///
/// B is resampled once through the affine map over the patch plus the
/// search margin; the search then runs over whole offsets d in A's
/// coordinates (B at predicted + J·((i, j) + d)), and the sub-pixel peak d
/// maps back as predicted + J·d.
pub fn match_patch(
    a: &Gray,
    b: &Gray,
    centre: (u32, u32),
    predicted: (f64, f64),
    jacobian: [f64; 4],
    search: &PatchSearch,
) -> Option<((f64, f64), f32)> {
    let (h, r) = (search.half, search.radius);
    let side = (2 * h + 1) as usize;
    let (cx, cy) = (centre.0 as i32, centre.1 as i32);
    if cx < h || cy < h || cx + h >= a.width as i32 || cy + h >= a.height as i32 {
        return None;
    }
    let mut template = Vec::with_capacity(side * side);
    for j in -h..=h {
        for i in -h..=h {
            template.push(a.at((cx + i) as u32, (cy + j) as u32));
        }
    }
    if normalised(&mut template)? < search.min_std {
        return None;
    }
    // B through the affine map, over offsets −(h + r) ..= h + r.
    let ext = h + r;
    let wide = (2 * ext + 1) as usize;
    let mut window = Vec::with_capacity(wide * wide);
    for j in -ext..=ext {
        for i in -ext..=ext {
            let (di, dj) = (i as f64, j as f64);
            let x = predicted.0 + jacobian[0] * di + jacobian[1] * dj;
            let y = predicted.1 + jacobian[2] * di + jacobian[3] * dj;
            window.push(b.sample(x, y)?);
        }
    }
    let n = (side * side) as f32;
    let shifts = (2 * r + 1) as usize;
    let mut scores = vec![f32::NAN; shifts * shifts];
    let mut best: Option<(usize, f32)> = None;
    for (k, score) in scores.iter_mut().enumerate() {
        let (ox, oy) = (k % shifts, k / shifts);
        let (mut dot, mut sum, mut sq) = (0.0f32, 0.0f32, 0.0f32);
        for row in 0..side {
            let w = &window[(oy + row) * wide + ox..][..side];
            let t = &template[row * side..][..side];
            for (tv, wv) in t.iter().zip(w) {
                dot += tv * wv;
                sum += wv;
                sq += wv * wv;
            }
        }
        // The template has zero mean and unit norm: NCC = Σt·w / ‖w − w̄‖.
        let var = sq - sum * sum / n;
        if var <= 0.0 {
            continue;
        }
        let ncc = dot / var.sqrt();
        *score = ncc;
        if best.is_none_or(|(_, s)| ncc > s) {
            best = Some((k, ncc));
        }
    }
    let (k, peak) = best?;
    let (kx, ky) = ((k % shifts) as i32, (k / shifts) as i32);
    // A peak on the border of the search may be the slope of one outside it.
    if peak < search.min_ncc || kx == 0 || ky == 0 || kx == 2 * r || ky == 2 * r {
        return None;
    }
    let at = |x: i32, y: i32| scores[y as usize * shifts + x as usize];
    let vertex = |minus: f32, plus: f32| -> Option<f64> {
        let curvature = minus + plus - 2.0 * peak;
        if curvature.is_nan() || curvature >= 0.0 {
            return None;
        }
        Some((0.5 * (minus - plus) / curvature).clamp(-0.5, 0.5) as f64)
    };
    let dx = (kx - r) as f64 + vertex(at(kx - 1, ky), at(kx + 1, ky))?;
    let dy = (ky - r) as f64 + vertex(at(kx, ky - 1), at(kx, ky + 1))?;
    Some((
        (
            predicted.0 + jacobian[0] * dx + jacobian[1] * dy,
            predicted.1 + jacobian[2] * dx + jacobian[3] * dy,
        ),
        peak,
    ))
}

/// Every grid patch of `a` (taken at pan `pan_a`, radians) found in `b`
/// (pan `pan_b`) under `lens` (full-size), on frames downscaled by `scale`.
pub fn match_pair(
    a: &Gray,
    b: &Gray,
    scale: f64,
    lens: &Lens,
    (pan_a, pan_b): (f64, f64),
    search: &PatchSearch,
) -> Vec<Correspondence> {
    let level = lens.scaled(scale);
    let margin = search.half as u32 + 1;
    let mut out = Vec::new();
    let step = search.step.max(1);
    let mut y = margin;
    while y + margin < a.height {
        let mut x = margin;
        while x + margin < a.width {
            if let Some(c) = one(a, b, &level, (pan_a, pan_b), (x, y), search) {
                out.push(Correspondence {
                    in_a: (from_level(x as f64, scale), from_level(y as f64, scale)),
                    in_b: (from_level(c.0.0, scale), from_level(c.0.1, scale)),
                    scale,
                    ncc: c.1,
                });
            }
            x += step;
        }
        y += step;
    }
    out
}

fn one(
    a: &Gray,
    b: &Gray,
    level: &Lens,
    (pan_a, pan_b): (f64, f64),
    (x, y): (u32, u32),
    search: &PatchSearch,
) -> Option<((f64, f64), f32)> {
    let t = |px: f64, py: f64| level.transfer(pan_a, pan_b, px, py);
    let (fx, fy) = (x as f64, y as f64);
    let predicted = t(fx, fy)?;
    let (xp, xm) = (t(fx + 1.0, fy)?, t(fx - 1.0, fy)?);
    let (yp, ym) = (t(fx, fy + 1.0)?, t(fx, fy - 1.0)?);
    let jacobian = [
        0.5 * (xp.0 - xm.0),
        0.5 * (yp.0 - ym.0),
        0.5 * (xp.1 - xm.1),
        0.5 * (yp.1 - ym.1),
    ];
    match_patch(a, b, (x, y), predicted, jacobian, search)
}

/// The horizontal and vertical shift of `b` against `a` that best aligns
/// them as a whole (NCC over the overlap, every other pixel), searched over
/// ±`max_dx` × ±`max_dy` pixels, with a sub-pixel horizontal part; `None`
/// when no shift correlates by at least `min_ncc`.
pub fn global_shift(
    a: &Gray,
    b: &Gray,
    max_dx: i32,
    max_dy: i32,
    min_ncc: f32,
) -> Option<(f64, f64)> {
    let (w, h) = (a.width as i32, a.height as i32);
    let min_overlap = (w / 3).max(8);
    let score = |dx: i32, dy: i32| -> Option<f32> {
        let (x0, x1) = (0.max(-dx), w.min(w - dx));
        let (y0, y1) = (0.max(-dy), h.min(h - dy));
        if x1 - x0 < min_overlap || y1 - y0 < 8 {
            return None;
        }
        let (mut sa, mut sb, mut saa, mut sbb, mut sab, mut n) =
            (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0f64);
        for y in (y0..y1).step_by(2) {
            for x in (x0..x1).step_by(2) {
                let va = a.at(x as u32, y as u32) as f64;
                let vb = b.at((x + dx) as u32, (y + dy) as u32) as f64;
                sa += va;
                sb += vb;
                saa += va * va;
                sbb += vb * vb;
                sab += va * vb;
                n += 1.0;
            }
        }
        let cov = sab - sa * sb / n;
        let var = (saa - sa * sa / n) * (sbb - sb * sb / n);
        (var > 0.0).then(|| (cov / var.sqrt()) as f32)
    };
    let mut best: Option<(i32, i32, f32)> = None;
    for dy in -max_dy..=max_dy {
        for dx in -max_dx..=max_dx {
            if let Some(s) = score(dx, dy)
                && best.is_none_or(|(_, _, b)| s > b)
            {
                best = Some((dx, dy, s));
            }
        }
    }
    let (dx, dy, peak) = best?;
    if peak < min_ncc {
        return None;
    }
    let sub = match (score(dx - 1, dy), score(dx + 1, dy)) {
        (Some(m), Some(p)) if m + p - 2.0 * peak < 0.0 => {
            (0.5 * (m - p) / (m + p - 2.0 * peak)).clamp(-0.5, 0.5) as f64
        }
        _ => 0.0,
    };
    Some((dx as f64 + sub, dy as f64))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth random-looking texture: sums of sines.
    fn texture(w: u32, h: u32, shift: (f64, f64), gain: f32) -> Gray {
        let f = |x: f64, y: f64| {
            let (x, y) = (x - shift.0, y - shift.1);
            100.0
                + 40.0 * (0.31 * x + 0.2 * y).sin()
                + 30.0 * (0.17 * x - 0.43 * y).cos()
                + 20.0 * (0.53 * x * 0.7 + 0.11 * y).sin()
        };
        Gray {
            width: w,
            height: h,
            data: (0..w * h)
                .map(|i| gain * f((i % w) as f64, (i / w) as f64) as f32)
                .collect(),
        }
    }

    fn search() -> PatchSearch {
        PatchSearch {
            half: 7,
            radius: 4,
            step: 16,
            min_ncc: 0.8,
            min_std: 3.0,
        }
    }

    #[test]
    fn a_shifted_patch_is_found_to_a_tenth_of_a_pixel_whatever_the_gain() {
        let a = texture(96, 96, (0.0, 0.0), 1.0);
        for shift in [(1.3, -0.6), (-2.7, 2.2), (0.0, 0.45)] {
            let b = texture(96, 96, shift, 0.6);
            let (p, ncc) = match_patch(
                &a,
                &b,
                (48, 48),
                (48.0, 48.0),
                [1.0, 0.0, 0.0, 1.0],
                &search(),
            )
            .unwrap();
            assert!(ncc > 0.95, "{ncc}");
            assert!((p.0 - 48.0 - shift.0).abs() < 0.1, "{shift:?}: {p:?}");
            assert!((p.1 - 48.0 - shift.1).abs() < 0.1, "{shift:?}: {p:?}");
        }
    }

    #[test]
    fn a_flat_patch_or_one_beyond_the_search_is_not_matched() {
        let flat = Gray {
            width: 64,
            height: 64,
            data: vec![80.0; 64 * 64],
        };
        let a = texture(64, 64, (0.0, 0.0), 1.0);
        let id = [1.0, 0.0, 0.0, 1.0];
        assert!(match_patch(&flat, &a, (32, 32), (32.0, 32.0), id, &search()).is_none());
        let far = texture(64, 64, (9.0, 0.0), 1.0);
        assert!(match_patch(&a, &far, (32, 32), (32.0, 32.0), id, &search()).is_none());
    }

    #[test]
    fn the_global_shift_is_found() {
        let a = texture(160, 120, (0.0, 0.0), 1.0);
        let b = texture(160, 120, (23.4, -1.0), 1.3);
        let (dx, dy) = global_shift(&a, &b, 80, 3, 0.5).unwrap();
        assert!((dx - 23.4).abs() < 0.3, "{dx}");
        assert_eq!(dy, -1.0);
    }
}
