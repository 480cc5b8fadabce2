//! Mask operations of the stream restorer, free functions over buffers.

use super::buffers::{CHUNK, MapRows, nearest_index_i32};
use super::{MoverBox, min_mover_pixels};
use crate::pipeline::geometry::PanMap;
use crate::pipeline::{label, morphology};
use image::GrayImage;
use multiversion::multiversion;
use std::ops::Range;

/// The moving objects of a mask (255 = moving): its 8-connected regions of
/// at least [`crate::pipeline::MIN_MOVER_FRACTION`] of the frame, in raster
/// order of their first pixel.
pub fn movers_of(mask: &GrayImage) -> Vec<MoverBox> {
    let (w, h) = mask.dimensions();
    let mut labels = Vec::new();
    movers_in(mask.as_raw(), w as usize, h as usize, &mut labels)
}

/// [`movers_of`] a `w`×`h` mask (non-zero = moving), labelled in the
/// scratch map `labels` ([`label_scratch`]; left all zeros): a frame's
/// moving mask is labelled without a new label map zeroed first.
pub fn movers_in(mask: &[u8], w: usize, h: usize, labels: &mut Vec<u32>) -> Vec<MoverBox> {
    let blobs = label_scratch(mask, w, h, labels);
    label::clear(labels, &blobs, w);
    let min = min_mover_pixels(w as u32, h as u32);
    blobs
        .into_iter()
        .filter(|b| b.pixels >= min)
        .map(|b| MoverBox {
            bbox: b.bbox(),
            pixels: b.pixels,
        })
        .collect()
}

/// `out(q) = src(to_src(q))`, nearest pixel; 0 where `to_src(q)` leaves the
/// frame. Both masks `w`×`h`.
///
/// Masks are mostly empty, so the output is taken in blocks, and a block
/// whose source points all fall where the source holds only zeros is
/// zeroed without a lookup ([`warp_nearest_sparse`]).
pub fn warp_nearest(src: &[u8], to_src: &PanMap, w: usize, h: usize, out: &mut [u8]) {
    assert_eq!(src.len(), w * h);
    assert_eq!(out.len(), w * h);
    let map = MapRows::new(to_src, w);
    if map.is_pan() {
        warp_nearest_sparse(src, &map, w, h, out);
    } else {
        warp_nearest_any(src, &map, w, h, out);
    }
}

/// [`warp_nearest`] of a plane of floats where `wanted` holds, by chunks
/// of [`CHUNK`] columns (a chunk that holds a wanted pixel is warped
/// whole, with the same bits); 0 in the other chunks. For a plane read at
/// a few pixels only. `wanted(span)` says whether any pixel index in
/// `span` is wanted: asked of a whole row first (most rows hold none),
/// then of its chunks.
pub fn warp_nearest_f32_where(
    src: &[f32],
    to_src: &PanMap,
    (w, h): (usize, usize),
    out: &mut [f32],
    wanted: impl Fn(Range<usize>) -> bool,
) {
    assert_eq!(src.len(), w * h);
    assert_eq!(out.len(), w * h);
    let map = MapRows::new(to_src, w);
    for (y, out_row) in out.chunks_exact_mut(w).enumerate() {
        if !wanted(y * w..(y + 1) * w) {
            out_row.fill(0.0);
            continue;
        }
        for (c, out) in out_row.chunks_mut(CHUNK).enumerate() {
            let x0 = c * CHUNK;
            let first = y * w + x0;
            if wanted(first..first + out.len()) {
                nearest_span(src, &map, (w, h), y, x0, out);
            } else {
                out.fill(0.0);
            }
        }
    }
}

#[multiversion(targets("x86_64+avx2+fma"))]
fn warp_nearest_any<T: Copy + Default>(
    src: &[T],
    map: &MapRows,
    w: usize,
    h: usize,
    out: &mut [T],
) {
    for (y, out_row) in out.chunks_exact_mut(w).enumerate() {
        nearest_span(src, map, (w, h), y, 0, out_row);
    }
}

/// Columns `x0..x0 + out.len()` of row `y` of the nearest warp through
/// `map`; `x0` a multiple of [`CHUNK`].
#[inline(always)]
fn nearest_span<T: Copy + Default>(
    src: &[T],
    map: &MapRows,
    (w, h): (usize, usize),
    y: usize,
    x0: usize,
    out: &mut [T],
) {
    let row = map.row(y);
    let (mut sx, mut sy) = ([0.0; CHUNK], [0.0; CHUNK]);
    for (c, out) in out.chunks_mut(CHUNK).enumerate() {
        map.points(x0 + c * CHUNK, row, &mut sx, &mut sy);
        // The indices first, in one flat loop (it vectorises; −1 where
        // the point is outside), then the lookups.
        let mut at = [-1i32; CHUNK];
        for (i, (&sx, &sy)) in at.iter_mut().zip(sx.iter().zip(&sy)) {
            *i = nearest_index_i32(sx, sy, w, h);
        }
        for (o, &i) in out.iter_mut().zip(&at) {
            *o = if i >= 0 {
                src[i as usize]
            } else {
                T::default()
            };
        }
    }
}

