//! Image operations of the stream models, free functions over flat buffers
//! (interleaved RGB, one mask byte per pixel).
//!
//! The inner loops run row by row over pre-sliced rows; where a result is
//! floating point, each one is computed with the same operations in the
//! same order as its definition (the tests hold them to it bit for bit),
//! so that a faster loop never changes what the restorer decides.

use crate::pipeline::geometry::PanMap;
use crate::pipeline::simd::{F4, truncate};
use multiversion::multiversion;

/// A [`PanMap`] evaluated over a pixel grid: the products of the column
/// and of the row with the homography computed once each, every point then
/// summed and divided exactly as [`PanMap::apply`] does (same bits).
#[derive(Debug, Clone)]
pub struct MapRows {
    h: [f64; 9],
    /// Per column x: `h[0]·x`, `h[3]·x`, `h[6]·x`.
    cols: Vec<[f64; 3]>,
    /// For a pan (`h[1]` and `h[7]` zero): what is the same in every row.
    /// `h[1]·y` and `h[7]·y` are then zeros of one sign for every row
    /// y ≥ 0, so row 0's sums are every row's, bit for bit.
    pan_cols: Option<PanCols>,
}

/// The per-column terms of a pan's map, one flat slice each, so that a
/// row's divisions vectorise ([`MapRows::points`]).
#[derive(Debug, Clone)]
struct PanCols {
    /// The denominator; 1 where it is too small (the column maps nowhere).
    den: Vec<f64>,
    /// The source x; [`NOWHERE`] where the column maps nowhere.
    sx: Vec<f64>,
    /// `h[3]·x`, the column's part of the source y's numerator.
    c1: Vec<f64>,
    /// Whether the column maps somewhere (its denominator above 1e-9).
    live: Vec<bool>,
    /// The source frame's width the x taps below are for.
    src_w: usize,
    /// The column's part of its [`Taps`], the same in every row: its
    /// source x lies inside the frame (and it maps somewhere), the left
    /// tap's first sample `3·x0`, the right tap's offset, the fraction.
    x_inside: Vec<bool>,
    x_base: Vec<i32>,
    x_dx: Vec<i32>,
    x_fx: Vec<f32>,
}

/// One row's products `h[1]·y`, `h[4]·y`, `h[7]·y` (see [`MapRows::row`]).
#[derive(Debug, Clone, Copy)]
pub struct MapRow([f64; 3]);

/// Columns whose source points [`MapRows::points`] computes at once.
pub const CHUNK: usize = 8;

/// The source coordinates [`MapRows::points`] gives a point that maps
/// nowhere: outside every frame, for [`inside`] and [`nearest_index`]
/// alike (as a point left of the frame is).
pub const NOWHERE: f64 = -1.0;

impl MapRows {
    /// The map over columns `0..w` of a source frame as wide.
    pub fn new(map: &PanMap, w: usize) -> MapRows {
        MapRows::over_columns(map, 0..w, w)
    }

    /// The map over the columns `xs` (the k-th of them is column index k
    /// of [`Self::at`] and [`Self::points`]) of a source frame `src_w`
    /// wide: a registration's samples.
    pub fn over_columns(map: &PanMap, xs: impl Iterator<Item = usize>, src_w: usize) -> MapRows {
        let h = map.h;
        let cols: Vec<[f64; 3]> = xs
            .map(|x| {
                let x = x as f64;
                [h[0] * x, h[3] * x, h[6] * x]
            })
            .collect();
        let pan_cols = (h[1] == 0.0 && h[7] == 0.0).then(|| {
            let (r0, r2) = (h[1] * 0.0, h[7] * 0.0);
            let n = cols.len();
            let mut pan = PanCols {
                den: Vec::with_capacity(n),
                sx: Vec::with_capacity(n),
                c1: Vec::with_capacity(n),
                live: Vec::with_capacity(n),
                src_w,
                x_inside: Vec::with_capacity(n),
                x_base: Vec::with_capacity(n),
                x_dx: Vec::with_capacity(n),
                x_fx: Vec::with_capacity(n),
            };
            let xmax = src_w as f64 - 1.0;
            for c in &cols {
                let den = c[2] + r2 + h[8];
                let live = den > 1e-9;
                let sx = if live {
                    (c[0] + r0 + h[2]) / den
                } else {
                    NOWHERE
                };
                pan.live.push(live);
                pan.den.push(if live { den } else { 1.0 });
                pan.sx.push(sx);
                pan.c1.push(c[1]);
                // As `Taps::of` derives them from the point's x.
                let inside = sx >= 0.0 && sx <= xmax;
                let x = if inside { sx as f32 } else { 0.0 };
                let x0 = truncate(x);
                pan.x_inside.push(inside);
                pan.x_base.push(3 * x0);
                pan.x_dx.push(if (x0 as usize) + 1 < src_w { 3 } else { 0 });
                pan.x_fx.push(x - x0 as f32);
            }
            pan
        });
        MapRows { h, cols, pan_cols }
    }

    /// Whether the map is a pan's (no tilt: `h[1]` and `h[7]` zero).
    pub fn is_pan(&self) -> bool {
        self.pan_cols.is_some()
    }

    /// How many columns the map covers.
    pub fn width(&self) -> usize {
        self.cols.len()
    }

    /// Row `y`'s products.
    #[inline]
    pub fn row(&self, y: usize) -> MapRow {
        let (h, y) = (&self.h, y as f64);
        MapRow([h[1] * y, h[4] * y, h[7] * y])
    }

    /// `map.apply(x, y)` for the row's `y`, bit for bit.
    #[inline]
    pub fn at(&self, x: usize, row: MapRow) -> Option<(f64, f64)> {
        let (h, c, r) = (&self.h, self.cols[x], row.0);
        if let Some(pan) = &self.pan_cols {
            if !pan.live[x] {
                return None;
            }
            let (den, sx) = (pan.den[x], pan.sx[x]);
            return Some((sx, (c[1] + r[1] + h[5]) / den));
        }
        let den = c[2] + r[2] + h[8];
        if den <= 1e-9 {
            return None;
        }
        Some(((c[0] + r[0] + h[2]) / den, (c[1] + r[1] + h[5]) / den))
    }

    /// [`Self::at`] of the columns `x0..x0 + n` of a row into `sx` and
    /// `sy`, ([`NOWHERE`], [`NOWHERE`]) where it is `None`; `n` (the
    /// count returned) is [`CHUNK`] but at the last columns. A pan's
    /// chunk is one flat loop (its divisions vectorise), the same
    /// operations as [`Self::at`]'s.
    #[inline(always)]
    pub fn points(
        &self,
        x0: usize,
        row: MapRow,
        sx: &mut [f64; CHUNK],
        sy: &mut [f64; CHUNK],
    ) -> usize {
        let n = CHUNK.min(self.cols.len() - x0);
        match &self.pan_cols {
            Some(pan) if n == CHUNK => {
                let (r1, h5) = (row.0[1], self.h[5]);
                let cols = x0..x0 + CHUNK;
                let (den, c1) = (&pan.den[cols.clone()], &pan.c1[cols.clone()]);
                let (px, live) = (&pan.sx[cols.clone()], &pan.live[cols]);
                for k in 0..CHUNK {
                    let y = (c1[k] + r1 + h5) / den[k];
                    sy[k] = if live[k] { y } else { NOWHERE };
                    sx[k] = px[k];
                }
            }
            _ => {
                for k in 0..n {
                    (sx[k], sy[k]) = self.at(x0 + k, row).unwrap_or((NOWHERE, NOWHERE));
                }
            }
        }
        n
    }

