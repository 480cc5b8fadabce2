//! Fills of the glass noise from the other position's last frame (step 5 of
//! [`super::models::Models::restore`]), free functions over flat buffers.
//!
//! The source is the other position's last frame, not its model: one
//! resampling, sharp (the model is blurred by every registration), and a
//! cubic one ([`cubic`]): a bilinear sample blurs the texture it falls in.

use super::buffers::{CHUNK, MapRows, inside};
use super::masks::{any_set, for_each_set};
use crate::pipeline::geometry::PanMap;

/// A fill source is at least this far from the glass, pixels: a drop's
/// soft rim, beyond the mask, is no source. (Wider, the fills that would
/// have come from clean scene are inpainted instead: guesses, worse.)
pub const SOURCE_MARGIN_PX: u32 = 1;

/// The view fills are taken from.
pub struct View<'a> {
    /// The other position's last frame, corrected RGB8.
    pub last: &'a [u8],
    /// Its brightness times this is the frame's.
    pub scale: f32,
    /// The frame's pixels to the view's.
    pub to_view: &'a PanMap,
    /// 1 where the view's pixel is no source: on or near its glass.
    pub unusable: &'a [u8],
    /// 1 where the view saw a moving object.
    pub moving: &'a [u8],
}

/// The glass is filled from the view this far around, pixels: a drop's
/// soft rim reaches beyond the mask, and the view's pixels there are
/// right. Inpainting, a guess, stays within the pipeline's
/// [`crate::pipeline::FILL_DILATION_PX`].
pub const FILL_RING_PX: u32 = 5;

/// What became of the pixels to fill.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FillCounts {
    /// Taken from the view.
    pub filled: usize,
    /// No view covers them: marked for inpainting.
    pub unknown: usize,
    /// Kept as the camera saw them: the view saw a moving object at that
    /// scene point, so the frame may be seeing it too.
    pub kept: usize,
}

/// Fills the pixels of `to_fill` (1) in `restored` (RGB8, `w`×`h`) from
/// `view`; pixels no usable view pixel covers are set in `unknown` (which
/// is otherwise left as it is).
pub fn fill_from_view(
    restored: &mut [u8],
    to_fill: &[u8],
    view: &View<'_>,
    (w, h): (usize, usize),
    unknown: &mut [u8],
) -> FillCounts {
    let mut counts = FillCounts::default();
    // The map's per-column terms once, its per-row ones once a row: the
    // same points as `apply`'s.
    let map = MapRows::new(view.to_view, w);
    // A pan's source x is its column's alone (`MapRows::at`): the cubic's
    // x taps too, once a column.
    let column_taps: Option<Vec<CubicTaps>> = map.is_pan().then(|| {
        let row0 = map.row(0);
        (0..w)
            .map(|x| CubicTaps::of(map.at(x, row0).map_or(0.0, |(sx, _)| sx as f32)))
            .collect()
    });
    // Rows without a pixel to fill (most) are passed by whole, then chunks
    // of CHUNK columns without one; a chunk's source points at once (its
    // divisions vectorise), the same as `at`'s (NOWHERE where it is None,
    // which is outside the frame).
    let (mut sxs, mut sys) = ([0.0; CHUNK], [0.0; CHUNK]);
    for (y, mask_row) in to_fill.chunks_exact(w).enumerate() {
        if !any_set(mask_row) {
            continue;
        }
        let row = map.row(y);
        for (c, chunk) in mask_row.chunks(CHUNK).enumerate() {
            if !any_set(chunk) {
                continue;
            }
            let x0 = c * CHUNK;
            map.points(x0, row, &mut sxs, &mut sys);
            for (k, &m) in chunk.iter().enumerate() {
                if m == 0 {
                    continue;
                }
                let (x, i) = (x0 + k, y * w + x0 + k);
                let (sx, sy) = (sxs[k], sys[k]);
                if inside(sx, sy, (w, h)).is_none() {
                    unknown[i] = 1;
                    counts.unknown += 1;
                    continue;
                }
                let s = round_index(sy) * w + round_index(sx);
                if view.moving[s] != 0 {
                    counts.kept += 1;
                    continue;
                }
                if view.unusable[s] != 0 {
                    unknown[i] = 1;
                    counts.unknown += 1;
                    continue;
                }
                let x_taps = match &column_taps {
                    Some(taps) => taps[x],
                    None => CubicTaps::of(sx as f32),
                };
                let rgb = cubic_with(view.last, (w, h), x_taps, CubicTaps::of(sy as f32));
                for (o, v) in restored[3 * i..3 * i + 3].iter_mut().zip(rgb) {
                    *o = crate::pipeline::to_u8(v * view.scale);
                }
                counts.filled += 1;
            }
        }
    }
    counts
}

/// `v.round() as usize` for a `v` in `0.0..2^52`, without the call into
/// libm that `f64::round` is: `v − ⌊v⌋` is exact there, and rounding half
/// away from zero rounds a positive value up from a fraction of a half.
#[inline(always)]
fn round_index(v: f64) -> usize {
    let down = v as usize;
    down + usize::from(v - down as f64 >= 0.5)
}