/// Side of the source's occupancy tiles, pixels.
const TILE: usize = 16;
/// Output blocks of [`warp_nearest_sparse`]: rows, and columns (a multiple
/// of [`CHUNK`], so that the blocks' chunks are the whole rows' chunks).
const BLOCK_ROWS: usize = 8;
const BLOCK_COLS: usize = 8 * CHUNK;

/// [`warp_nearest_any`] through a pan's map, block by block. A pan maps
/// `(x, y)` to `sx = (h0·x + h2)/(h6·x + h8)` and
/// `sy = (h3·x + h4·y + h5)/(h6·x + h8)`: with the denominator positive
/// over a block, `sx` is monotonic in `x`, and `sy` in `y` (for each `x`)
/// and in `x` (for each `y`), so over a block both lie between their values
/// at its corners. A block whose corners' range, widened by a pixel (far
/// beyond rounding error), covers only source tiles of zeros reads only
/// zeros (or leaves the frame, 0 too): it is zeroed. Any other block is
/// warped as [`warp_nearest_any`] does, so every pixel is the same.
#[multiversion(targets("x86_64+avx2+fma"))]
fn warp_nearest_sparse(src: &[u8], map: &MapRows, w: usize, h: usize, out: &mut [u8]) {
    let (tw, th) = (w.div_ceil(TILE), h.div_ceil(TILE));
    // A band of TILE rows ORed into one row first (whole-row vector ORs),
    // then each tile's columns of it.
    let mut occupied = vec![false; tw * th];
    let mut band_or = vec![0u8; w];
    for (band, tiles) in src.chunks(TILE * w).zip(occupied.chunks_exact_mut(tw)) {
        band_or.fill(0);
        for row in band.chunks_exact(w) {
            for (o, &v) in band_or.iter_mut().zip(row) {
                *o |= v;
            }
        }
        for (t, px) in tiles.iter_mut().zip(band_or.chunks(TILE)) {
            *t = any_set(px);
        }
    }
    // The tiles a source range of pixels `lo..=hi` (clamped) touches.
    let tiles_of = |lo: f64, hi: f64, n: usize| -> Option<(usize, usize)> {
        let (lo, hi) = ((lo - 1.0).floor().max(0.0), (hi + 1.0).ceil());
        (hi >= 0.0 && lo < n as f64).then(|| (lo as usize / TILE, (hi as usize).min(n - 1) / TILE))
    };
    for by in (0..h).step_by(BLOCK_ROWS) {
        let y1 = (by + BLOCK_ROWS).min(h);
        let (top, bottom) = (map.row(by), map.row(y1 - 1));
        for bx in (0..w).step_by(BLOCK_COLS) {
            let x1 = (bx + BLOCK_COLS).min(w);
            let corners = [
                map.at(bx, top),
                map.at(x1 - 1, top),
                map.at(bx, bottom),
                map.at(x1 - 1, bottom),
            ];
            let empty = corners.iter().all(Option::is_some) && {
                let (mut sx, mut sy) = ((f64::MAX, f64::MIN), (f64::MAX, f64::MIN));
                for (px, py) in corners.into_iter().flatten() {
                    sx = (sx.0.min(px), sx.1.max(px));
                    sy = (sy.0.min(py), sy.1.max(py));
                }
                match (tiles_of(sx.0, sx.1, w), tiles_of(sy.0, sy.1, h)) {
                    (Some((tx0, tx1)), Some((ty0, ty1))) => (ty0..=ty1)
                        .all(|ty| occupied[ty * tw + tx0..=ty * tw + tx1].iter().all(|&o| !o)),
                    // Outside the frame: zeros.
                    _ => true,
                }
            };
            for y in by..y1 {
                let out = &mut out[y * w + bx..y * w + x1];
                if empty {
                    out.fill(0);
                } else {
                    nearest_span(src, map, (w, h), y, bx, out);
                }
            }
        }
    }
}

/// Clears the regions (8-connected) of `mask` that touch a set pixel of
/// `touch`; `labels` is scratch.
pub fn drop_touched_regions(
    mask: &mut [u8],
    touch: &[u8],
    labels: &mut Vec<u32>,
    w: usize,
    h: usize,
) {
    let blobs = label_scratch(mask, w, h, labels);
    for (k, b) in blobs.iter().enumerate() {
        let id = label::Regions::id(k);
        if region_any(labels, b, id, w, |i| touch[i] != 0) {
            region_for_each(labels, b, id, w, |i| mask[i] = 0);
        }
    }
    label::clear(labels, &blobs, w);
}

/// [`label::label`] into a scratch map that its users leave all zeros
/// ([`label::clear`] over the regions' boxes once done with them): a frame
/// labels several masks, and zeroing the whole `w·h` map each time cost
/// more than labelling its few small regions. A map of another size (or
/// none yet) is made anew.
pub fn label_scratch(mask: &[u8], w: usize, h: usize, labels: &mut Vec<u32>) -> Vec<label::Blob> {
    if labels.len() != w * h {
        labels.clear();
        labels.resize(w * h, 0);
    }
    label::label_cleared(mask, w, h, labels)
}

