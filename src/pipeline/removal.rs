//! Stage 8: noise removal.
//!
//! Adherent noise sits on the glass, at the same raw pixels in both frames, so
//! the regions judged noise on either image give one glass mask, valid for
//! both (noise on the rotated image is mapped back to its raw pixels through
//! M). Each frame's noise, dilated, is filled from the other registered frame
//! where that frame sees the spot clean; a per-region offset measured on a
//! ring just outside makes the fill meet its surroundings without a seam.
//! Pixels no other view covers (outside the common view, or whose twin is
//! noise too) are inpainted from their surroundings.

use super::geometry::{PanMap, Twins};
use super::label::{Blob, Regions};
use super::registration::{bilinear4, map_row};
use super::simd::{F4, truncate};
use super::to_u8;

/// The selected regions (reference coordinates) as they lie in the rotated
/// frame's own pixels: q is set where M⁻¹(q) falls in a selected region.
/// Returns the mask (0/1) and, per region, its bounding box there
/// (`[x, y, w, h]`, `None` for unselected regions or ones that fall outside).
pub fn regions_in_rotated(
    regions: &Regions,
    selected: &[bool],
    twins: &Twins,
) -> (Vec<u8>, Vec<Option<[u32; 4]>>) {
    let (labels, blobs, w, h) = (
        &regions.labels[..],
        &regions.blobs[..],
        regions.width,
        regions.height,
    );
    let Twins { map, inverse } = twins;
    let mut out = vec![0u8; w * h];
    let mut boxes = vec![None; blobs.len()];
    let (mut px, mut py) = (vec![0.0f32; w], vec![0.0f32; w]);
    for (k, b) in blobs.iter().enumerate() {
        if !selected[k] {
            continue;
        }
        // Search the image of the region's bounding box under M, with margin.
        let corners = [(b.x0, b.y0), (b.x1, b.y0), (b.x0, b.y1), (b.x1, b.y1)];
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for &(x, y) in &corners {
            let Some((mx, my)) = map.apply(x as f64, y as f64) else {
                continue;
            };
            x0 = x0.min(mx);
            y0 = y0.min(my);
            x1 = x1.max(mx);
            y1 = y1.max(my);
        }
        let xs = (x0.floor() - 1.0).max(0.0) as usize;
        let ys = (y0.floor() - 1.0).max(0.0) as usize;
        let xe = (x1.ceil() + 1.0).min(w as f64 - 1.0);
        let ye = (y1.ceil() + 1.0).min(h as f64 - 1.0);
        if xe < xs as f64 || ye < ys as f64 {
            continue;
        }
        let id = Regions::id(k);
        let mut bb = (u32::MAX, u32::MAX, 0u32, 0u32);
        let bw = xe as usize - xs + 1;
        for y in ys..=ye as usize {
            map_row(inverse, y, xs, 1, &mut px[..bw], &mut py[..bw]);
            for x in xs..=xe as usize {
                // Nearest pixel; positions behind the camera come as NaN.
                let (sx, sy) = (px[x - xs] + 0.5, py[x - xs] + 0.5);
                if sx >= 0.0
                    && sy >= 0.0
                    && sx < w as f32
                    && sy < h as f32
                    && labels[truncate(sy) as usize * w + truncate(sx) as usize] == id
                {
                    out[y * w + x] = 1;
                    bb = (
                        bb.0.min(x as u32),
                        bb.1.min(y as u32),
                        bb.2.max(x as u32),
                        bb.3.max(y as u32),
                    );
                }
            }
        }
        if bb.0 != u32::MAX {
            boxes[k] = Some([bb.0, bb.1, bb.2 - bb.0 + 1, bb.3 - bb.1 + 1]);
        }
    }
    (out, boxes)
}