/// The indices of `mask`'s nonzero bytes, in order. The masks are mostly
/// zero: eight bytes at a time are skipped while they are all zero.
#[cfg(test)]
fn set_indices(mask: &[u8]) -> impl Iterator<Item = usize> + '_ {
    mask.chunks(8).enumerate().flat_map(|(c, chunk)| {
        let zero = chunk.len() == 8 && u64::from_ne_bytes(chunk.try_into().unwrap()) == 0;
        let from = if zero { chunk.len() } else { 0 };
        chunk[from..]
            .iter()
            .enumerate()
            .filter(|&(_, &b)| b != 0)
            .map(move |(k, _)| 8 * c + from + k)
    })
}

/// Over-relaxation of [`inpaint_harmonic`]'s sweeps: between 1 (plain
/// Gauss–Seidel) and 2 (diverges); near 2 converges fastest on holes tens
/// of pixels across.
const RELAXATION: f32 = 1.8;
/// [`inpaint_harmonic`] stops once no value moved more than this in a sweep,
/// levels: far below the 8-bit quantisation.
const CONVERGED_LEVELS: f32 = 0.02;
/// Sweeps at most: a hole 100 px across converges in a few hundred.
const MAX_SWEEPS: usize = 2000;

/// A hole pixel of [`inpaint_harmonic`]: the slots of its neighbours in
/// the hole, the sum of those outside it (fixed), how many it has and
/// its reciprocal.
struct Hole {
    others: [u32; 4],
    known_sum: Rgb0,
    count: f32,
    recip: f32,
}

/// An RGB value and a fourth lane held at +0: the three channels' sums,
/// means and steps, each the same operations, go as one four-lane vector
/// (the fourth lane's are +0 throughout: sums and means of +0, which no
/// step moves).
type Rgb0 = [f32; 4];

impl Hole {
    /// `sum / count`, per lane. A count of 1, 2 or 4 has an exact
    /// reciprocal, so the product is the quotient bit for bit, a shorter
    /// step of the sweep's chain of dependent operations; 3 (at the
    /// frame's edge) divides.
    #[inline(always)]
    fn mean(&self, sum: Rgb0) -> Rgb0 {
        if self.count == 3.0 {
            sum.map(|s| s / 3.0)
        } else {
            sum.map(|s| s * self.recip)
        }
    }
}