    /// The [`Taps`] of the columns `x0..x0 + n` of a row in the `w`×`h`
    /// source frame, and `n` (as [`Self::points`]): `Taps::of` the points,
    /// bit for bit. A pan's chunk takes its columns' x taps as they are
    /// (the source x depends on the column only) and derives the y taps
    /// in one flat loop.
    #[inline(always)]
    pub fn taps(&self, x0: usize, row: MapRow, (w, h): (usize, usize)) -> (Taps, usize) {
        let n = CHUNK.min(self.cols.len() - x0);
        match &self.pan_cols {
            Some(pan) if n == CHUNK && pan.src_w == w => {
                let (r1, h5) = (row.0[1], self.h[5]);
                let cols = x0..x0 + CHUNK;
                let (den, c1) = (&pan.den[cols.clone()], &pan.c1[cols.clone()]);
                let (x_inside, x_base) = (&pan.x_inside[cols.clone()], &pan.x_base[cols.clone()]);
                let (x_dx, x_fx) = (&pan.x_dx[cols.clone()], &pan.x_fx[cols]);
                let mut t = Taps::default();
                let ymax = (h - 1) as f64;
                let (h32, w3) = (h as i32, 3 * w as i32);
                for k in 0..CHUNK {
                    let py = (c1[k] + r1 + h5) / den[k];
                    let inside = x_inside[k] && py >= 0.0 && py <= ymax;
                    let y = if inside { py as f32 } else { 0.0 };
                    let y0 = truncate(y);
                    t.inside[k] = inside;
                    t.fx[k] = x_fx[k];
                    t.fy[k] = y - y0 as f32;
                    t.dx[k] = x_dx[k];
                    t.dy[k] = if y0 + 1 < h32 { w3 } else { 0 };
                    t.base[k] = y0 * w3 + x_base[k];
                }
                (t, n)
            }
            _ => {
                let (mut sx, mut sy) = ([0.0; CHUNK], [0.0; CHUNK]);
                self.points(x0, row, &mut sx, &mut sy);
                (Taps::of(&sx, &sy, (w, h)), n)
            }
        }
    }

    /// [`Self::at`] where the point lies inside a `w`×`h` frame (edges
    /// included), as `f32` for [`bilinear_at`].
    #[inline]
    pub fn inside(&self, x: usize, row: MapRow, size: (usize, usize)) -> Option<(f32, f32)> {
        let (sx, sy) = self.at(x, row)?;
        inside(sx, sy, size)
    }

    /// The index of the pixel nearest to [`Self::at`] (rounded half away
    /// from zero, as `f64::round`), if inside the `w`×`h` frame.
    #[inline]
    pub fn nearest(&self, x: usize, row: MapRow, (w, h): (usize, usize)) -> Option<usize> {
        let (sx, sy) = self.at(x, row)?;
        nearest_index(sx, sy, w, h)
    }
}

/// Source point `(sx, sy)` as `f32` for [`bilinear_at`] if it lies inside a
/// `w`×`h` frame (edges included).
#[inline(always)]
pub fn inside(sx: f64, sy: f64, (w, h): (usize, usize)) -> Option<(f32, f32)> {
    (sx >= 0.0 && sy >= 0.0 && sx <= (w - 1) as f64 && sy <= (h - 1) as f64)
        .then_some((sx as f32, sy as f32))
}

/// The index of pixel `(sx.round(), sy.round())` if inside the `w`×`h`
/// frame, without the `round` library call. Rounded and compared as
/// doubles, which vectorises (the integers [`round_half_away`] would
/// give are these doubles' values).
#[inline]
pub fn nearest_index(sx: f64, sy: f64, w: usize, h: usize) -> Option<usize> {
    let (x, y) = (round_half_away_f64(sx), round_half_away_f64(sy));
    (x >= 0.0 && y >= 0.0 && x < w as f64 && y < h as f64).then(|| y as usize * w + x as usize)
}

/// [`nearest_index`] as an `i32`, −1 for `None`, for frames of fewer
/// than 2³¹ pixels: branch-free, so that a row of them vectorises.
#[inline(always)]
pub fn nearest_index_i32(sx: f64, sy: f64, w: usize, h: usize) -> i32 {
    let (x, y) = (round_half_away_f64(sx), round_half_away_f64(sy));
    let ok = x >= 0.0 && y >= 0.0 && x < w as f64 && y < h as f64;
    let (x, y) = if ok { (x, y) } else { (-1.0, 0.0) };
    y as i32 * w as i32 + x as i32
}

/// [`round_half_away`] as a double: `v.round()` for finite `v`.
#[inline(always)]
fn round_half_away_f64(v: f64) -> f64 {
    (v + BELOW_HALF.copysign(v)).trunc()
}

/// The largest double below ½.
const BELOW_HALF: f64 = 0.49999999999999994;

/// `v.round() as i64` for finite `v` (saturating beyond `i64`): the
/// largest double below ½ added with `v`'s sign, then truncated, which is
/// how LLVM itself expands `round` where the CPU has no instruction for it.
#[inline]
pub fn round_half_away(v: f64) -> i64 {
    (v + BELOW_HALF.copysign(v)) as i64
}

/// Bilinear resampling of an interleaved RGB image through `to_src` (output
/// pixel → source pixel), times `scale`. Where the source point leaves the
/// frame, `out` is 0 and `valid` 0; elsewhere `valid` is 1.
#[multiversion(targets("x86_64+avx2+fma"))]
pub fn warp_rgb<T: Channel>(
    src: &[T],
    to_src: &PanMap,
    scale: f32,
    (w, h): (usize, usize),
    out: &mut [f32],
    valid: &mut [u8],
) {
    assert_eq!(src.len(), 3 * w * h);
    assert_eq!(out.len(), 3 * w * h);
    assert_eq!(valid.len(), w * h);
    let map = MapRows::new(to_src, w);
    for (y, (out_row, valid_row)) in out
        .chunks_exact_mut(3 * w)
        .zip(valid.chunks_exact_mut(w))
        .enumerate()
    {
        warp_row_into(src, &map, y, scale, (w, h), out_row, valid_row);
    }
}

/// The `valid` plane of [`warp_rgb`] through `to_src` alone (1 where the
/// source point lies inside the frame), without resampling anything.
#[multiversion(targets("x86_64+avx2+fma"))]
pub fn valid_into(to_src: &PanMap, (w, h): (usize, usize), valid: &mut [u8]) {
    assert_eq!(valid.len(), w * h);
    let map = MapRows::new(to_src, w);
    let (mut sx, mut sy) = ([0.0; CHUNK], [0.0; CHUNK]);
    for (y, valid_row) in valid.chunks_exact_mut(w).enumerate() {
        let row = map.row(y);
        for (c, out) in valid_row.chunks_mut(CHUNK).enumerate() {
            map.points(c * CHUNK, row, &mut sx, &mut sy);
            for (k, v) in out.iter_mut().enumerate() {
                *v = u8::from(inside(sx[k], sy[k], (w, h)).is_some());
            }
        }
    }
}