/// The glass mask (0/1): reference-noise regions, plus the raw pixels that
/// rotated-noise regions came from.
pub fn glass_mask(
    regions: &Regions,
    is_reference_noise: &[bool],
    is_rotated_noise: &[bool],
    twins: &Twins,
) -> Vec<u8> {
    let (mut g, _) = regions_in_rotated(regions, is_rotated_noise, twins);
    mark_selected(&mut g, regions, is_reference_noise);
    g
}

/// The selected regions as a mask (0/1).
pub fn selected_mask(regions: &Regions, selected: &[bool]) -> Vec<u8> {
    let mut out = vec![0u8; regions.width * regions.height];
    mark_selected(&mut out, regions, selected);
    out
}

/// Sets `mask` on the pixels of the selected regions, visiting their
/// bounding boxes only.
fn mark_selected(mask: &mut [u8], regions: &Regions, selected: &[bool]) {
    let (labels, w) = (&regions.labels[..], regions.width);
    for (k, b) in regions.blobs.iter().enumerate() {
        if !selected[k] {
            continue;
        }
        let id = Regions::id(k);
        for y in b.y0 as usize..=b.y1 as usize {
            let row = y * w + b.x0 as usize..=y * w + b.x1 as usize;
            for (m, &l) in mask[row.clone()].iter_mut().zip(&labels[row]) {
                *m |= (l == id) as u8;
            }
        }
    }
}

/// How a frame's noise pixels are refilled.
#[derive(Debug)]
pub struct FillPlan<'a> {
    /// The frame to restore, interleaved RGB8 (a copy of the corrected frame).
    pub target: &'a mut [u8],
    /// The other frame, in its own coordinates.
    pub other: &'a [f32],
    /// Pixels of `other` holding data.
    pub other_valid: &'a [u8],
    /// Maps this frame's pixels to the other frame's.
    pub to_other: &'a PanMap,
    /// Brings the other frame's brightness to this one's.
    pub gain: f32,
    /// The dilated glass mask (0/1): the pixels to refill, in both frames.
    pub noise: &'a [u8],
    /// Its regions, as [`label`] gives them (both frames share them).
    pub noise_labels: &'a [u32],
    pub noise_blobs: &'a [Blob],
    /// Pixels to keep out of the offset ring (moving objects).
    pub exclude: &'a [u8],
    /// Moving objects in the other frame's pixels: never a fill source, or
    /// the fill would paste the object where it was not.
    pub other_moving: &'a [u8],
}

/// Width of the ring of clean pixels around a noise region on which the
/// fill's offset is measured.
const RING_PX: usize = 3;