/// Fills the pixels marked in `unknown` (1; cleared) of `img` (RGB8, `w`×`h`)
/// with the smoothest surface that meets the known pixels around them: each
/// value the mean of its four neighbours (Laplace's equation, the known
/// pixels its boundary; at the frame's edge, the neighbours in the frame).
/// With nothing known about what is hidden, this is the fill least far from
/// the unseen scene on the whole: it interpolates between all sides of the
/// hole, where growing rings in from the nearest side (the onion peel, the
/// starting point here) smears one side's texture across the hole as
/// streaks. A linear ramp is recovered exactly. Returns how many were
/// filled.
pub fn inpaint_harmonic(img: &mut [u8], unknown: &mut [u8], w: usize, h: usize) -> usize {
    if w == 0 {
        return 0;
    }
    // Rows without a hole (most) are passed by whole.
    let mut holes: Vec<usize> = Vec::new();
    for (y, row) in unknown[..w * h].chunks_exact(w).enumerate() {
        if any_set(row) {
            for_each_set(row, |x| holes.push(y * w + x));
        }
    }
    if holes.is_empty() {
        return 0;
    }
    inpaint_around(img, unknown, &holes, w, h);
    // Per hole pixel: its in-frame neighbours, each another hole pixel
    // (its slot) or a known value (summed apart, fixed). A hole with fewer
    // than four hole neighbours points the rest at a slot past the holes
    // that holds zeros: adding +0 leaves a sum as it is (no sum is −0: the
    // known sum starts at +0), so every sweep is one flat loop.
    //
    // The slots are in red-black order: the holes on even squares of the
    // checkerboard (x + y even) first, then the odd ones. A pixel's four
    // neighbours are all of the other colour, so each colour's half-sweep
    // has no value depending on another updated in it: the updates
    // overlap in the CPU instead of waiting on each other, and the
    // over-relaxation converges as fast as in raster order (the 5-point
    // Laplacian is consistently ordered both ways).
    let zeros = holes.len() as u32;
    let red = |i: usize| (i % w + i / w) % 2 == 0;
    let order: Vec<usize> = (0..holes.len())
        .filter(|&slot| red(holes[slot]))
        .chain((0..holes.len()).filter(|&slot| !red(holes[slot])))
        .collect();
    let reds = holes.iter().filter(|&&i| red(i)).count();
    let mut coloured_slot = vec![0u32; holes.len()];
    for (coloured, &slot) in order.iter().enumerate() {
        coloured_slot[slot] = coloured as u32;
    }
    let mut neighbours: Vec<Hole> = Vec::with_capacity(holes.len());
    for &slot in &order {
        let i = holes[slot];
        let (x, y) = (i % w, i / w);
        let mut hole = Hole {
            others: [zeros; 4],
            known_sum: [0.0; 4],
            count: 0.0,
            recip: 0.0,
        };
        let mut n_unknown = 0;
        let around = [
            (x > 0).then(|| i - 1),
            (x + 1 < w).then(|| i + 1),
            (y > 0).then(|| i - w),
            (y + 1 < h).then(|| i + w),
        ];
        for j in around.into_iter().flatten() {
            hole.count += 1.0;
            // `holes` is sorted: the row's neighbours are next to `slot`
            // if they are holes, the column's are searched on their side.
            let found = match j {
                _ if j + 1 == i => (slot > 0 && holes[slot - 1] == j)
                    .then(|| slot - 1)
                    .ok_or(()),
                _ if j == i + 1 => holes
                    .get(slot + 1)
                    .filter(|&&n| n == j)
                    .map(|_| slot + 1)
                    .ok_or(()),
                _ if j < i => holes[..slot].binary_search(&j).map_err(|_| ()),
                _ => holes[slot + 1..]
                    .binary_search(&j)
                    .map(|k| slot + 1 + k)
                    .map_err(|_| ()),
            };
            match found {
                Ok(slot) => {
                    hole.others[n_unknown] = coloured_slot[slot];
                    n_unknown += 1;
                }
                Err(_) => {
                    for (c, v) in hole.known_sum.iter_mut().zip(&img[3 * j..3 * j + 3]) {
                        *c += *v as f32;
                    }
                }
            }
        }
        hole.recip = 1.0 / hole.count;
        neighbours.push(hole);
    }
    let mut values: Vec<Rgb0> = order
        .iter()
        .map(|&slot| {
            let i = holes[slot];
            [
                img[3 * i] as f32,
                img[3 * i + 1] as f32,
                img[3 * i + 2] as f32,
                0.0,
            ]
        })
        .chain([[0.0; 4]])
        .collect();
    for _ in 0..MAX_SWEEPS {
        // Whether any value moved by the threshold or more: the same test
        // as the largest step's, without `f32::max`'s NaN handling in the
        // inner loop (the values are finite: means of finite values).
        let mut moving = false;
        for colour in [0..reds, reds..holes.len()] {
            for slot in colour {
                let hole = &neighbours[slot];
                let mut sum = hole.known_sum;
                for &o in &hole.others {
                    let v = values[o as usize];
                    for c in 0..4 {
                        sum[c] += v[c];
                    }
                }
                let mean = hole.mean(sum);
                let v = &mut values[slot];
                let mut moved = false;
                for c in 0..4 {
                    let step = RELAXATION * (mean[c] - v[c]);
                    v[c] += step;
                    moved |= step.abs() >= CONVERGED_LEVELS;
                }
                moving |= moved;
            }
        }
        if !moving {
            break;
        }
    }
    for (&slot, v) in order.iter().zip(&values) {
        let i = holes[slot];
        for (o, &c) in img[3 * i..3 * i + 3].iter_mut().zip(&v[..3]) {
            *o = crate::pipeline::to_u8(c);
        }
    }
    holes.len()
}

/// [`crate::pipeline::removal::inpaint`] of the holes (`holes`: the set
/// pixels of `unknown`, in order; cleared), band by band: a band is a run
/// of rows that hold holes, with no hole in the row before or after it, so
/// no hole of one band touches one of another (the rings of each are its
/// own). Each band is inpainted over its bounding box grown by a pixel,
/// which holds every neighbour in the frame of its holes: the rings, their
/// order and their values are those of the whole frame's, without a pass
/// over it.
fn inpaint_around(img: &mut [u8], unknown: &mut [u8], holes: &[usize], w: usize, h: usize) {
    let mut rest = holes;
    while let Some(&first) = rest.first() {
        // The band ends where a row without holes follows its last one.
        let mut end = 1;
        while end < rest.len() && rest[end] / w <= rest[end - 1] / w + 1 {
            end += 1;
        }
        let (band, later) = rest.split_at(end);
        rest = later;
        let last = band[band.len() - 1];
        let (x_lo, x_hi) = band.iter().fold((w, 0), |(lo, hi), &i| {
            let x = i % w;
            (lo.min(x), hi.max(x))
        });
        let (x0, y0) = (x_lo.saturating_sub(1), (first / w).saturating_sub(1));
        let (x1, y1) = ((x_hi + 2).min(w), (last / w + 2).min(h));
        let (ww, wh) = (x1 - x0, y1 - y0);
        let mut window = vec![0u8; ww * wh];
        for &i in band {
            window[(i / w - y0) * ww + i % w - x0] = 1;
        }
        crate::pipeline::removal::inpaint_window(img, w, &mut window, (x0, y0, ww, wh));
        for &i in band {
            unknown[i] = window[(i / w - y0) * ww + i % w - x0];
        }
    }
}