/// Row `y` of [`warp_rgb`] through `map` (its [`MapRows`]): `out_row`
/// (`3w`) and `valid_row` (`w`).
#[inline(always)]
pub fn warp_row_into<T: Channel>(
    src: &[T],
    map: &MapRows,
    y: usize,
    scale: f32,
    (w, h): (usize, usize),
    out_row: &mut [f32],
    valid_row: &mut [u8],
) {
    assert!(out_row.len() == 3 * w && valid_row.len() == w);
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 is present (detected just above); the rows' lengths
        // are checked above.
        unsafe { warp_row_avx2(src, map, y, scale, (w, h), out_row, valid_row) };
        return;
    }
    let row = map.row(y);
    for x0 in (0..w).step_by(CHUNK) {
        let (taps, n) = map.taps(x0, row, (w, h));
        warp_chunk_plain(src, &taps, (x0, n), scale, w, out_row, valid_row);
    }
}

/// The pixels `x0..x0 + n` of a row of [`warp_rgb`] from their [`Taps`],
/// one at a time.
#[inline(always)]
fn warp_chunk_plain<T: Channel>(
    src: &[T],
    taps: &Taps,
    (x0, n): (usize, usize),
    scale: f32,
    w: usize,
    out_row: &mut [f32],
    valid_row: &mut [u8],
) {
    for k in 0..n {
        let x = x0 + k;
        let rgb = if taps.inside[k] {
            valid_row[x] = 1;
            taps.blend4(src, k) * F4::splat(scale)
        } else {
            valid_row[x] = 0;
            F4::splat(0.0)
        };
        // Four lanes, the fourth on the next pixel's red (which that
        // pixel then writes): one store, not two.
        if x + 1 < w {
            out_row[3 * x..3 * x + 4].copy_from_slice(&rgb.to_array());
        } else {
            out_row[3 * x..3 * x + 3].copy_from_slice(&rgb.to_array()[..3]);
        }
    }
}

/// [`warp_row_into`] with two pixels to an AVX register: a chunk whose
/// pixels all lie inside the frame (nearly every chunk) is blended in
/// pairs, the lanes 0–3 and 4–7 each a pixel's R, G, B and a spare lane,
/// with the same operations per lane as [`Taps::blend4`] (unfused), so the
/// same bits; a chunk wholly outside is zeros; the others go pixel by
/// pixel.
///
/// # Safety
/// AVX2 must be present; `out_row` must hold `3w` samples and `valid_row`
/// `w`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn warp_row_avx2<T: Channel>(
    src: &[T],
    map: &MapRows,
    y: usize,
    scale: f32,
    (w, h): (usize, usize),
    out_row: &mut [f32],
    valid_row: &mut [u8],
) {
    use std::arch::x86_64::*;
    let row = map.row(y);
    let scale8 = _mm256_set1_ps(scale);
    // Which pixel's fraction each lane of a pair takes.
    let spread = [
        _mm256_setr_epi32(0, 0, 0, 0, 1, 1, 1, 1),
        _mm256_setr_epi32(2, 2, 2, 2, 3, 3, 3, 3),
        _mm256_setr_epi32(4, 4, 4, 4, 5, 5, 5, 5),
        _mm256_setr_epi32(6, 6, 6, 6, 7, 7, 7, 7),
    ];
    let out = out_row.as_mut_ptr();
    let pan = map
        .pan_cols
        .as_ref()
        .filter(|pan| pan.src_w == w && map.width() == w && 3 * w * h < i32::MAX as usize);
    // The taps of a block of chunks are derived before any of them is
    // blended, so that the divisions of the ones overlap the blends of the
    // others.
    let mut block = [(Taps::default(), 0u32); BLOCK];
    for b0 in (0..w).step_by(CHUNK * BLOCK) {
        let chunks = (w - b0).div_ceil(CHUNK).min(BLOCK);
        // Every lane store below stays inside the row (x0 + 8 < w): the
        // last pixel's fourth lane is the next chunk's first red.
        let full = |c: usize| b0 + (c + 1) * CHUNK < w;
        for (c, slot) in block.iter_mut().enumerate().take(chunks) {
            let x0 = b0 + c * CHUNK;
            if !full(c) {
                break;
            }
            *slot = match pan {
                // SAFETY: AVX2 is present; the columns exist (x0 + 8 < w).
                Some(pan) => unsafe { pan_taps_avx2(pan, x0, (row.0[1], map.h[5]), (w, h)) },
                None => {
                    let (taps, _) = map.taps(x0, row, (w, h));
                    let mut inside = 0;
                    for (k, &i) in taps.inside.iter().enumerate() {
                        inside |= u32::from(i) << k;
                    }
                    (taps, inside)
                }
            };
        }
        for (c, (taps, inside)) in block.iter().enumerate().take(chunks) {
            let x0 = b0 + c * CHUNK;
            if full(c) {
                let (all_in, any_in) = (*inside == (1 << CHUNK) - 1, *inside != 0);
                if all_in && T::pairs_fit(taps, src.len()) {
                    // SAFETY: the loads are within `src` (`pairs_fit`), the
                    // stores within `out_row` (x0 + 8 < w, 3w samples).
                    unsafe {
                        let fx = _mm256_loadu_ps(taps.fx.as_ptr());
                        let fy = _mm256_loadu_ps(taps.fy.as_ptr());
                        for (pair, spread) in spread.iter().enumerate() {
                            let k = 2 * pair;
                            let [tl, tr, bl, br] = T::pair_taps_avx2(src, taps, k);
                            let fx = _mm256_permutevar8x32_ps(fx, *spread);
                            let fy = _mm256_permutevar8x32_ps(fy, *spread);
                            let top = _mm256_add_ps(tl, _mm256_mul_ps(fx, _mm256_sub_ps(tr, tl)));
                            let bottom =
                                _mm256_add_ps(bl, _mm256_mul_ps(fx, _mm256_sub_ps(br, bl)));
                            let v =
                                _mm256_add_ps(top, _mm256_mul_ps(fy, _mm256_sub_ps(bottom, top)));
                            let v = _mm256_mul_ps(v, scale8);
                            let at = out.add(3 * (x0 + k));
                            _mm_storeu_ps(at, _mm256_castps256_ps128(v));
                            _mm_storeu_ps(at.add(3), _mm256_extractf128_ps::<1>(v));
                        }
                    }
                    valid_row[x0..x0 + CHUNK].copy_from_slice(&[1; CHUNK]);
                    continue;
                }
                if !any_in {
                    out_row[3 * x0..3 * (x0 + CHUNK)].fill(0.0);
                    valid_row[x0..x0 + CHUNK].fill(0);
                    continue;
                }
            }
            let (taps, n) = map.taps(x0, row, (w, h));
            warp_chunk_plain(src, &taps, (x0, n), scale, w, out_row, valid_row);
        }
    }
}

/// Chunks a block of [`warp_row_avx2`] takes.
#[cfg(target_arch = "x86_64")]
const BLOCK: usize = 8;