/// Refills the noise pixels of `plan.target`. Returns how many pixels were
/// inpainted because no other view had them clean. Work is confined to each
/// noise component's bounding box and its ring.
pub fn fill(plan: FillPlan<'_>, w: usize, h: usize) -> usize {
    let FillPlan {
        target,
        other,
        other_valid,
        to_other,
        gain,
        noise,
        noise_labels: labels,
        noise_blobs: blobs,
        exclude,
        other_moving,
    } = plan;
    // The other frame's clean value at its position (sx, sy) for a pixel
    // of this frame, brought to this frame's brightness.
    let (xmax, ymax) = ((w - 1) as f32, (h - 1) as f32);
    let g = F4::splat(gain);
    let source = |sx: f32, sy: f32| -> Option<F4> {
        if !(sx >= 0.0 && sy >= 0.0 && sx <= xmax && sy <= ymax) {
            return None;
        }
        // In range, so truncating after +0.5 rounds to the nearest.
        let j = truncate(sy + 0.5) as usize * w + truncate(sx + 0.5) as usize;
        if noise[j] != 0 || other_valid[j] == 0 || other_moving[j] != 0 {
            return None;
        }
        let (x0, y0) = (
            (truncate(sx) as usize).min(w - 2),
            (truncate(sy) as usize).min(h - 2),
        );
        let (fx, fy) = (sx - x0 as f32, sy - y0 as f32);
        Some(bilinear4(other, 3 * (y0 * w + x0), 3 * w, fx, fy).rgb() * g)
    };
    // Positions in the other frame, a row of a window at a time.
    let (mut xs, mut ys) = (vec![0.0f32; w], vec![0.0f32; w]);
    let mut unknown = Vec::new();
    let mut inpainted = 0;
    for (k, b) in blobs.iter().enumerate() {
        let id = k as u32 + 1;
        let x0 = (b.x0 as usize).saturating_sub(RING_PX);
        let y0 = (b.y0 as usize).saturating_sub(RING_PX);
        let x1 = (b.x1 as usize + RING_PX).min(w - 1);
        let y1 = (b.y1 as usize + RING_PX).min(h - 1);
        let (bw, bh) = (x1 - x0 + 1, y1 - y0 + 1);
        // Offset between the frames just outside the region: the fill then
        // meets its surroundings at their level, without a seam.
        let (mut sum, mut n) = ([0.0f64; 3], 0u32);
        for y in y0..=y1 {
            map_row(to_other, y, x0, 1, &mut xs[..bw], &mut ys[..bw]);
            for x in x0..=x1 {
                let i = y * w + x;
                if noise[i] != 0 || exclude[i] != 0 {
                    continue;
                }
                if let Some(v) = source(xs[x - x0], ys[x - x0]) {
                    let v = v.to_array();
                    for c in 0..3 {
                        sum[c] += (target[3 * i + c] as f32 - v[c]) as f64;
                    }
                    n += 1;
                }
            }
        }
        let offset = if n < 4 {
            F4::splat(0.0)
        } else {
            let m = sum.map(|s| (s / n as f64) as f32);
            F4::load(&[m[0], m[1], m[2], 0.0])
        };
        // Fill from the other view where it is clean; inpaint the rest.
        unknown.clear();
        unknown.resize(bw * bh, 0u8);
        let mut any_unknown = false;
        let (rx0, rw) = (b.x0 as usize, (b.x1 - b.x0 + 1) as usize);
        for y in b.y0 as usize..=b.y1 as usize {
            map_row(to_other, y, rx0, 1, &mut xs[..rw], &mut ys[..rw]);
            for x in rx0..rx0 + rw {
                let i = y * w + x;
                if labels[i] != id {
                    continue;
                }
                match source(xs[x - rx0], ys[x - rx0]) {
                    Some(v) => {
                        target[3 * i..3 * i + 3].copy_from_slice(&(v + offset).to_bytes()[..3])
                    }
                    None => {
                        unknown[(y - y0) * bw + (x - x0)] = 1;
                        any_unknown = true;
                    }
                }
            }
        }
        if any_unknown {
            inpainted += inpaint_window(target, w, &mut unknown, (x0, y0, bw, bh));
        }
    }
    inpainted
}

/// Fills the pixels marked in `unknown` from their known neighbours, ring by
/// ring from the outside in (onion peel). Returns how many were filled.
pub fn inpaint(img: &mut [u8], unknown: &mut [u8], w: usize, h: usize) -> usize {
    inpaint_window(img, w, unknown, (0, 0, w, h))
}