/// Whether `test` holds at a pixel of region `id` (whose bounding box is
/// `b`, as [`label::label`] gave them): every pixel of a region lies in its
/// box, so the box is all there is to look at (masks are mostly empty, and
/// their regions small).
pub fn region_any(
    labels: &[u32],
    b: &label::Blob,
    id: u32,
    w: usize,
    mut test: impl FnMut(usize) -> bool,
) -> bool {
    (b.y0 as usize..=b.y1 as usize).any(|y| {
        let row = y * w;
        (row + b.x0 as usize..=row + b.x1 as usize).any(|i| labels[i] == id && test(i))
    })
}

/// Calls `f` at each pixel of region `id` (bounding box `b`), see
/// [`region_any`].
pub fn region_for_each(
    labels: &[u32],
    b: &label::Blob,
    id: u32,
    w: usize,
    mut f: impl FnMut(usize),
) {
    for y in b.y0 as usize..=b.y1 as usize {
        let first = y * w + b.x0 as usize;
        let row = &labels[first..=y * w + b.x1 as usize];
        for (i, &l) in (first..).zip(row) {
            if l == id {
                f(i);
            }
        }
    }
}

/// Clears the outline pixels of `mask` (0/1: set, with a pixel of the
/// 3×3 around them clear) whose difference from the scene behind them
/// ([`Behind`], L1 over RGB) is under [`HALF_CONTRAST`] of the largest of
/// their neighbours' inside the outline. A drop or mud blends over the
/// scene by its opacity, which falls from 1 to 0 across its edge in about
/// a pixel, so the difference follows it; the edge is where the opacity is
/// a half, and a pixel a pixel further in is opaque: a pixel with less
/// than half its inner neighbours' difference is the soft rim outside the
/// edge. Decided against the mask as it was (no cascade); `scratch` is any
/// buffer of the mask's size.
pub fn trim_half_contrast_rim(
    mask: &mut [u8],
    frame: &[u8],
    behind: Behind<'_>,
    scratch: &mut [u8],
    (w, h): (usize, usize),
) {
    assert!(mask.len() == w * h && frame.len() == 3 * w * h && scratch.len() == w * h);
    scratch.copy_from_slice(mask);
    morphology::erode(scratch, w, h, 1);
    let contrast = |i: usize| {
        behind
            .at(i % w, i / w, w, h)
            .map(|s| l1(&frame[3 * i..3 * i + 3], &s))
    };
    // The outline of a row (set, not in the erosion), found in one flat
    // pass: the mask changes at the visited pixel only.
    let mut outline = vec![0u8; w];
    for y in 1..h.saturating_sub(1) {
        let row = y * w..(y + 1) * w;
        // Masks are mostly empty: rows without a set pixel hold no outline.
        if !any_set(&mask[row.clone()]) {
            continue;
        }
        for ((o, &m), &inner) in outline
            .iter_mut()
            .zip(&mask[row.clone()])
            .zip(&scratch[row])
        {
            *o = u8::from(m != 0) & u8::from(inner == 0);
        }
        for_each_set(&outline[1..w.saturating_sub(1).max(1)], |k| {
            let i = y * w + 1 + k;
            let Some(here) = contrast(i) else {
                return;
            };
            let inner = morphology::neighbours8(i, w)
                .into_iter()
                .filter(|&j| scratch[j] != 0)
                .filter_map(contrast)
                .fold(0.0f32, f32::max);
            if here < HALF_CONTRAST * inner {
                mask[i] = 0;
            }
        });
    }
}

/// L1 distance over RGB.
fn l1(a: &[u8], b: &[f32; 3]) -> f32 {
    (0..3).map(|c| (a[c] as f32 - b[c]).abs()).sum()
}

/// See [`trim_half_contrast_rim`]: a little over a half, as the pixel a
/// pixel further in is not always wholly opaque (a diagonal, a drop's
/// thinner rim) and the sensor's noise adds to the smaller difference.
pub const HALF_CONTRAST: f32 = 0.55;

/// The scene behind a frame's glass: the earlier frame, which saw each
/// scene point at other sensor pixels, resampled into this frame.
#[derive(Debug, Clone, Copy)]
pub struct Behind<'a> {
    /// Corrected RGB8, the same size as the frame.
    pub prev: &'a [u8],
    /// This frame's pixels to `prev`'s.
    pub to_prev: &'a PanMap,
    /// `prev`'s brightness times this matches the frame's.
    pub scale: f32,
}

impl Behind<'_> {
    /// The bilinear sample at pixel (x, y) of the frame; `None` outside.
    fn at(&self, x: usize, y: usize, w: usize, h: usize) -> Option<[f32; 3]> {
        let (sx, sy) = self.to_prev.apply(x as f64, y as f64)?;
        if !(sx >= 0.0 && sy >= 0.0 && sx <= (w - 1) as f64 && sy <= (h - 1) as f64) {
            return None;
        }
        let (x0, y0) = ((sx as usize).min(w - 2), (sy as usize).min(h - 2));
        let (fx, fy) = ((sx - x0 as f64) as f32, (sy - y0 as f64) as f32);
        let p = |xx: usize, yy: usize, c: usize| self.prev[3 * (yy * w + xx) + c] as f32;
        Some(std::array::from_fn(|c| {
            let top = p(x0, y0, c) * (1.0 - fx) + p(x0 + 1, y0, c) * fx;
            let bottom = p(x0, y0 + 1, c) * (1.0 - fx) + p(x0 + 1, y0 + 1, c) * fx;
            (top * (1.0 - fy) + bottom * fy) * self.scale
        }))
    }
}