/// [`MapRows::taps`] of a pan's columns `x0..x0 + 8` (which exist) in a
/// `w`×`h` source frame as wide as the map, in AVX registers, the same
/// operations lane by lane (so the same bits where inside; the fields of
/// a point outside are not the same, and meaningless as there; `inside`
/// is left all false), and which points lie inside as the mask's low 8
/// bits.
///
/// # Safety
/// AVX2 must be present (the caller's target features: this is inlined
/// into it); `x0 + 8` columns must exist.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn pan_taps_avx2(
    pan: &PanCols,
    x0: usize,
    (r1, h5): (f64, f64),
    (w, h): (usize, usize),
) -> (Taps, u32) {
    use std::arch::x86_64::*;
    let cols = x0..x0 + CHUNK;
    let (c1, den) = (&pan.c1[cols.clone()], &pan.den[cols.clone()]);
    let (x_inside, x_base) = (&pan.x_inside[cols.clone()], &pan.x_base[cols.clone()]);
    let (x_dx, x_fx) = (&pan.x_dx[cols.clone()], &pan.x_fx[cols]);
    let mut t = Taps::default();
    // SAFETY: each slice holds the 8 values loaded; the stores are into
    // the taps' arrays of 8.
    let inside = unsafe {
        let (r1, h5) = (_mm256_set1_pd(r1), _mm256_set1_pd(h5));
        let (zero, ymax) = (_mm256_setzero_pd(), _mm256_set1_pd((h - 1) as f64));
        // A function, not a closure: a closure is compiled apart, without
        // the target features of the function it is inlined into.
        #[inline(always)]
        unsafe fn half(
            (c1, den): (*const f64, *const f64),
            (r1, h5): (__m256d, __m256d),
            (zero, ymax): (__m256d, __m256d),
        ) -> (__m128, u32) {
            // SAFETY: AVX is present and four values at each pointer (as
            // the caller says).
            unsafe {
                let py = _mm256_div_pd(
                    _mm256_add_pd(_mm256_add_pd(_mm256_loadu_pd(c1), r1), h5),
                    _mm256_loadu_pd(den),
                );
                let ok = _mm256_and_pd(
                    _mm256_cmp_pd::<_CMP_GE_OQ>(py, zero),
                    _mm256_cmp_pd::<_CMP_LE_OQ>(py, ymax),
                );
                (_mm256_cvtpd_ps(py), _mm256_movemask_pd(ok) as u32)
            }
        }
        let (c1, den) = (c1.as_ptr(), den.as_ptr());
        let (lo, lo_ok) = half((c1, den), (r1, h5), (zero, ymax));
        let (hi, hi_ok) = half((c1.add(4), den.add(4)), (r1, h5), (zero, ymax));
        let x_in = _mm_loadl_epi64(x_inside.as_ptr().cast());
        let x_in = _mm_movemask_epi8(_mm_cmpeq_epi8(x_in, _mm_setzero_si128())) as u32;
        let inside = (lo_ok | hi_ok << 4) & !x_in & 0xff;
        let py = _mm256_set_m128(hi, lo);
        let y0 = _mm256_cvttps_epi32(py);
        let fy = _mm256_sub_ps(py, _mm256_cvtepi32_ps(y0));
        let (h32, w3) = (_mm256_set1_epi32(h as i32), _mm256_set1_epi32(3 * w as i32));
        let below = _mm256_cmpgt_epi32(h32, _mm256_add_epi32(y0, _mm256_set1_epi32(1)));
        let dy = _mm256_and_si256(below, w3);
        let base = _mm256_add_epi32(
            _mm256_mullo_epi32(y0, w3),
            _mm256_loadu_si256(x_base.as_ptr().cast()),
        );
        _mm256_storeu_ps(t.fy.as_mut_ptr(), fy);
        _mm256_storeu_si256(t.dy.as_mut_ptr().cast(), dy);
        _mm256_storeu_si256(t.base.as_mut_ptr().cast(), base);
        inside
    };
    t.dx.copy_from_slice(x_dx);
    t.fx.copy_from_slice(x_fx);
    (t, inside)
}

/// The bilinear taps of a chunk of source points ([`MapRows::points`]) in
/// a `w`×`h` frame: what [`bilinear_at`] derives from each point inside
/// the frame ([`inside`]), for all of them in one flat loop (it
/// vectorises), so that only the blends are left per pixel.
#[derive(Debug, Clone, Copy, Default)]
pub struct Taps {
    /// The point lies inside the frame (the other fields are meaningless
    /// where it does not).
    pub inside: [bool; CHUNK],
    /// The top-left tap's first sample.
    base: [i32; CHUNK],
    /// The offsets of the right and of the lower taps (0 on the last
    /// column or row).
    dx: [i32; CHUNK],
    dy: [i32; CHUNK],
    fx: [f32; CHUNK],
    fy: [f32; CHUNK],
}

impl Taps {
    /// The taps of points `(sx[k], sy[k])`.
    #[inline(always)]
    pub fn of(sx: &[f64; CHUNK], sy: &[f64; CHUNK], (w, h): (usize, usize)) -> Taps {
        let mut t = Taps {
            inside: [false; CHUNK],
            base: [0; CHUNK],
            dx: [0; CHUNK],
            dy: [0; CHUNK],
            fx: [0.0; CHUNK],
            fy: [0.0; CHUNK],
        };
        let (xmax, ymax) = ((w - 1) as f64, (h - 1) as f64);
        let (w32, h32) = (w as i32, h as i32);
        for k in 0..CHUNK {
            let (px, py) = (sx[k], sy[k]);
            let inside = px >= 0.0 && py >= 0.0 && px <= xmax && py <= ymax;
            // As `inside` and `bilinear_at`: the point as f32, its floor
            // (truncation, x, y ≥ 0), the fractions.
            let (x, y) = if inside {
                (px as f32, py as f32)
            } else {
                (0.0, 0.0)
            };
            // Truncation without `as i32`'s NaN and saturation fix-ups,
            // which made this loop scalar: x, y lie in [0, w − 1] and
            // [0, h − 1] (frames hold fewer than 2³¹ samples).
            let (x0, y0) = (truncate(x), truncate(y));
            t.inside[k] = inside;
            t.fx[k] = x - x0 as f32;
            t.fy[k] = y - y0 as f32;
            t.dx[k] = if x0 + 1 < w32 { 3 } else { 0 };
            t.dy[k] = if y0 + 1 < h32 { 3 * w32 } else { 0 };
            t.base[k] = 3 * (y0 * w32 + x0);
        }
        t
    }

    /// [`bilinear_at`] of point `k` (inside the frame), bit for bit.
    #[inline(always)]
    pub fn blend<T: Channel>(&self, src: &[T], k: usize) -> [f32; 3] {
        let v = self.blend4(src, k).to_array();
        [v[0], v[1], v[2]]
    }

    /// [`Self::blend`] in the lanes 0–2 of an [`F4`] (lane 3 meaningless).
    #[inline(always)]
    pub fn blend4<T: Channel>(&self, src: &[T], k: usize) -> F4 {
        blend(
            src,
            self.base[k] as usize,
            (self.dx[k] as usize, self.dy[k] as usize),
            self.fx[k],
            self.fy[k],
        )
    }
}

