//! Mask operations of the stream restorer, free functions over buffers.

use super::buffers::{CHUNK, MapRows, nearest_index_i32};
use super::{MoverBox, min_mover_pixels};
use crate::pipeline::geometry::PanMap;
use crate::pipeline::label;
use image::GrayImage;
use multiversion::multiversion;

/// The moving objects of a mask (255 = moving): its 8-connected regions of
/// at least [`crate::pipeline::MIN_MOVER_FRACTION`] of the frame, in raster
/// order of their first pixel.
pub fn movers_of(mask: &GrayImage) -> Vec<MoverBox> {
    let (w, h) = mask.dimensions();
    let mut labels = Vec::new();
    let min = min_mover_pixels(w, h);
    label::label(mask.as_raw(), w as usize, h as usize, &mut labels)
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

/// [`warp_nearest`] for a plane of floats.
pub fn warp_nearest_f32(src: &[f32], to_src: &PanMap, w: usize, h: usize, out: &mut [f32]) {
    assert_eq!(src.len(), w * h);
    assert_eq!(out.len(), w * h);
    warp_nearest_any(src, &MapRows::new(to_src, w), w, h, out);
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
    let mut occupied = vec![false; tw * th];
    for (y, row) in src.chunks_exact(w).enumerate() {
        let tiles = &mut occupied[(y / TILE) * tw..(y / TILE + 1) * tw];
        for (t, px) in tiles.iter_mut().zip(row.chunks(TILE)) {
            *t |= px.iter().fold(0u8, |a, &v| a | v) != 0;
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
    let blobs = label::label(mask, w, h, labels);
    for (k, b) in blobs.iter().enumerate() {
        let id = label::Regions::id(k);
        if region_any(labels, b, id, w, |i| touch[i] != 0) {
            region_for_each(labels, b, id, w, |i| mask[i] = 0);
        }
    }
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

/// The fraction of a mask's pixels that are set.
pub fn fraction_set(mask: &[u8]) -> f64 {
    if mask.is_empty() {
        return 0.0;
    }
    mask.iter().filter(|&&v| v != 0).count() as f64 / mask.len() as f64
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
                    let want = match map.apply(x as f64, y as f64) {
                        Some((sx, sy)) => {
                            let (sx, sy) = (sx.round(), sy.round());
                            if sx >= 0.0 && sy >= 0.0 && sx < w as f64 && sy < h as f64 {
                                vals[sy as usize * w + sx as usize]
                            } else {
                                0
                            }
                        }
                        None => 0,
                    };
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
                    let def = match map.apply(x as f64, y as f64) {
                        Some((sx, sy)) => {
                            let (sx, sy) = (sx.round(), sy.round());
                            if sx >= 0.0 && sy >= 0.0 && sx < w as f64 && sy < h as f64 {
                                src[sy as usize * w + sx as usize]
                            } else {
                                0
                            }
                        }
                        None => 0,
                    };
                    prop_assert_eq!(want[y * w + x], def, "pixel {} {}", x, y);
                }
            }
            prop_assert_eq!(got, want);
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
