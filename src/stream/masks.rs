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
pub fn warp_nearest(src: &[u8], to_src: &PanMap, w: usize, h: usize, out: &mut [u8]) {
    warp_nearest_any(src, to_src, w, h, out);
}

/// [`warp_nearest`] for a plane of floats.
pub fn warp_nearest_f32(src: &[f32], to_src: &PanMap, w: usize, h: usize, out: &mut [f32]) {
    warp_nearest_any(src, to_src, w, h, out);
}

#[multiversion(targets("x86_64+avx2+fma"))]
fn warp_nearest_any<T: Copy + Default>(
    src: &[T],
    to_src: &PanMap,
    w: usize,
    h: usize,
    out: &mut [T],
) {
    assert_eq!(src.len(), w * h);
    assert_eq!(out.len(), w * h);
    let map = MapRows::new(to_src, w);
    let (mut sx, mut sy) = ([0.0; CHUNK], [0.0; CHUNK]);
    for (y, out_row) in out.chunks_exact_mut(w).enumerate() {
        let row = map.row(y);
        for (c, out) in out_row.chunks_mut(CHUNK).enumerate() {
            map.points(c * CHUNK, row, &mut sx, &mut sy);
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
    let mut touched = vec![false; blobs.len() + 1];
    for (&l, &t) in labels.iter().zip(touch) {
        if l != 0 && t != 0 {
            touched[l as usize] = true;
        }
    }
    for (m, &l) in mask.iter_mut().zip(labels.iter()) {
        if touched[l as usize] {
            *m = 0;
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
        fn warping_by_no_pan_is_the_identity(bits in proptest::collection::vec(any::<bool>(), 24 * 16)) {
            let src: Vec<u8> = bits.iter().map(|&b| if b { 255 } else { 0 }).collect();
            let map = PanMap::new(0.0, 30.0, 11.5, 7.5);
            let mut out = vec![7; src.len()];
            warp_nearest(&src, &map, 24, 16, &mut out);
            prop_assert_eq!(out, src);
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