/// Keys' cubic convolution weights (a = -1/2) of the taps at offsets -1,
/// 0, 1 and 2 from a sample at fraction `t` (0..1) past tap 0. They sum to
/// 1 and reproduce any quadratic exactly.
fn cubic_weights(t: f32) -> [f32; 4] {
    let near = |d: f32| (1.5 * d - 2.5) * d * d + 1.0;
    let far = |d: f32| ((-0.5 * d + 2.5) * d - 4.0) * d + 2.0;
    [far(1.0 + t), near(t), near(1.0 - t), far(2.0 - t)]
}

/// The cubic RGB sample of `src` (RGB8, `w`×`h`) at `(x, y)` inside the
/// frame, taps beyond its edge clamped to it. A fill is the view resampled
/// once: a bilinear sample averages the texture it falls between (the
/// frame saw it sharp), the cubic one keeps it to within its curvature.
#[cfg(test)]
pub fn cubic(src: &[u8], size: (usize, usize), x: f32, y: f32) -> [f32; 3] {
    cubic_with(src, size, CubicTaps::of(x), CubicTaps::of(y))
}

/// One axis of a [`cubic`] sample: its first tap (the pixel before the
/// sample's) and the taps' weights.
#[derive(Debug, Clone, Copy)]
struct CubicTaps {
    first: isize,
    weights: [f32; 4],
}

impl CubicTaps {
    /// The taps of a sample at `v` along the axis.
    #[inline(always)]
    fn of(v: f32) -> CubicTaps {
        let v0 = v.floor();
        CubicTaps {
            first: v0 as isize - 1,
            weights: cubic_weights(v - v0),
        }
    }
}