/// The bilinear RGB sample of `src` (`w` wide) at `(x, y)`, inside the frame.
#[inline]
pub fn bilinear<T: Channel>(src: &[T], w: usize, x: f32, y: f32) -> [f32; 3] {
    bilinear_at(src, (w, src.len() / (3 * w)), x, y)
}

/// A channel type the warps read, four samples at a time.
pub trait Channel: Copy + Into<f32> {
    /// The first four samples of `s` (which holds at least four).
    fn four(s: &[Self]) -> F4;

    /// Whether [`Self::pair_taps_avx2`] may read the taps of all the
    /// chunk's points from a source of `len` samples.
    #[cfg(target_arch = "x86_64")]
    fn pairs_fit(taps: &Taps, len: usize) -> bool;

    /// The four taps (top left, top right, bottom left, bottom right) of
    /// points `k` and `k + 1`, each as the four samples from its first
    /// (as [`Self::four`]) in the lanes 0–3 and 4–7.
    ///
    /// # Safety
    /// AVX2 must be present and [`Self::pairs_fit`] hold for `src.len()`.
    #[cfg(target_arch = "x86_64")]
    unsafe fn pair_taps_avx2(src: &[Self], taps: &Taps, k: usize)
    -> [std::arch::x86_64::__m256; 4];
}

impl Channel for u8 {
    #[inline(always)]
    fn four(s: &[u8]) -> F4 {
        F4::from_bytes([s[0], s[1], s[2], s[3]])
    }

    /// Each row's pair of taps is one 8-byte load (left RGB, right RGB),
    /// so the right tap must be the next pixel (not the last column).
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    fn pairs_fit(taps: &Taps, len: usize) -> bool {
        let mut ok = true;
        for k in 0..CHUNK {
            ok &= taps.dx[k] == 3 && (taps.base[k] + taps.dy[k]) as usize + 8 <= len;
        }
        ok
    }

    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn pair_taps_avx2(src: &[u8], taps: &Taps, k: usize) -> [std::arch::x86_64::__m256; 4] {
        use std::arch::x86_64::*;
        let p = src.as_ptr();
        let (b0, b1) = (taps.base[k] as usize, taps.base[k + 1] as usize);
        let (d0, d1) = (taps.dy[k] as usize, taps.dy[k + 1] as usize);
        // SAFETY: AVX2 is present and the 8 bytes from each row's left tap
        // lie within `src` (as the caller guarantees).
        unsafe {
            let row_of = |a: usize, b: usize| {
                _mm256_set_m128i(
                    _mm_loadl_epi64(p.add(b).cast()),
                    _mm_loadl_epi64(p.add(a).cast()),
                )
            };
            let (top, bottom) = (row_of(b0, b1), row_of(b0 + d0, b1 + d1));
            // Bytes 0–3 (the left tap) and 3–6 (the right) of each lane's
            // 8, widened to 32 bits.
            let left = _mm256_setr_epi8(
                0, -1, -1, -1, 1, -1, -1, -1, 2, -1, -1, -1, 3, -1, -1, -1, 0, -1, -1, -1, 1, -1,
                -1, -1, 2, -1, -1, -1, 3, -1, -1, -1,
            );
            let right = _mm256_setr_epi8(
                3, -1, -1, -1, 4, -1, -1, -1, 5, -1, -1, -1, 6, -1, -1, -1, 3, -1, -1, -1, 4, -1,
                -1, -1, 5, -1, -1, -1, 6, -1, -1, -1,
            );
            let f = |v: __m256i, m: __m256i| _mm256_cvtepi32_ps(_mm256_shuffle_epi8(v, m));
            [
                f(top, left),
                f(top, right),
                f(bottom, left),
                f(bottom, right),
            ]
        }
    }
}

impl Channel for f32 {
    #[inline(always)]
    fn four(s: &[f32]) -> F4 {
        F4::load(s)
    }

    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    fn pairs_fit(taps: &Taps, len: usize) -> bool {
        let mut ok = true;
        for k in 0..CHUNK {
            ok &= (taps.base[k] + taps.dy[k] + taps.dx[k]) as usize + 4 <= len;
        }
        ok
    }

    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn pair_taps_avx2(src: &[f32], taps: &Taps, k: usize) -> [std::arch::x86_64::__m256; 4] {
        use std::arch::x86_64::*;
        let p = src.as_ptr();
        let (b0, b1) = (taps.base[k] as usize, taps.base[k + 1] as usize);
        let (x0, x1) = (taps.dx[k] as usize, taps.dx[k + 1] as usize);
        let (d0, d1) = (taps.dy[k] as usize, taps.dy[k + 1] as usize);
        // SAFETY: AVX2 is present and the four samples from each tap lie
        // within `src` (as the caller guarantees).
        unsafe {
            let tap = |a: usize, b: usize| {
                _mm256_set_m128(_mm_loadu_ps(p.add(b)), _mm_loadu_ps(p.add(a)))
            };
            [
                tap(b0, b1),
                tap(b0 + x0, b1 + x1),
                tap(b0 + d0, b1 + d1),
                tap(b0 + d0 + x0, b1 + d1 + x1),
            ]
        }
    }
}

/// [`bilinear`] with the frame's height given. R, G and B go through the
/// lanes of one [`F4`] (the same operations per lane as per channel).
#[inline(always)]
pub fn bilinear_at<T: Channel>(src: &[T], (w, h): (usize, usize), x: f32, y: f32) -> [f32; 3] {
    // Inside the frame x, y ≥ 0, so truncation is the floor (and below 0
    // both give pixel 0 with the same fraction). On the last column or row
    // the far tap is the near one.
    let (x0, y0) = (truncate(x).max(0) as usize, truncate(y).max(0) as usize);
    let dx = if x0 + 1 < w { 3 } else { 0 };
    let dy = if y0 + 1 < h { 3 * w } else { 0 };
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let v = blend(src, 3 * (y0 * w + x0), (dx, dy), fx, fy).to_array();
    [v[0], v[1], v[2]]
}

/// The bilinear blend of the four taps from sample `base` (the right and
/// lower ones `dx` and `dy` further) at fractions `fx`, `fy`, in lanes 0–2.
#[inline(always)]
fn blend<T: Channel>(src: &[T], base: usize, (dx, dy): (usize, usize), fx: f32, fy: f32) -> F4 {
    // Four samples a tap where the image has a fourth after the last tap.
    let Some(taps) = src.get(base..base + dy + dx + 4) else {
        let [r, g, b] = bilinear_last(&src[base..base + dy + dx + 3], (dx, dy), fx, fy);
        return F4::load(&[r, g, b, 0.0]);
    };
    let px = |k: usize| T::four(&taps[k..k + 4]);
    let (fx, fy) = (F4::splat(fx), F4::splat(fy));
    let top = px(0).lerp(px(dx), fx);
    let bottom = px(dy).lerp(px(dy + dx), fx);
    top.lerp(bottom, fy)
}

/// [`bilinear_at`] channel by channel, where the last tap is the image's
/// last pixel.
#[cold]
#[inline(never)]
fn bilinear_last<T: Channel>(taps: &[T], (dx, dy): (usize, usize), fx: f32, fy: f32) -> [f32; 3] {
    let mut out = [0.0; 3];
    for (c, o) in out.iter_mut().enumerate() {
        let (a, b): (f32, f32) = (taps[c].into(), taps[dx + c].into());
        let (d, e): (f32, f32) = (taps[dy + c].into(), taps[dy + dx + c].into());
        let top = a + fx * (b - a);
        let bottom = d + fx * (e - d);
        *o = top + fy * (bottom - top);
    }
    out
}