/// Margin (L1 over RGB) by which a pixel must be nearer the drop's colour
/// than the scene's behind it to join the glass.
pub const JOIN_MARGIN_L1: f32 = 6.0;

/// Pixels the glass may grow by ([`grow_by_colour`]): the ring of a
/// drop's rim the smoothed votes miss.
pub const GROW_STEPS: u32 = 2;

/// Grows `mask` (0/1) by up to [`GROW_STEPS`] pixels where the frame's colour is
/// nearer the glass beside it than the scene behind it ([`Behind`]), by
/// [`JOIN_MARGIN_L1`] times `level`, and never where `forbid` is set (an
/// object may be there). The glass beside a pixel is its set neighbour
/// whose colour is farthest from the scene behind the pixel (the most
/// opaque): a pixel that blends the drop and the scene is the drop's where
/// its opacity is over a half. A drop's rim over a texture is missed by
/// the smoothed votes (its 3×3 mean holds the scene beside it).
pub fn grow_by_colour(
    mask: &mut [u8],
    frame: &[u8],
    behind: Behind<'_>,
    level: f32,
    forbid: &[u8],
    scratch: &mut [u8],
    (w, h): (usize, usize),
) {
    // Each step judges against the mask as it was: the pixels it adds are
    // marked 2 until it ends. Candidates are the clear pixels of the mask
    // grown by one (a vectorised pass, then a byte test a pixel).
    // A row's candidates are found in one flat pass first: a step changes
    // the mask at the visited pixel only (to 2, which no test takes for
    // glass).
    let mut candidates = vec![0u8; w];
    for _ in 0..GROW_STEPS {
        scratch.copy_from_slice(mask);
        morphology::dilate(scratch, w, h, 1);
        for y in 1..h.saturating_sub(1) {
            let row = y * w..(y + 1) * w;
            // Rows the grown mask misses hold no candidate.
            if !any_set(&scratch[row.clone()]) {
                continue;
            }
            for (c, ((&s, &m), &f)) in candidates.iter_mut().zip(
                scratch[row.clone()]
                    .iter()
                    .zip(&mask[row.clone()])
                    .zip(&forbid[row]),
            ) {
                *c = u8::from(s != 0) & u8::from(m == 0) & u8::from(f == 0);
            }
            for_each_set(&candidates[1..w.saturating_sub(1).max(1)], |k| {
                let (x, i) = (1 + k, y * w + 1 + k);
                let around = morphology::neighbours8(i, w);
                let Some(s) = behind.at(x, y, w, h) else {
                    return;
                };
                let Some(glass) = around
                    .iter()
                    .filter(|&&j| mask[j] == 1)
                    .map(|&j| &frame[3 * j..3 * j + 3])
                    .max_by(|a, b| l1(a, &s).total_cmp(&l1(b, &s)))
                else {
                    return;
                };
                let glass = [glass[0] as f32, glass[1] as f32, glass[2] as f32];
                let here = &frame[3 * i..3 * i + 3];
                if l1(here, &glass) + JOIN_MARGIN_L1 * level < l1(here, &s) {
                    mask[i] = 2;
                }
            });
        }
        for m in mask.iter_mut() {
            *m = u8::from(*m != 0);
        }
    }
}

/// Whether any byte of `row` is non-zero (the OR of the whole row, which
/// vectorises).
#[inline]
pub fn any_set(row: &[u8]) -> bool {
    row.iter().fold(0u8, |a, &v| a | v) != 0
}

/// Calls `f` with the index of each non-zero byte of `mask`, in order.
/// Masks are mostly empty: eight bytes at a time are passed by while they
/// are all zero.
#[inline]
pub fn for_each_set(mask: &[u8], mut f: impl FnMut(usize)) {
    let chunks = mask.chunks_exact(8);
    let tail = chunks.remainder();
    for (c, chunk) in chunks.enumerate() {
        if u64::from_ne_bytes(chunk.try_into().expect("8 bytes")) == 0 {
            continue;
        }
        for (k, &b) in chunk.iter().enumerate() {
            if b != 0 {
                f(8 * c + k);
            }
        }
    }
    let start = mask.len() - tail.len();
    for (k, &b) in tail.iter().enumerate() {
        if b != 0 {
            f(start + k);
        }
    }
}