/// [`cubic`] of the taps along x and y.
#[inline(always)]
fn cubic_with(
    src: &[u8],
    (w, h): (usize, usize),
    x_taps: CubicTaps,
    y_taps: CubicTaps,
) -> [f32; 3] {
    let (wx, wy) = (x_taps.weights, y_taps.weights);
    let (x0, y0) = (x_taps.first, y_taps.first);
    let mut out = [0f32; 3];
    if x0 >= 0 && y0 >= 0 && x0 + 3 < w as isize && y0 + 3 < h as isize {
        // All taps in the frame (nearly every sample): no clamping, each
        // row of taps one slice; the same sums in the same order.
        let (x0, y0) = (x0 as usize, y0 as usize);
        for (dy, &ky) in wy.iter().enumerate() {
            let taps = &src[3 * ((y0 + dy) * w + x0)..][..12];
            for (px, &kx) in taps.chunks_exact(3).zip(&wx) {
                for (o, &v) in out.iter_mut().zip(px) {
                    *o += ky * kx * f32::from(v);
                }
            }
        }
        return out;
    }
    for (dy, &ky) in wy.iter().enumerate() {
        let yy = (y0 + dy as isize).clamp(0, h as isize - 1) as usize;
        for (dx, &kx) in wx.iter().enumerate() {
            let xx = (x0 + dx as isize).clamp(0, w as isize - 1) as usize;
            let p = 3 * (yy * w + xx);
            for (o, &v) in out.iter_mut().zip(&src[p..p + 3]) {
                *o += ky * kx * f32::from(v);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::geometry::principal_point;

    /// A smooth colour ramp of the ray's azimuth, seen at pan `theta`.
    fn ramp(w: usize, h: usize, f: f64, theta: f64) -> Vec<u8> {
        let (cx, _) = principal_point(w as u32, h as u32);
        (0..w * h)
            .flat_map(|i| {
                let az = ((i % w) as f64 - cx) / f;
                let az = az.atan() - theta;
                let v = 100.0 + 300.0 * az + 0.5 * (i / w) as f64;
                [v as u8, (v * 0.7) as u8, (220.0 - v) as u8]
            })
            .collect()
    }

    /// [`fill_from_view`] of `frame` (`w` wide) from `last`, `theta` away
    /// (radians, focal length `f`) and `scale` brighter, with the view's
    /// glass `unusable` and its moving objects `moving`: the counts and the
    /// pixels left to inpaint.
    fn fill_with(
        frame: &mut [u8],
        to_fill: &[u8],
        (last, scale, theta): (&[u8], f32, f64),
        (unusable, moving): (&[u8], &[u8]),
        (w, f): (usize, f64),
    ) -> (FillCounts, Vec<u8>) {
        let h = to_fill.len() / w;
        let (cx, cy) = principal_point(w as u32, h as u32);
        let view = View {
            last,
            scale,
            to_view: &PanMap::new(theta, f, cx, cy),
            unusable,
            moving,
        };
        let mut unknown = vec![0u8; w * h];
        let counts = fill_from_view(frame, to_fill, &view, (w, h), &mut unknown);
        (counts, unknown)
    }

    proptest::proptest! {
        #[test]
        fn the_inpainting_around_the_holes_is_the_whole_frame_s(
            spots in proptest::collection::vec((0usize..30, 0usize..20, 1usize..6), 0..4),
            seed in proptest::prelude::any::<u64>(),
            (w, h) in (1usize..30, 1usize..20),
        ) {
            let img: Vec<u8> = (0..3 * w * h)
                .map(|i| (seed.wrapping_mul(2 * i as u64 + 1) >> 29) as u8)
                .collect();
            let mut unknown = vec![0u8; w * h];
            for (x0, y0, r) in spots {
                for y in y0.min(h)..(y0 + r).min(h) {
                    for x in x0.min(w)..(x0 + r).min(w) {
                        unknown[y * w + x] = 1;
                    }
                }
            }
            let holes: Vec<usize> = set_indices(&unknown).collect();
            let (mut got, mut want) = (img.clone(), img);
            let (mut got_unknown, mut want_unknown) = (unknown.clone(), unknown);
            inpaint_around(&mut got, &mut got_unknown, &holes, w, h);
            crate::pipeline::removal::inpaint(&mut want, &mut want_unknown, w, h);
            proptest::prop_assert_eq!(got, want);
            proptest::prop_assert_eq!(got_unknown, want_unknown);
        }
    }

    /// [`fill_from_view`] by its plain definition: every set pixel in
    /// raster order, the map applied and the view sampled at it.
    fn fill_by_definition(
        restored: &mut [u8],
        to_fill: &[u8],
        view: &View<'_>,
        (w, h): (usize, usize),
        unknown: &mut [u8],
    ) -> FillCounts {
        let mut counts = FillCounts::default();
        for i in (0..w * h).filter(|&i| to_fill[i] != 0) {
            let source = view
                .to_view
                .apply((i % w) as f64, (i / w) as f64)
                .filter(|&(sx, sy)| {
                    sx >= 0.0 && sy >= 0.0 && sx <= (w - 1) as f64 && sy <= (h - 1) as f64
                });
            let Some((sx, sy)) = source else {
                unknown[i] = 1;
                counts.unknown += 1;
                continue;
            };
            let s = sy.round() as usize * w + sx.round() as usize;
            if view.moving[s] != 0 {
                counts.kept += 1;
            } else if view.unusable[s] != 0 {
                unknown[i] = 1;
                counts.unknown += 1;
            } else {
                let rgb = cubic_clamped(view.last, (w, h), sx as f32, sy as f32);
                for (o, v) in restored[3 * i..3 * i + 3].iter_mut().zip(rgb) {
                    *o = crate::pipeline::to_u8(v * view.scale);
                }
                counts.filled += 1;
            }
        }
        counts
    }

    proptest::proptest! {
        #[test]
        fn the_fill_is_its_plain_definition_bit_for_bit(
            (w, h) in (1usize..40, 1usize..25),
            seed in proptest::prelude::any::<u64>(),
            theta in -0.3f64..0.3,
            scale in 0.5f32..2.0,
        ) {
            let mut next = {
                let mut s = seed | 1;
                move || {
                    s ^= s << 13;
                    s ^= s >> 7;
                    s ^= s << 17;
                    s
                }
            };
            let frame: Vec<u8> = (0..3 * w * h).map(|_| next() as u8).collect();
            let last: Vec<u8> = (0..3 * w * h).map(|_| next() as u8).collect();
            let mut bits = |one_in: u64| -> Vec<u8> {
                (0..w * h).map(|_| u8::from(next() % one_in == 0)).collect()
            };
            let (to_fill, unusable, moving) = (bits(2), bits(5), bits(7));
            let (cx, cy) = principal_point(w as u32, h as u32);
            let map = PanMap::new(theta, 30.0, cx, cy);
            let view = View { last: &last, scale, to_view: &map, unusable: &unusable, moving: &moving };
            let (mut got, mut want) = (frame.clone(), frame);
            let (mut got_unknown, mut want_unknown) = (vec![0u8; w * h], vec![0u8; w * h]);
            let got_counts = fill_from_view(&mut got, &to_fill, &view, (w, h), &mut got_unknown);
            let want_counts =
                fill_by_definition(&mut want, &to_fill, &view, (w, h), &mut want_unknown);
            proptest::prop_assert_eq!(got_counts, want_counts);
            proptest::prop_assert_eq!(got, want);
            proptest::prop_assert_eq!(got_unknown, want_unknown);
        }
    }

    #[test]
    fn an_index_rounds_as_f64_round_does() {
        let below_half = 0.5f64.next_down();
        let mut values = vec![
            0.0,
            below_half,
            0.5,
            1.5,
            2.5,
            1279.5,
            1279.0 + below_half,
            719.49,
        ];
        values.extend((0..20_000).map(|k| k as f64 * 0.0637 + 1e-9 * (k % 7) as f64));
        values.extend(
            (0..2000)
                .map(|k| k as f64 + 0.5)
                .flat_map(|v| [v.next_down(), v, v.next_up()]),
        );
        for v in values {
            assert_eq!(round_index(v), v.round() as usize, "{v:e}");
        }
    }

    #[test]
    fn set_indices_are_the_nonzero_bytes_in_order() {
        // Runs of zeros longer than a chunk, set bytes at chunk edges and
        // a tail shorter than a chunk.
        let mut mask = vec![0u8; 45];
        for i in [0, 7, 8, 15, 23, 24, 40, 44] {
            mask[i] = 1 + i as u8;
        }
        let want: Vec<usize> = (0..mask.len()).filter(|&i| mask[i] != 0).collect();
        assert_eq!(set_indices(&mask).collect::<Vec<_>>(), want);
        assert_eq!(set_indices(&[0u8; 3]).count(), 0);
        assert_eq!(set_indices(&[]).count(), 0);
    }

    #[test]
    fn a_drop_is_filled_from_a_shifted_view_within_three_levels() {
        let (w, h, f) = (80usize, 60usize, 200.0);
        let theta = 3f64.to_radians();
        let clean = ramp(w, h, f, 0.0);
        // The other view, darker by half.
        let other: Vec<u8> = ramp(w, h, f, theta)
            .iter()
            .map(|&v| (v as f32 * 0.5).round() as u8)
            .collect();
        let mut frame = clean.clone();
        let mut to_fill = vec![0u8; w * h];
        for y in 20..30 {
            for x in 30..42 {
                to_fill[y * w + x] = 1;
                frame[3 * (y * w + x)..3 * (y * w + x) + 3].copy_from_slice(&[250, 250, 250]);
            }
        }
        let none = vec![0u8; w * h];
        let (counts, unknown) = fill_with(
            &mut frame,
            &to_fill,
            (&other, 2.0, theta),
            (&none, &none),
            (w, f),
        );
        assert_eq!(counts.filled, 120);
        assert!(unknown.iter().all(|&u| u == 0));
        for (i, (a, b)) in frame.iter().zip(&clean).enumerate() {
            // The ramp is quantised, then halved and doubled: a level or so each time.
            assert!(
                (*a as i16 - *b as i16).abs() <= 3,
                "pixel {}: {a} vs {b}",
                i / 3
            );
        }
    }

    #[test]
    fn the_cubic_sample_is_the_pixel_on_it_and_any_quadratic_between() {
        let (w, h) = (9usize, 7usize);
        // A quadratic in x and y (per channel), within 0..255.
        let q = |x: f32, y: f32, c: usize| {
            40.0 + 2.0 * x * x + 3.0 * y + x * y + 10.0 * c as f32 - y * y
        };
        let mut src = vec![0u8; 3 * w * h];
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    src[3 * (y * w + x) + c] = q(x as f32, y as f32, c) as u8;
                }
            }
        }
        assert!((0..w * h).all(|i| {
            let rgb = cubic(&src, (w, h), (i % w) as f32, (i / w) as f32);
            (0..3).all(|c| rgb[c] == f32::from(src[3 * i + c]))
        }));
        // Two taps from every edge, the quadratic exactly (its values are
        // whole numbers at the pixels, so the frame holds it unquantised).
        for &(x, y) in &[(2.5f32, 2.5f32), (3.25, 2.75), (4.9, 3.1), (5.0, 4.5)] {
            let rgb = cubic(&src, (w, h), x, y);
            for (c, v) in rgb.into_iter().enumerate() {
                assert!(
                    (v - q(x, y, c)).abs() < 1e-3,
                    "({x}, {y}) {c}: {v} vs {}",
                    q(x, y, c)
                );
            }
        }
        assert!((cubic_weights(0.3).iter().sum::<f32>() - 1.0).abs() < 1e-6);
        // A fraction past the edge clamps to it instead of reading past it.
        let edge = cubic(&src, (w, h), 0.0, (h - 1) as f32);
        assert_eq!(edge[0], f32::from(src[3 * (h - 1) * w]));
    }

    /// [`cubic`] by its definition: every tap clamped to the frame.
    fn cubic_clamped(src: &[u8], (w, h): (usize, usize), x: f32, y: f32) -> [f32; 3] {
        let (x0, y0) = (x.floor(), y.floor());
        let (wx, wy) = (cubic_weights(x - x0), cubic_weights(y - y0));
        let mut out = [0f32; 3];
        for (dy, &ky) in wy.iter().enumerate() {
            let yy = (y0 as isize - 1 + dy as isize).clamp(0, h as isize - 1) as usize;
            for (dx, &kx) in wx.iter().enumerate() {
                let xx = (x0 as isize - 1 + dx as isize).clamp(0, w as isize - 1) as usize;
                for (c, o) in out.iter_mut().enumerate() {
                    *o += ky * kx * f32::from(src[3 * (yy * w + xx) + c]);
                }
            }
        }
        out
    }

    proptest::proptest! {
        #[test]
        fn the_cubic_sample_is_its_clamped_definition_bit_for_bit(
            src in proptest::collection::vec(proptest::prelude::any::<u8>(), 3 * 11 * 7),
            points in proptest::collection::vec((0.0f32..=10.0, 0.0f32..=6.0), 1..40),
        ) {
            for (x, y) in points {
                let (got, want) = (cubic(&src, (11, 7), x, y), cubic_clamped(&src, (11, 7), x, y));
                proptest::prop_assert_eq!(got.map(f32::to_bits), want.map(f32::to_bits), "({}, {})", x, y);
            }
        }
    }

    #[test]
    fn a_mover_in_the_view_keeps_the_pixel_and_no_source_marks_it_unknown() {
        let (w, h, f) = (40usize, 30usize, 100.0);
        // A pan of 10 px to the left: pixel x sees what the view shows at
        // about x − 10, so the frame's first columns have no source.
        let theta = -(10.0f64 / f).atan();
        let other = vec![90u8; 3 * w * h];
        let mut frame = vec![200u8; 3 * w * h];
        let mut to_fill = vec![0u8; w * h];
        let row = 15 * w;
        let (near_edge, middle, beside, on_glass) = (row + 2, row + 20, row + 30, row + 35);
        for i in [near_edge, middle, beside, on_glass] {
            to_fill[i] = 1;
        }
        // The view's object at the source of `beside`, its glass at that
        // of `on_glass`.
        let (mut moving, mut glass) = (vec![0u8; w * h], vec![0u8; w * h]);
        for dx in -1..=1 {
            moving[(row as isize + 20 + dx) as usize] = 1;
            glass[(row as isize + 25 + dx) as usize] = 1;
        }
        let (counts, unknown) = fill_with(
            &mut frame,
            &to_fill,
            (&other, 1.0, theta),
            (&glass, &moving),
            (w, f),
        );
        assert_eq!(
            counts,
            FillCounts {
                filled: 1,
                unknown: 2,
                kept: 1
            }
        );
        assert_eq!(unknown[near_edge], 1);
        assert_eq!(unknown[on_glass], 1);
        assert_eq!(unknown.iter().filter(|&&u| u != 0).count(), 2);
        assert_eq!(&frame[3 * middle..3 * middle + 3], &[90, 90, 90]);
        assert_eq!(&frame[3 * beside..3 * beside + 3], &[200, 200, 200]);
        assert_eq!(&frame[3 * on_glass..3 * on_glass + 3], &[200, 200, 200]);
    }

    /// `inpaint_harmonic` of `truth` (RGB8, `w` wide) with the pixels
    /// `hole` picks whitened out: the largest error, levels, after checking
    /// every hole pixel was counted, cleared and no other pixel touched.
    fn harmonic_error(truth: &[u8], w: usize, hole: impl Fn(usize, usize) -> bool) -> u8 {
        let h = truth.len() / 3 / w;
        let mut img = truth.to_vec();
        let mut unknown = vec![0u8; w * h];
        for i in (0..w * h).filter(|&i| hole(i % w, i / w)) {
            unknown[i] = 1;
            img[3 * i..3 * i + 3].fill(255);
        }
        let holes = unknown.iter().filter(|&&u| u != 0).count();
        assert!(holes > 0);
        assert_eq!(inpaint_harmonic(&mut img, &mut unknown, w, h), holes);
        assert!(unknown.iter().all(|&u| u == 0));
        for i in (0..w * h).filter(|&i| !hole(i % w, i / w)) {
            assert_eq!(img[3 * i..3 * i + 3], truth[3 * i..3 * i + 3]);
        }
        img.iter()
            .zip(truth)
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap()
    }

    /// The harmonic fill by its plain definition: Gauss–Seidel sweeps in
    /// raster order, from zero, in f64, until no value moves by 1e-7.
    fn plain_gauss_seidel(img: &mut [u8], unknown: &[u8], w: usize, h: usize) {
        let mut values: Vec<[f64; 3]> = (0..w * h)
            .map(|i| {
                [0, 1, 2].map(|c| {
                    if unknown[i] != 0 {
                        0.0
                    } else {
                        img[3 * i + c] as f64
                    }
                })
            })
            .collect();
        loop {
            let mut largest = 0f64;
            for i in (0..w * h).filter(|&i| unknown[i] != 0) {
                let (x, y) = (i % w, i / w);
                let around = [
                    (x > 0).then(|| i - 1),
                    (x + 1 < w).then(|| i + 1),
                    (y > 0).then(|| i - w),
                    (y + 1 < h).then(|| i + w),
                ];
                let around: Vec<usize> = around.into_iter().flatten().collect();
                let mut means = [0f64; 3];
                for &j in &around {
                    for (m, v) in means.iter_mut().zip(values[j]) {
                        *m += v / around.len() as f64;
                    }
                }
                for (v, m) in values[i].iter_mut().zip(means) {
                    largest = largest.max((m - *v).abs());
                    *v = m;
                }
            }
            if largest < 1e-7 {
                break;
            }
        }
        for (i, v) in values.iter().enumerate() {
            for c in 0..3 {
                img[3 * i + c] = v[c].round() as u8;
            }
        }
    }

    #[test]
    fn the_fill_is_the_plain_gauss_seidel_solution_on_a_random_hole() {
        // A textured frame (random levels) and a hole of random discs, some
        // over the frame's edge: the fill is the plain solution's, to the
        // 8-bit rounding.
        let (w, h) = (90usize, 70usize);
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        let mut next = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        let truth: Vec<u8> = (0..3 * w * h).map(|_| (next() % 256) as u8).collect();
        let discs: Vec<(f32, f32, f32)> = (0..6)
            .map(|_| {
                let (x, y) = ((next() % w as u64) as f32, (next() % h as u64) as f32);
                (x, y, 3.0 + (next() % 14) as f32)
            })
            .collect();
        let hole = |x: usize, y: usize| {
            discs
                .iter()
                .any(|&(cx, cy, r)| (x as f32 - cx).powi(2) + (y as f32 - cy).powi(2) <= r * r)
        };
        let unknown: Vec<u8> = (0..w * h).map(|i| u8::from(hole(i % w, i / w))).collect();
        let mut plain = truth.clone();
        plain_gauss_seidel(&mut plain, &unknown, w, h);
        let mut img = truth.clone();
        let mut cleared = unknown.clone();
        inpaint_harmonic(&mut img, &mut cleared, w, h);
        let off = img
            .iter()
            .zip(&plain)
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap();
        let wrong = img.iter().zip(&plain).filter(|(a, b)| a != b).count();
        eprintln!(
            "off by {off} at most, {wrong} of {} values",
            3 * unknown.iter().filter(|&&u| u != 0).count()
        );
        assert!(off <= 1, "off by {off}");
    }

    #[test]
    fn a_hole_in_a_tilted_ramp_is_filled_with_the_ramp() {
        // A plane is harmonic: the fill is the plane, up to rounding.
        let (w, h) = (60usize, 50usize);
        let plane: Vec<u8> = (0..w * h)
            .flat_map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                let v = 20.0 + 2.5 * x + 1.5 * y;
                [v, 200.0 - 1.2 * x, 30.0 + 3.0 * y].map(|c| c.round() as u8)
            })
            .collect();
        let disc = |x: usize, y: usize| {
            (x as f32 - 30.0).powi(2) + (y as f32 - 25.0).powi(2) <= 15.0f32.powi(2)
        };
        assert!(harmonic_error(&plane, w, disc) <= 1);
        // The onion peel, for comparison, grows the nearest ring inwards
        // and is off by several levels in the middle.
        let mut img = plane.clone();
        let mut unknown: Vec<u8> = (0..w * h).map(|i| u8::from(disc(i % w, i / w))).collect();
        crate::pipeline::removal::inpaint(&mut img, &mut unknown, w, h);
        let onion = img
            .iter()
            .zip(&plane)
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap();
        assert!(onion > 3, "onion peel off by {onion}");
    }

    #[test]
    fn a_hole_at_the_frame_edge_is_filled_from_the_sides_it_has() {
        // A ramp along the edge, a hole cut into the edge: the frame's
        // border holds no value, and the fill follows the ramp there too.
        let (w, h) = (40usize, 60usize);
        let ramp: Vec<u8> = (0..w * h)
            .flat_map(|i| [(10 + 3 * (i / w)) as u8, 90, (200 - 2 * (i / w)) as u8])
            .collect();
        assert!(harmonic_error(&ramp, w, |x, y| x < 12 && (20..42).contains(&y)) <= 1);
    }

    #[test]
    fn a_hole_between_two_flat_regions_is_filled_between_them() {
        // Sky (200) above, foliage (40) below, the hole across the line:
        // no value outside the two, each row between them, darker downwards.
        let (w, h) = (40usize, 40usize);
        let two: Vec<u8> = (0..w * h)
            .flat_map(|i| [if i / w < 20 { 200 } else { 40 }; 3])
            .collect();
        let mut img = two.clone();
        let mut unknown = vec![0u8; w * h];
        for y in 10..30 {
            for x in 10..30 {
                unknown[y * w + x] = 1;
            }
        }
        inpaint_harmonic(&mut img, &mut unknown, w, h);
        let at = |x: usize, y: usize| img[3 * (y * w + x)];
        for y in 10..29 {
            assert!(at(20, y) >= at(20, y + 1), "row {y}: {}", at(20, y));
            assert!((40..=200).contains(&at(20, y)));
        }
        // Symmetric about the line: the middle rows straddle the mean.
        assert!(at(20, 19) > 120 && at(20, 20) < 120);
        assert!((at(20, 19) as i16 + at(20, 20) as i16 - 240).abs() <= 2);
    }
}