/// The 3×3 box mean of `src` into `dst`, `tmp` as scratch (all `w·h`).
/// Border pixels average the neighbours that exist.
pub fn box3(src: &[f32], tmp: &mut [f32], dst: &mut [f32], w: usize, h: usize) {
    dst.copy_from_slice(src);
    box3_in_place(dst, tmp, w, h);
}

/// [`box3`] in place: `buf` becomes its own 3×3 box mean. Each mean sums
/// its terms left to right, then top to bottom, as the definition (the tests' `box3_reference`)
/// (running sums would round differently).
#[multiversion(targets("x86_64+avx2+fma"))]
pub fn box3_in_place(buf: &mut [f32], tmp: &mut [f32], w: usize, h: usize) {
    assert!(buf.len() == w * h && tmp.len() == w * h);
    if w == 0 || h == 0 {
        return;
    }
    for (r, t) in buf.chunks_exact(w).zip(tmp.chunks_exact_mut(w)) {
        box3_across(r, t);
    }
    let row = |y: usize| &tmp[y * w..(y + 1) * w];
    for (y, out) in buf.chunks_exact_mut(w).enumerate() {
        match (y.saturating_sub(1), (y + 1).min(h - 1)) {
            (a, b) if a == b => box3_down(&[row(a)], out),
            (a, b) if a + 1 == b => box3_down(&[row(a), row(b)], out),
            (a, b) => box3_down(&[row(a), row(a + 1), row(b)], out),
        }
    }
}

/// The first pass of [`box3_in_place`]: each value of `row` the mean of
/// itself and its neighbours in the row, into `out`.
#[inline(always)]
fn box3_across(row: &[f32], out: &mut [f32]) {
    let w = row.len();
    if w == 1 {
        out[0] = row[0];
        return;
    }
    out[0] = (row[0] + row[1]) / 2.0;
    for (o, ((&a, &b), &c)) in out[1..w - 1]
        .iter_mut()
        .zip(row.iter().zip(&row[1..]).zip(&row[2..]))
    {
        *o = (a + b + c) / 3.0;
    }
    out[w - 1] = (row[w - 2] + row[w - 1]) / 2.0;
}

/// The second pass of [`box3_in_place`]: per column, the mean of `rows`
/// (one to three), top to bottom, into `out`.
#[inline(always)]
fn box3_down(rows: &[&[f32]], out: &mut [f32]) {
    match *rows {
        [p] => {
            for (o, &p) in out.iter_mut().zip(p) {
                *o = 0.0 + p;
            }
        }
        [p, q] => {
            for (o, (&p, &q)) in out.iter_mut().zip(p.iter().zip(q)) {
                *o = (0.0 + p + q) / 2.0;
            }
        }
        [p, q, r] => {
            for (o, ((&p, &q), &r)) in out.iter_mut().zip(p.iter().zip(q).zip(r)) {
                *o = (0.0 + p + q + r) / 3.0;
            }
        }
        _ => unreachable!("one to three rows"),
    }
}

/// The 3×3 box mean ([`box3_in_place`]) of the per-pixel sums over R, G
/// and B of `|a − b·b_scale|` of two interleaved RGB8 `w`×`h` images,
/// into `out`, a row at a time: the rows' sums and means across are kept
/// for three rows only, so that no full plane but `out` is written. The
/// same bits as the sums into a plane, then [`box3_in_place`].
#[multiversion(targets("x86_64+avx2+fma"))]
pub fn abs_diff_box_means(
    a: &[u8],
    b: &[u8],
    b_scale: f32,
    (w, h): (usize, usize),
    out: &mut [f32],
) {
    assert!(out.len() == w * h && a.len() == 3 * out.len() && b.len() == a.len());
    if w == 0 || h == 0 {
        return;
    }
    // Rows' means across, row r in slot r % 3: three are enough for the
    // pass down.
    let (mut sums, mut across) = (vec![0.0f32; w], vec![0.0f32; 3 * w]);
    let n = 3 * w;
    // A function, not a closure: a closure is compiled apart, without the
    // target features of the version it is called from.
    #[inline(always)]
    fn down(across: &[f32], (w, h): (usize, usize), y: usize, out: &mut [f32]) {
        let row = |r: usize| &across[(r % 3) * w..(r % 3 + 1) * w];
        let out = &mut out[y * w..(y + 1) * w];
        match (y.saturating_sub(1), (y + 1).min(h - 1)) {
            (a, b) if a == b => box3_down(&[row(a)], out),
            (a, b) if a + 1 == b => box3_down(&[row(a), row(b)], out),
            (a, b) => box3_down(&[row(a), row(a + 1), row(b)], out),
        }
    }
    for r in 0..h {
        let (a, b) = (&a[r * n..(r + 1) * n], &b[r * n..(r + 1) * n]);
        abs_diff_row(a, b, b_scale, &mut sums);
        box3_across(&sums, &mut across[(r % 3) * w..(r % 3 + 1) * w]);
        // Row r completes row r − 1's neighbourhood, the last row its own.
        if r >= 1 {
            down(&across, (w, h), r - 1, out);
        }
        if r + 1 == h {
            down(&across, (w, h), r, out);
        }
    }
}

/// One row of [`abs_diff_box_means`]' per-pixel sums: a chunk's
/// differences in one flat loop (it vectorises), then each pixel's three
/// summed in channel order.
#[inline(always)]
fn abs_diff_row(a: &[u8], b: &[u8], b_scale: f32, out: &mut [f32]) {
    const PX: usize = 16;
    let mut d = [0.0f32; 3 * PX];
    for ((o, a), b) in out
        .chunks_mut(PX)
        .zip(a.chunks(3 * PX))
        .zip(b.chunks(3 * PX))
    {
        for ((d, &a), &b) in d.iter_mut().zip(a).zip(b) {
            *d = (a as f32 - b as f32 * b_scale).abs();
        }
        for (o, d) in o.iter_mut().zip(d.chunks_exact(3)) {
            *o = d[0] + d[1] + d[2];
        }
    }
}