/// [`for_each_set`] over a `w`-wide mask, each set byte given to `f` with
/// its index to change; rows of zeros are passed by whole first (an OR
/// that vectorises).
#[inline]
pub fn for_each_set_mut(mask: &mut [u8], w: usize, mut f: impl FnMut(usize, &mut u8)) {
    for (y, row) in mask.chunks_exact_mut(w).enumerate() {
        if !any_set(row) {
            continue;
        }
        let mut chunks = row.chunks_exact_mut(8);
        for (c, chunk) in chunks.by_ref().enumerate() {
            if u64::from_ne_bytes((&*chunk).try_into().expect("8 bytes")) == 0 {
                continue;
            }
            for (k, b) in chunk.iter_mut().enumerate() {
                if *b != 0 {
                    f(y * w + 8 * c + k, b);
                }
            }
        }
        let start = y * w + w - w % 8;
        for (k, b) in chunks.into_remainder().iter_mut().enumerate() {
            if *b != 0 {
                f(start + k, b);
            }
        }
    }
}

/// The fraction of a mask's pixels that are set.
pub fn fraction_set(mask: &[u8]) -> f64 {
    if mask.is_empty() {
        return 0.0;
    }
    // Counted in bytes by chunks of 255 (no overflow), which vectorises.
    let set: usize = mask
        .chunks(255)
        .map(|c| c.iter().map(|&v| u8::from(v != 0)).sum::<u8>() as usize)
        .sum();
    set as f64 / mask.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn movers_are_the_regions_big_enough() {
        let mut m = GrayImage::new(100, 100);
        // 10x10 = 100 pixels: an object (minimum 2 pixels at 100x100).
        for y in 20..30 {
            for x in 40..50 {
                m.put_pixel(x, y, image::Luma([255]));
            }
        }
        m.put_pixel(90, 90, image::Luma([255]));
        let movers = movers_of(&m);
        assert_eq!(
            movers,
            vec![MoverBox {
                bbox: [40, 20, 10, 10],
                pixels: 100
            }]
        );
    }

    proptest! {
        #[test]
        fn movers_in_a_scratch_map_are_movers_of_the_mask(
            bits in proptest::collection::vec(proptest::bool::weighted(0.3), 40 * 30),
            dirty in any::<bool>(),
        ) {
            let (w, h) = (40usize, 30usize);
            let mask: Vec<u8> = bits.iter().map(|&b| if b { 255 } else { 0 }).collect();
            let image = GrayImage::from_raw(w as u32, h as u32, mask.clone()).unwrap();
            let want = movers_of(&image);
            // A 0/1 mask is the same mask; a scratch map of another size is
            // made anew, one of this size is left all zeros.
            let ones: Vec<u8> = mask.iter().map(|&v| u8::from(v != 0)).collect();
            let mut labels = if dirty { vec![7; 3] } else { vec![0; w * h] };
            prop_assert_eq!(movers_in(&ones, w, h, &mut labels), want.clone());
            prop_assert!(labels.len() == w * h && labels.iter().all(|&l| l == 0));
            prop_assert_eq!(movers_in(&mask, w, h, &mut labels), want);
            prop_assert!(labels.iter().all(|&l| l == 0));
        }
    }

    /// The nearest warp's value at (x, y): the source pixel nearest the
    /// pan's map of it, zero off the frame.
    fn nearest_by_definition(
        src: &[u8],
        map: &PanMap,
        (w, h): (usize, usize),
        (x, y): (usize, usize),
    ) -> u8 {
        match map.apply(x as f64, y as f64) {
            Some((sx, sy)) => {
                let (sx, sy) = (sx.round(), sy.round());
                if sx >= 0.0 && sy >= 0.0 && sx < w as f64 && sy < h as f64 {
                    src[sy as usize * w + sx as usize]
                } else {
                    0
                }
            }
            None => 0,
        }
    }

    proptest! {
        #[test]
        fn the_nearest_warp_is_its_definition(
            vals in proptest::collection::vec(any::<u8>(), 21 * 13),
            theta in -0.4f64..0.4,
        ) {
            let (w, h) = (21, 13);
            let map = PanMap::new(theta, 18.0, 10.0, 6.0);
            let mut got = vec![9; w * h];
            warp_nearest(&vals, &map, w, h, &mut got);
            for y in 0..h {
                for x in 0..w {
                    let want = nearest_by_definition(&vals, &map, (w, h), (x, y));
                    prop_assert_eq!(got[y * w + x], want, "pixel {} {}", x, y);
                }
            }
        }

        #[test]
        fn the_block_warp_of_a_sparse_mask_is_its_definition(
            spots in proptest::collection::vec((0usize..150, 0usize..90, 1usize..12), 0..5),
            theta in -0.3f64..0.3,
            f in 60.0f64..400.0,
        ) {
            // Masks of a few blocks of set pixels, the frame not a whole
            // number of tiles or blocks, warped through pans.
            let (w, h) = (150, 90);
            let mut src = vec![0u8; w * h];
            for (x0, y0, r) in spots {
                for y in y0..(y0 + r).min(h) {
                    for x in x0..(x0 + r).min(w) {
                        src[y * w + x] = (1 + x % 250) as u8;
                    }
                }
            }
            let map = PanMap::new(theta, f, 74.5, 44.5);
            let (mut got, mut want) = (vec![9; w * h], vec![7; w * h]);
            warp_nearest(&src, &map, w, h, &mut got);
            warp_nearest_any(&src, &MapRows::new(&map, w), w, h, &mut want);
            for y in 0..h {
                for x in 0..w {
                    let def = nearest_by_definition(&src, &map, (w, h), (x, y));
                    prop_assert_eq!(want[y * w + x], def, "pixel {} {}", x, y);
                }
            }
            prop_assert_eq!(got, want);
        }

        #[test]
        fn the_fraction_set_counts_the_set_bytes(mask in proptest::collection::vec(proptest::sample::select(vec![0u8, 0, 1, 255]), 1..2000)) {
            let want = mask.iter().filter(|&&v| v != 0).count() as f64 / mask.len() as f64;
            prop_assert_eq!(fraction_set(&mask).to_bits(), want.to_bits());
        }

        #[test]
        fn the_float_warp_where_wanted_is_the_whole_ones_there(
            vals in proptest::collection::vec(0u8..=255, 21 * 13),
            wanted in proptest::collection::vec(proptest::bool::weighted(0.03), 21 * 13),
            theta in -0.4f64..0.4,
        ) {
            let (w, h) = (21, 13);
            let floats: Vec<f32> = vals.iter().map(|&v| v as f32 + 0.25).collect();
            let map = PanMap::new(theta, 18.0, 10.0, 6.0);
            let mut got = vec![9.0; w * h];
            warp_nearest_f32_where(&floats, &map, (w, h), &mut got, |span| wanted[span].contains(&true));
            for y in 0..h {
                for x in 0..w {
                    let i = y * w + x;
                    let def = nearest_by_definition(&vals, &map, (w, h), (x, y));
                    let want = if map.apply(x as f64, y as f64).is_some_and(|(sx, sy)| {
                        let (sx, sy) = (sx.round(), sy.round());
                        sx >= 0.0 && sy >= 0.0 && sx < w as f64 && sy < h as f64
                    }) { def as f32 + 0.25 } else { 0.0 };
                    if wanted[i] {
                        prop_assert_eq!(got[i].to_bits(), want.to_bits(), "pixel {} {}", x, y);
                    }
                }
            }
        }

        #[test]
        fn the_set_bytes_are_visited_in_order(
            mask in proptest::collection::vec(proptest::sample::select(vec![0u8, 0, 0, 0, 1, 2]), 0..200),
            w in 1usize..40,
        ) {
            let want: Vec<usize> = (0..mask.len()).filter(|&i| mask[i] != 0).collect();
            let mut got = Vec::new();
            for_each_set(&mask, |i| got.push(i));
            prop_assert_eq!(&got, &want);
            // Whole rows only for the `w`-wide version.
            let rows = mask.len() / w * w;
            let mut m = mask[..rows].to_vec();
            let mut got_mut = Vec::new();
            for_each_set_mut(&mut m, w, |i, b| {
                got_mut.push((i, *b));
                *b = 7;
            });
            let want_mut: Vec<(usize, u8)> = want.iter().filter(|&&i| i < rows).map(|&i| (i, mask[i])).collect();
            prop_assert_eq!(got_mut, want_mut);
            for (i, (&after, &before)) in m.iter().zip(&mask).enumerate() {
                prop_assert_eq!(after, if before != 0 { 7 } else { 0 }, "byte {}", i);
            }
        }

        #[test]
        fn the_rim_trim_and_the_growth_are_their_definitions(
            spots in proptest::collection::vec((0usize..40, 0usize..30, 1.0f64..9.0), 0..4),
            forbid_spots in proptest::collection::vec((0usize..40, 0usize..30, 1.0f64..5.0), 0..3),
            seed in any::<u64>(),
            (w, h) in (1usize..40, 1usize..30),
            theta in -0.1f64..0.1,
            level in 0.3f32..1.0,
        ) {
            // Drops of random sizes over a random texture (a brighter
            // disc in the frame), the earlier frame a noisy copy.
            let mut mask = vec![0u8; w * h];
            let mut frame: Vec<u8> = (0..3 * w * h)
                .map(|i| (seed.wrapping_mul(i as u64 + 1).rotate_left(17) % 200) as u8)
                .collect();
            let prev: Vec<u8> = frame
                .iter()
                .enumerate()
                .map(|(i, &v)| v.wrapping_add((seed >> (i % 50)) as u8 % 9))
                .collect();
            for &(cx, cy, r) in &spots {
                for i in 0..w * h {
                    let (x, y) = ((i % w) as f64, (i / w) as f64);
                    let d = ((x - cx as f64).powi(2) + (y - cy as f64).powi(2)).sqrt();
                    if d <= r {
                        mask[i] = 1;
                    }
                    if d <= r + 1.5 {
                        for v in &mut frame[3 * i..3 * i + 3] {
                            *v = v.saturating_add(60);
                        }
                    }
                }
            }
            let mut forbid = vec![0u8; w * h];
            for &(cx, cy, r) in &forbid_spots {
                for (i, f) in forbid.iter_mut().enumerate() {
                    let (x, y) = ((i % w) as f64, (i / w) as f64);
                    *f |= u8::from((x - cx as f64).powi(2) + (y - cy as f64).powi(2) <= r * r);
                }
            }
            let map = PanMap::new(theta, 30.0, w as f64 / 2.0, h as f64 / 2.0);
            let behind = Behind { prev: &prev, to_prev: &map, scale: 1.1 };
            let mut scratch = vec![0u8; w * h];
            let (mut got, mut want) = (mask.clone(), mask.clone());
            trim_half_contrast_rim(&mut got, &frame, behind, &mut scratch, (w, h));
            trim_by_definition(&mut want, &frame, behind, (w, h));
            prop_assert_eq!(&got, &want);
            grow_by_colour(&mut got, &frame, behind, level, &forbid, &mut scratch, (w, h));
            grow_by_definition(&mut want, &frame, behind, level, &forbid, (w, h));
            prop_assert_eq!(&got, &want);
        }

        #[test]
        fn warping_by_no_pan_is_the_identity(bits in proptest::collection::vec(any::<bool>(), 24 * 16)) {
            let src: Vec<u8> = bits.iter().map(|&b| if b { 255 } else { 0 }).collect();
            let map = PanMap::new(0.0, 30.0, 11.5, 7.5);
            let mut out = vec![7; src.len()];
            warp_nearest(&src, &map, 24, 16, &mut out);
            prop_assert_eq!(out, src);
        }
    }

    proptest! {
        #[test]
        fn dropping_touched_regions_is_its_definition(
            mask in proptest::collection::vec(0u8..=1, 17 * 11),
            touch in proptest::collection::vec(proptest::bool::weighted(0.05), 17 * 11),
        ) {
            let (w, h) = (17, 11);
            let touch: Vec<u8> = touch.iter().map(|&t| u8::from(t)).collect();
            let mut labels = Vec::new();
            let mut got = mask.clone();
            drop_touched_regions(&mut got, &touch, &mut labels, w, h);
            // The scratch map is left all zeros for the next labelling.
            prop_assert!(labels.iter().all(|&l| l == 0));
            // Per pixel: cleared when any pixel of its region is touched.
            let blobs = label::label(&mask, w, h, &mut labels);
            let mut touched = vec![false; blobs.len() + 1];
            for (&l, &t) in labels.iter().zip(&touch) {
                touched[l as usize] |= l != 0 && t != 0;
            }
            for i in 0..w * h {
                let want = if touched[labels[i] as usize] { 0 } else { mask[i] };
                prop_assert_eq!(got[i], want, "pixel {}", i);
            }
        }
    }

    /// A disc of radius `r` about (cx, cy) in a `w`-wide mask of `n` pixels.
    /// [`trim_half_contrast_rim`] a pixel at a time, as first written.
    fn trim_by_definition(
        mask: &mut [u8],
        frame: &[u8],
        behind: Behind<'_>,
        (w, h): (usize, usize),
    ) {
        let mut inner = mask.to_vec();
        crate::pipeline::morphology::erode(&mut inner, w, h, 1);
        let contrast = |i: usize| {
            behind
                .at(i % w, i / w, w, h)
                .map(|s| l1(&frame[3 * i..3 * i + 3], &s))
        };
        for y in 1..h.saturating_sub(1) {
            for x in 1..w - 1 {
                let i = y * w + x;
                if mask[i] == 0 || inner[i] != 0 {
                    continue;
                }
                let Some(here) = contrast(i) else {
                    continue;
                };
                let most = morphology::neighbours8(i, w)
                    .into_iter()
                    .filter(|&j| inner[j] != 0)
                    .filter_map(contrast)
                    .fold(0.0f32, f32::max);
                if here < HALF_CONTRAST * most {
                    mask[i] = 0;
                }
            }
        }
    }

    /// [`grow_by_colour`] a pixel at a time, as first written.
    fn grow_by_definition(
        mask: &mut [u8],
        frame: &[u8],
        behind: Behind<'_>,
        level: f32,
        forbid: &[u8],
        (w, h): (usize, usize),
    ) {
        for _ in 0..GROW_STEPS {
            let mut grown = mask.to_vec();
            crate::pipeline::morphology::dilate(&mut grown, w, h, 1);
            for y in 1..h.saturating_sub(1) {
                for x in 1..w - 1 {
                    let i = y * w + x;
                    if grown[i] == 0 || mask[i] != 0 || forbid[i] != 0 {
                        continue;
                    }
                    let Some(s) = behind.at(x, y, w, h) else {
                        continue;
                    };
                    let Some(glass) = morphology::neighbours8(i, w)
                        .iter()
                        .filter(|&&j| mask[j] == 1)
                        .map(|&j| &frame[3 * j..3 * j + 3])
                        .max_by(|a, b| l1(a, &s).total_cmp(&l1(b, &s)))
                    else {
                        continue;
                    };
                    let glass = [glass[0] as f32, glass[1] as f32, glass[2] as f32];
                    let here = &frame[3 * i..3 * i + 3];
                    if l1(here, &glass) + JOIN_MARGIN_L1 * level < l1(here, &s) {
                        mask[i] = 2;
                    }
                }
            }
            for m in mask.iter_mut() {
                *m = u8::from(*m != 0);
            }
        }
    }

    fn disc(w: usize, n: usize, (cx, cy): (f64, f64), r: f64) -> Vec<u8> {
        (0..n)
            .map(|i| {
                let (x, y) = ((i % w) as f64 - cx, (i / w) as f64 - cy);
                u8::from(x * x + y * y <= r * r)
            })
            .collect()
    }

    #[test]
    fn the_rim_under_half_the_inner_contrast_is_trimmed() {
        let (w, h) = (30usize, 30usize);
        let drop = disc(w, w * h, (15.0, 15.0), 6.0);
        let mut grown = drop.clone();
        morphology::dilate(&mut grown, w, h, 1);
        let mut scratch = vec![0u8; w * h];
        let scene = vec![100u8; 3 * w * h];
        let map = PanMap::new(0.0, 50.0, 14.5, 14.5);
        let behind = Behind {
            prev: &scene,
            to_prev: &map,
            scale: 1.0,
        };
        // A dark drop on a plain scene; the ring around it blends a little
        // of it (0.3, under a half), or much (0.6).
        for (ring, kept) in [(0.3f32, false), (0.6, true)] {
            let frame: Vec<u8> = (0..3 * w * h)
                .map(|k| {
                    let a = if drop[k / 3] != 0 {
                        1.0
                    } else if grown[k / 3] != 0 {
                        ring
                    } else {
                        0.0
                    };
                    (100.0 - 80.0 * a).round() as u8
                })
                .collect();
            let mut mask = grown.clone();
            trim_half_contrast_rim(&mut mask, &frame, behind, &mut scratch, (w, h));
            assert_eq!(mask, if kept { grown.clone() } else { drop.clone() });
            // Only the outline goes: the inside, plain scene seen through
            // the drop at one pixel, stays.
            let mut frame = frame;
            frame[3 * (15 * w + 15)..3 * (15 * w + 15) + 3].fill(100);
            let mut mask = drop.clone();
            trim_half_contrast_rim(&mut mask, &frame, behind, &mut scratch, (w, h));
            assert_eq!(mask, drop);
        }
    }

    /// A 40×40 textured scene (a checker of 2 px), a uniform drop's colour
    /// blended over it by `alpha(i)`; the scene as the identity map's
    /// earlier frame.
    fn blended(alpha: impl Fn(usize) -> f32) -> (Vec<u8>, Vec<u8>) {
        let w = 40usize;
        let scene: Vec<u8> = (0..w * w)
            .flat_map(|i| {
                let v = if ((i % w) / 2 + (i / w) / 2) % 2 == 0 {
                    60
                } else {
                    190
                };
                [v, v, v + 10]
            })
            .collect();
        let drop = [120.0f32, 110.0, 40.0];
        let frame = scene
            .iter()
            .enumerate()
            .map(|(k, &s)| {
                let a = alpha(k / 3);
                ((1.0 - a) * s as f32 + a * drop[k % 3]).round() as u8
            })
            .collect();
        (frame, scene)
    }

    #[test]
    fn a_drop_s_rim_over_texture_joins_where_it_is_over_half_opaque() {
        let (w, h) = (40usize, 40usize);
        let drop = disc(w, w * h, (20.0, 20.0), 8.0);
        let mut around = drop.clone();
        morphology::dilate(&mut around, w, h, 1);
        let mut outer = around.clone();
        morphology::dilate(&mut outer, w, h, 1);
        // Opaque on the disc, 0.7 on the ring round it, 0.3 on the next.
        let alpha = |i: usize| match (drop[i], around[i], outer[i]) {
            (1, _, _) => 1.0,
            (_, 1, _) => 0.7,
            (_, _, 1) => 0.3,
            _ => 0.0,
        };
        let (frame, scene) = blended(alpha);
        let map = PanMap::new(0.0, 50.0, 19.5, 19.5);
        let behind = Behind {
            prev: &scene,
            to_prev: &map,
            scale: 1.0,
        };
        // Found to its opaque edge: the ring joins, not the next.
        let mut found = drop.clone();
        let mut scratch = vec![0u8; w * h];
        let none = vec![0u8; w * h];
        grow_by_colour(&mut found, &frame, behind, 1.0, &none, &mut scratch, (w, h));
        assert_eq!(found, around, "the disc and its ring over a half, no more");
        // Never onto what may be an object.
        let mut found = drop.clone();
        grow_by_colour(
            &mut found,
            &frame,
            behind,
            1.0,
            &around,
            &mut scratch,
            (w, h),
        );
        assert_eq!(found, drop);
    }

    #[test]
    fn touched_regions_go_whole_and_the_others_stay() {
        let (w, h) = (10, 4);
        let mut mask = vec![0u8; w * h];
        // Two regions: columns 0-2 and 6-8 of rows 1-2.
        for y in 1..3 {
            for x in (0..3).chain(6..9) {
                mask[y * w + x] = 1;
            }
        }
        let mut touch = vec![0u8; w * h];
        touch[2 * w + 8] = 1;
        let mut labels = Vec::new();
        let before = mask.clone();
        drop_touched_regions(&mut mask, &touch, &mut labels, w, h);
        for i in 0..w * h {
            let right = i % w >= 5;
            assert_eq!(mask[i], if right { 0 } else { before[i] }, "pixel {i}");
        }
    }
}