/// [`inpaint`] inside the window `(x0, y0, ww, wh)` of an image `w` wide;
/// `unknown` covers the window only. Each ring is the unknown pixels next to
/// a known one; its values are the weighted means of their known neighbours
/// (diagonals weigh 0.7), all computed before any is written. The next ring
/// is found among the neighbours of the last, so the work is proportional to
/// the unknown area.
pub fn inpaint_window(
    img: &mut [u8],
    w: usize,
    unknown: &mut [u8],
    win: (usize, usize, usize, usize),
) -> usize {
    let (x0, y0, ww, wh) = win;
    // The eight neighbours of window pixel p inside the window, with their
    // weights; `visit` gets (neighbour, weight).
    const AROUND: [(isize, isize, f32); 8] = [
        (-1, -1, 0.7),
        (0, -1, 1.0),
        (1, -1, 0.7),
        (-1, 0, 1.0),
        (1, 0, 1.0),
        (-1, 1, 0.7),
        (0, 1, 1.0),
        (1, 1, 0.7),
    ];
    let neighbours = |p: usize, visit: &mut dyn FnMut(usize, f32)| {
        let (px, py) = ((p % ww) as isize, (p / ww) as isize);
        for &(dx, dy, wt) in &AROUND {
            let (nx, ny) = (px + dx, py + dy);
            if nx >= 0 && ny >= 0 && nx < ww as isize && ny < wh as isize {
                visit(ny as usize * ww + nx as usize, wt);
            }
        }
    };
    let mut queued = vec![false; ww * wh];
    let mut ring = Vec::new();
    for p in 0..ww * wh {
        if unknown[p] == 0 {
            continue;
        }
        let mut touches = false;
        neighbours(p, &mut |q, _| touches |= unknown[q] == 0);
        if touches {
            queued[p] = true;
            ring.push(p);
        }
    }
    let (mut values, mut next) = (Vec::new(), Vec::new());
    let mut filled = 0;
    while !ring.is_empty() {
        values.clear();
        for &p in &ring {
            let (mut acc, mut wsum) = ([0.0f32; 3], 0.0f32);
            neighbours(p, &mut |q, wt| {
                if unknown[q] == 0 {
                    let j = 3 * ((y0 + q / ww) * w + x0 + q % ww);
                    for c in 0..3 {
                        acc[c] += wt * img[j + c] as f32;
                    }
                    wsum += wt;
                }
            });
            values.push(acc.map(|a| to_u8(a / wsum)));
        }
        for (&p, rgb) in ring.iter().zip(&values) {
            let i = (y0 + p / ww) * w + x0 + p % ww;
            img[3 * i..3 * i + 3].copy_from_slice(rgb);
            unknown[p] = 0;
        }
        filled += ring.len();
        next.clear();
        for &p in &ring {
            neighbours(p, &mut |q, _| {
                if unknown[q] != 0 && !queued[q] {
                    queued[q] = true;
                    next.push(q);
                }
            });
        }
        std::mem::swap(&mut ring, &mut next);
    }
    filled
}

#[cfg(test)]
mod tests {
    use super::super::label::label;
    use super::*;
    use proptest::prelude::*;

    /// Inpainting as first written, rescanning the window for every ring:
    /// the reference for the ring walk.
    fn inpaint_by_scans(
        img: &mut [u8],
        w: usize,
        unknown: &mut [u8],
        win: (usize, usize, usize, usize),
    ) -> usize {
        let (x0, y0, ww, wh) = win;
        let mut filled = 0;
        let mut frontier: Vec<(usize, usize, [f32; 3])> = Vec::new();
        loop {
            frontier.clear();
            for wy in 0..wh {
                for wx in 0..ww {
                    if unknown[wy * ww + wx] == 0 {
                        continue;
                    }
                    let (mut acc, mut wsum) = ([0.0f32; 3], 0.0f32);
                    for dy in -1isize..=1 {
                        for dx in -1isize..=1 {
                            let (nx, ny) = (wx as isize + dx, wy as isize + dy);
                            if (dx == 0 && dy == 0)
                                || nx < 0
                                || ny < 0
                                || nx >= ww as isize
                                || ny >= wh as isize
                            {
                                continue;
                            }
                            if unknown[ny as usize * ww + nx as usize] != 0 {
                                continue;
                            }
                            let j = (y0 + ny as usize) * w + x0 + nx as usize;
                            let wt = if dx == 0 || dy == 0 { 1.0 } else { 0.7 };
                            for c in 0..3 {
                                acc[c] += wt * img[3 * j + c] as f32;
                            }
                            wsum += wt;
                        }
                    }
                    if wsum > 0.0 {
                        frontier.push((wx, wy, acc.map(|a| a / wsum)));
                    }
                }
            }
            if frontier.is_empty() {
                return filled;
            }
            for &(wx, wy, rgb) in &frontier {
                let i = (y0 + wy) * w + x0 + wx;
                img[3 * i..3 * i + 3].copy_from_slice(&rgb.map(to_u8));
                unknown[wy * ww + wx] = 0;
            }
            filled += frontier.len();
        }
    }