/// The median of `values` (reordered); `None` when empty.
pub fn median(values: &mut [f32]) -> Option<f32> {
    if values.is_empty() {
        return None;
    }
    let mid = values.len() / 2;
    let (_, m, _) = values.select_nth_unstable_by(mid, f32::total_cmp);
    Some(*m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The definition [`warp_rgb`] is held to: per pixel, the map applied,
    /// the floor of the point, the bilinear blend.
    fn warp_rgb_reference(
        src: &[f32],
        to_src: &PanMap,
        scale: f32,
        (w, h): (usize, usize),
        out: &mut [f32],
        valid: &mut [u8],
    ) {
        let (xmax, ymax) = ((w - 1) as f64, (h - 1) as f64);
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                let o = &mut out[3 * i..3 * i + 3];
                match to_src.apply(x as f64, y as f64) {
                    Some((sx, sy)) if sx >= 0.0 && sy >= 0.0 && sx <= xmax && sy <= ymax => {
                        let (sx, sy) = (sx as f32, sy as f32);
                        let (x0, y0) = (sx.floor() as usize, sy.floor() as usize);
                        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
                        let (fx, fy) = (sx - x0 as f32, sy - y0 as f32);
                        let at = |xx: usize, yy: usize, c: usize| src[3 * (yy * w + xx) + c];
                        for (c, o) in o.iter_mut().enumerate() {
                            let top = at(x0, y0, c) + (at(x1, y0, c) - at(x0, y0, c)) * fx;
                            let bottom = at(x0, y1, c) + (at(x1, y1, c) - at(x0, y1, c)) * fx;
                            *o = (top + (bottom - top) * fy) * scale;
                        }
                        valid[i] = 1;
                    }
                    _ => {
                        o.fill(0.0);
                        valid[i] = 0;
                    }
                }
            }
        }
    }

    /// The definition [`box3_in_place`] is held to: each mean summed from
    /// 0, left to right, then top to bottom.
    fn box3_reference(buf: &mut [f32], tmp: &mut [f32], w: usize, h: usize) {
        for (r, t) in buf.chunks_exact(w).zip(tmp.chunks_exact_mut(w)) {
            for (x, o) in t.iter_mut().enumerate() {
                let (a, b) = (x.saturating_sub(1), (x + 1).min(w - 1));
                *o = (r[a..=b].iter().sum::<f32>()) / (b - a + 1) as f32;
            }
        }
        for y in 0..h {
            let (a, b) = (y.saturating_sub(1), (y + 1).min(h - 1));
            for x in 0..w {
                let mut s = 0.0;
                for yy in a..=b {
                    s += tmp[yy * w + x];
                }
                buf[y * w + x] = s / (b - a + 1) as f32;
            }
        }
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|f| f.to_bits()).collect()
    }

    /// [`warp_rgb`] of `vals` against [`warp_rgb_reference`], bit for bit,
    /// and of `vals` as bytes (read as the floats they convert to).
    fn warps_match_reference(
        vals: &[f32],
        map: &PanMap,
        scale: f32,
        (w, h): (usize, usize),
    ) -> Result<(), TestCaseError> {
        let (mut got, mut want) = (vec![0.0; 3 * w * h], vec![1.0; 3 * w * h]);
        let (mut got_valid, mut want_valid) = (vec![7; w * h], vec![7; w * h]);
        warp_rgb(vals, map, scale, (w, h), &mut got, &mut got_valid);
        warp_rgb_reference(vals, map, scale, (w, h), &mut want, &mut want_valid);
        prop_assert_eq!(bits(&got), bits(&want));
        prop_assert_eq!(&got_valid, &want_valid);
        let bytes: Vec<u8> = vals.iter().map(|&v| v as u8).collect();
        let floats: Vec<f32> = bytes.iter().map(|&v| v as f32).collect();
        warp_rgb(&bytes, map, scale, (w, h), &mut got, &mut got_valid);
        warp_rgb_reference(&floats, map, scale, (w, h), &mut want, &mut want_valid);
        prop_assert_eq!(bits(&got), bits(&want));
        prop_assert_eq!(&got_valid, &want_valid);
        Ok(())
    }

    proptest! {
        #[test]
        fn the_valid_plane_alone_is_the_warps(theta in -0.5f64..0.5) {
            let (w, h) = (17, 9);
            let map = PanMap::new(theta, 20.0, 8.0, 4.0);
            let src = vec![1u8; 3 * w * h];
            let (mut out, mut want) = (vec![0.0; 3 * w * h], vec![7; w * h]);
            warp_rgb(&src, &map, 1.0, (w, h), &mut out, &mut want);
            let mut got = vec![9; w * h];
            valid_into(&map, (w, h), &mut got);
            prop_assert_eq!(got, want);
        }
    }

    #[test]
    fn no_pan_warps_to_the_same_image() {
        let (w, h) = (7, 5);
        let src: Vec<u8> = (0..3 * w * h).map(|i| (i * 7 % 251) as u8).collect();
        let mut out = vec![0.0; 3 * w * h];
        let mut valid = vec![9; w * h];
        warp_rgb(
            &src,
            &PanMap::new(0.0, 20.0, 3.0, 2.0),
            2.0,
            (w, h),
            &mut out,
            &mut valid,
        );
        for (o, s) in out.iter().zip(&src) {
            assert!((o - 2.0 * *s as f32).abs() < 1e-3);
        }
        assert!(valid.iter().all(|&v| v == 1));
    }

    #[test]
    fn rounding_is_half_away_from_zero() {
        let cases = [
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.5,
            2.5,
            -2.5,
            0.49999999999999994,
            -0.49999999999999994,
            4503599627370495.5,
            4503599627370497.0,
            -0.3,
            1e300,
            -1e300,
        ];
        for v in cases {
            assert_eq!(round_half_away(v), v.round() as i64, "{v}");
        }
    }

    proptest! {
        #[test]
        fn bilinear_is_exact_on_planes(a in -3.0f32..3.0, b in -3.0f32..3.0, x in 0.0f32..9.0, y in 0.0f32..5.0) {
            // A linear ramp is reproduced exactly between the samples.
            let (w, h) = (10, 6);
            let src: Vec<f32> = (0..w * h)
                .flat_map(|i| {
                    let v = 100.0 + a * (i % w) as f32 + b * (i / w) as f32;
                    [v, v, v]
                })
                .collect();
            let got = bilinear(&src, w, x, y);
            prop_assert!((got[1] - (100.0 + a * x + b * y)).abs() < 1e-3);
        }

        #[test]
        fn rounding_matches_round(v in -5000.0f64..5000.0, k in -4000i32..4000) {
            prop_assert_eq!(round_half_away(v), v.round() as i64);
            prop_assert_eq!(round_half_away_f64(v).to_bits(), v.round().to_bits());
            // Halves and their neighbours, where rounding turns.
            let half = k as f64 + 0.5;
            for t in [half, half.next_up(), half.next_down()] {
                prop_assert_eq!(round_half_away(t), t.round() as i64);
                prop_assert_eq!(round_half_away_f64(t), t.round());
            }
        }

        #[test]
        fn the_rows_map_as_the_map_does(theta in -0.8f64..0.8, f in 20.0f64..2000.0, x in 0usize..64, y in 0usize..48) {
            let map = PanMap::new(theta, f, 31.5, 23.5);
            let rows = MapRows::new(&map, 64);
            let got = rows.at(x, rows.row(y));
            let want = map.apply(x as f64, y as f64);
            let bits = |p: Option<(f64, f64)>| p.map(|(a, b)| (a.to_bits(), b.to_bits()));
            prop_assert!(rows.pan_cols.is_some(), "a pan's map is a pan");
            prop_assert_eq!(bits(got), bits(want));
            // Any homography (a tilt too) goes the general way, as exactly.
            let mut tilted = map;
            (tilted.h[1], tilted.h[7]) = (0.01 * theta, 1e-4 * theta + 1e-6);
            let rows = MapRows::new(&tilted, 64);
            prop_assert!(rows.pan_cols.is_none());
            prop_assert_eq!(bits(rows.at(x, rows.row(y))), bits(tilted.apply(x as f64, y as f64)));
        }

        #[test]
        fn a_rows_points_are_its_map_bit_for_bit(theta in -0.8f64..0.8, w in 1usize..40, y in 0usize..48, tilt in proptest::bool::ANY) {
            let mut map = PanMap::new(theta, 30.0, 19.5, 23.5);
            if tilt {
                (map.h[1], map.h[7]) = (0.01 * theta, 1e-4 * theta + 1e-6);
            }
            let rows = MapRows::new(&map, w);
            let row = rows.row(y);
            let (mut sx, mut sy) = ([0.0; CHUNK], [0.0; CHUNK]);
            for x0 in (0..w).step_by(CHUNK) {
                let n = rows.points(x0, row, &mut sx, &mut sy);
                prop_assert_eq!(n, CHUNK.min(w - x0));
                for k in 0..n {
                    let want = map.apply((x0 + k) as f64, y as f64).unwrap_or((NOWHERE, NOWHERE));
                    prop_assert_eq!((sx[k].to_bits(), sy[k].to_bits()), (want.0.to_bits(), want.1.to_bits()));
                }
            }
            // Strided columns, as a registration samples them.
            let sampled = MapRows::over_columns(&map, (2..w).step_by(4), w);
            for x0 in (0..sampled.width()).step_by(CHUNK) {
                let n = sampled.points(x0, row, &mut sx, &mut sy);
                for k in 0..n {
                    let x = 2 + 4 * (x0 + k);
                    let want = map.apply(x as f64, y as f64).unwrap_or((NOWHERE, NOWHERE));
                    prop_assert_eq!((sx[k].to_bits(), sy[k].to_bits()), (want.0.to_bits(), want.1.to_bits()));
                }
            }
        }

        #[test]
        fn a_rows_taps_are_those_of_its_points_bit_for_bit(
            theta in -0.8f64..0.8,
            w in 1usize..40,
            h in 1usize..30,
            y in 0usize..40,
            stride in 1usize..4,
            tilt in proptest::bool::ANY,
        ) {
            // Points that leave the frame at either side, above and below
            // (y beyond the frame's rows) included.
            let mut map = PanMap::new(theta, 30.0, w as f64 / 2.0, h as f64 / 2.0);
            if tilt {
                (map.h[1], map.h[7]) = (0.01 * theta, 1e-4 * theta + 1e-6);
            }
            let rows = MapRows::over_columns(&map, (stride / 2..w).step_by(stride), w);
            let row = rows.row(y);
            let (mut sx, mut sy) = ([0.0; CHUNK], [0.0; CHUNK]);
            for x0 in (0..rows.width()).step_by(CHUNK) {
                let (got, n) = rows.taps(x0, row, (w, h));
                prop_assert_eq!(n, rows.points(x0, row, &mut sx, &mut sy));
                let want = Taps::of(&sx, &sy, (w, h));
                for k in 0..n {
                    prop_assert_eq!(got.inside[k], want.inside[k], "column {}", x0 + k);
                    if want.inside[k] {
                        prop_assert_eq!(
                            (got.base[k], got.dx[k], got.dy[k], got.fx[k].to_bits(), got.fy[k].to_bits()),
                            (want.base[k], want.dx[k], want.dy[k], want.fx[k].to_bits(), want.fy[k].to_bits()),
                            "column {}", x0 + k
                        );
                    }
                }
            }
        }

        #[test]
        fn the_warp_is_its_definition_bit_for_bit(
            vals in proptest::collection::vec(0.0f32..255.0, 3 * 19 * 11),
            theta in -0.3f64..0.3,
            scale in 0.5f32..2.0,
        ) {
            let (w, h) = (19, 11);
            let map = PanMap::new(theta, 25.0, 9.0, 5.0);
            warps_match_reference(&vals, &map, scale, (w, h))?;
        }

        #[test]
        fn the_paired_warp_is_its_definition_bit_for_bit(
            vals in proptest::collection::vec(0.0f32..255.0, 3 * 61 * 9),
            w in 9usize..61,
            theta in -0.02f64..0.02,
            scale in 0.5f32..2.0,
            tilt in proptest::bool::ANY,
        ) {
            // Small pans of wide frames: most chunks lie wholly inside
            // (blended in pairs), some at the sides partly; the last column
            // and row (a far tap that is the near one) included.
            let h = 9;
            let vals = &vals[..3 * w * h];
            let mut map = PanMap::new(theta, 200.0, w as f64 / 2.0, 4.0);
            if tilt {
                (map.h[1], map.h[7]) = (0.01 * theta, 1e-4 * theta + 1e-6);
            }
            warps_match_reference(vals, &map, scale, (w, h))?;
        }

        #[test]
        fn box3_keeps_constants_and_the_mean_range(vals in proptest::collection::vec(0.0f32..100.0, 48)) {
            let (w, h) = (8, 6);
            let mut tmp = vec![0.0; w * h];
            let mut dst = vec![0.0; w * h];
            box3(&vals, &mut tmp, &mut dst, w, h);
            let (lo, hi) = vals.iter().fold((f32::MAX, f32::MIN), |(l, u), &v| (l.min(v), u.max(v)));
            for d in &dst {
                prop_assert!(*d >= lo - 1e-3 && *d <= hi + 1e-3);
            }
            box3(&[5.0; 48], &mut tmp, &mut dst, w, h);
            prop_assert!(dst.iter().all(|&d| (d - 5.0).abs() < 1e-5));
        }

        #[test]
        fn box3_is_its_definition_bit_for_bit(vals in proptest::collection::vec(0.0f32..100.0, 1..80), w in 1usize..9) {
            let h = vals.len() / w;
            prop_assume!(h > 0);
            let (mut got, mut want) = (vals[..w * h].to_vec(), vals[..w * h].to_vec());
            let mut tmp = vec![0.0; w * h];
            box3_in_place(&mut got, &mut tmp, w, h);
            box3_reference(&mut want, &mut tmp, w, h);
            prop_assert_eq!(bits(&got), bits(&want));
        }
    }

    proptest! {
        #[test]
        fn abs_diff_box_means_are_the_box_mean_of_the_per_pixel_sums_bit_for_bit(
            px in proptest::collection::vec(any::<(u8, u8)>(), 3..150),
            scale in 0.5f32..2.0,
            w in 1usize..20,
        ) {
            let h = px.len() / 3 / w;
            prop_assume!(h > 0);
            let (a, b): (Vec<u8>, Vec<u8>) = px[..3 * w * h].iter().copied().unzip();
            let mut want: Vec<f32> = (0..w * h)
                .map(|i| (0..3).map(|k| (a[3 * i + k] as f32 - b[3 * i + k] as f32 * scale).abs()).sum())
                .collect();
            let mut tmp = vec![0.0; w * h];
            box3_reference(&mut want, &mut tmp, w, h);
            let mut got = vec![7.0; w * h];
            abs_diff_box_means(&a, &b, scale, (w, h), &mut got);
            prop_assert_eq!(bits(&got), bits(&want));
        }
    }

    #[test]
    fn median_is_the_middle_value() {
        assert_eq!(median(&mut [5.0, 1.0, 3.0]), Some(3.0));
        assert_eq!(median(&mut []), None);
    }
}