    proptest! {
        #[test]
        fn ring_walk_inpaints_like_window_scans(
            img in proptest::collection::vec(any::<u8>(), 3 * 14 * 9),
            holes in proptest::collection::vec(prop_oneof![2 => Just(0u8), 3 => Just(1u8)], 14 * 9),
        ) {
            let (w, h) = (14, 9);
            let (mut a, mut b) = (img.clone(), img);
            let (mut ua, mut ub) = (holes.clone(), holes);
            let na = inpaint_window(&mut a, w, &mut ua, (0, 0, w, h));
            let nb = inpaint_by_scans(&mut b, w, &mut ub, (0, 0, w, h));
            prop_assert_eq!(na, nb);
            prop_assert_eq!(a, b);
            prop_assert_eq!(ua, ub);
        }
    }

    #[test]
    fn inpaint_reproduces_a_smooth_ramp() {
        let (w, h) = (20usize, 10usize);
        let truth: Vec<u8> = (0..w * h).flat_map(|i| [(i % w) as u8 * 10; 3]).collect();
        let mut img = truth.clone();
        let mut unknown = vec![0u8; w * h];
        for y in 3..7 {
            for x in 8..12 {
                unknown[y * w + x] = 1;
                img[3 * (y * w + x)..3 * (y * w + x) + 3].fill(255);
            }
        }
        assert_eq!(inpaint(&mut img, &mut unknown, w, h), 16);
        for (a, b) in img.iter().zip(&truth) {
            assert!(a.abs_diff(*b) < 12, "{a} vs {b}");
        }
    }

    #[test]
    fn fill_takes_the_other_view_with_its_offset() {
        // The other frame sees the same linear scene through a pan map and
        // 10 levels darker; a noise square must come back at the target's
        // level, with no pixel left to inpaint.
        let (w, h) = (40usize, 20usize);
        let scene = |x: f64, y: f64| (5.0 * x + 3.0 * y) as f32;
        let map = PanMap::new((8.0f64 / 50.0).atan(), 50.0, 19.5, 9.5);
        let inverse = PanMap::new(-(8.0f64 / 50.0).atan(), 50.0, 19.5, 9.5);
        let mut target: Vec<u8> = (0..w * h)
            .flat_map(|i| [scene((i % w) as f64, (i / w) as f64) as u8; 3])
            .collect();
        let other: Vec<f32> = (0..w * h)
            .flat_map(|i| {
                let (x, y) = inverse.apply((i % w) as f64, (i / w) as f64).unwrap();
                [scene(x, y) - 10.0; 3]
            })
            .collect();
        let mut noise = vec![0u8; w * h];
        for y in 8..12 {
            for x in 10..15 {
                noise[y * w + x] = 1;
                target[3 * (y * w + x)..3 * (y * w + x) + 3].fill(255);
            }
        }
        let valid = vec![255u8; w * h];
        let none = vec![0u8; w * h];
        let mut noise_labels = Vec::new();
        let noise_blobs = label(&noise, w, h, &mut noise_labels);
        let plan = FillPlan {
            target: &mut target,
            other: &other,
            other_valid: &valid,
            to_other: &map,
            gain: 1.0,
            noise: &noise,
            noise_labels: &noise_labels,
            noise_blobs: &noise_blobs,
            exclude: &none,
            other_moving: &none,
        };
        assert_eq!(fill(plan, w, h), 0);
        for y in 8..12 {
            for x in 10..15 {
                let got = target[3 * (y * w + x)] as f32;
                let want = scene(x as f64, y as f64);
                assert!((got - want).abs() < 1.0, "({x},{y}): {got} vs {want}");
            }
        }
    }
}
