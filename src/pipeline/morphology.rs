//! Binary morphology on flat masks (0 = background, non-zero = set), 3×3
//! structuring element, separable so the inner loops stay flat.

use super::label::Blob;
use multiversion::multiversion;

/// One 3×3 erosion (`min`) or dilation (`max`), the definition
/// [`square_pass`] is tested against. Pixels beyond the border are
/// ignored, so a region touching the border is not eaten from outside.
/// Written as whole-row slice operations so the compiler vectorises them.
/// The eight neighbours of pixel `i` of a `w`-wide frame, `i` not on its
/// border (the caller checks: no bounds are tested here).
pub fn neighbours8(i: usize, w: usize) -> [usize; 8] {
    [
        i - w - 1,
        i - w,
        i - w + 1,
        i - 1,
        i + 1,
        i + w - 1,
        i + w,
        i + w + 1,
    ]
}

#[cfg(test)]
fn pass3(src: &[u8], dst: &mut [u8], tmp: &mut [u8], w: usize, h: usize, erode: bool) {
    let op = |a: u8, b: u8| if erode { a.min(b) } else { a.max(b) };
    for (r, t) in src.chunks_exact(w).zip(tmp.chunks_exact_mut(w)) {
        t.copy_from_slice(r);
        if w > 1 {
            for (o, (&a, &b)) in t[1..w - 1].iter_mut().zip(r[..w - 2].iter().zip(&r[2..])) {
                *o = op(op(*o, a), b);
            }
            t[0] = op(r[0], r[1]);
            t[w - 1] = op(r[w - 1], r[w - 2]);
        }
    }
    for y in 0..h {
        let (up, down) = (y.saturating_sub(1), (y + 1).min(h - 1));
        let (a, b, c) = (
            &tmp[up * w..(up + 1) * w],
            &tmp[y * w..(y + 1) * w],
            &tmp[down * w..(down + 1) * w],
        );
        for (o, ((&p, &q), &r)) in dst[y * w..(y + 1) * w]
            .iter_mut()
            .zip(a.iter().zip(b).zip(c))
        {
            *o = op(op(p, q), r);
        }
    }
}

/// Erodes `mask` in place `n` times.
pub fn erode(mask: &mut [u8], w: usize, h: usize, n: u32) {
    square_pass(mask, w, h, n as usize, true);
}

/// Dilates `mask` in place `n` times.
pub fn dilate(mask: &mut [u8], w: usize, h: usize, n: u32) {
    square_pass(mask, w, h, n as usize, false);
}

/// A box `(x0, y0, x1, y1)` (inclusive) of a mask's pixels.
pub type Bounds = (usize, usize, usize, usize);

/// [`dilate`] of a mask whose set pixels all lie in `bounds` (as
/// [`set_bounds`] finds them, or any box that holds them), without the
/// pass over the mask that finds them: a chain of dilations of one mask
/// finds them once. Outside the box every pixel is zero, as it is outside
/// the set pixels' own box, so the dilation is the same. Returns the box
/// grown by `n` (cut at the frame), which holds the result's set pixels.
pub fn dilate_within(mask: &mut [u8], w: usize, h: usize, n: u32, bounds: Bounds) -> Bounds {
    let n = n as usize;
    if n > 0 && !mask.is_empty() {
        square_pass_in(mask, w, h, n, false, bounds);
    }
    let (x0, y0, x1, y1) = bounds;
    (
        x0.saturating_sub(n),
        y0.saturating_sub(n),
        (x1 + n).min(w - 1),
        (y1 + n).min(h - 1),
    )
}

/// `n` 3×3 erosions or dilations at once: n 3×3 squares add up to one
/// (2n+1)×(2n+1) square, which is separable, so two passes (a row window,
/// then a column window) replace 2n. Windows are cut at the border, as in
/// [`pass3`].
///
/// Masks are mostly empty, so the work is confined to the set pixels'
/// bounding box grown by `n` (cut at the frame): outside it every window
/// holds zeros only, and inside it the windows that the box cuts would
/// only add zeros beyond it, which change neither a dilation (a maximum
/// of bytes) nor an erosion of the box's own pixels (a window that
/// reaches beyond the grown box reaches beyond the frame, where it is cut
/// anyway). Rows of zeros are skipped in both passes.
fn square_pass(mask: &mut [u8], w: usize, h: usize, n: usize, erode: bool) {
    if n == 0 || mask.is_empty() {
        return;
    }
    // No set pixel: both operations give the empty mask it already is.
    let Some(bounds) = set_bounds(mask, w) else {
        return;
    };
    square_pass_in(mask, w, h, n, erode, bounds);
}

/// [`square_pass`] of a mask whose set pixels lie in `(x0, y0, x1, y1)`;
/// `n` > 0.
#[multiversion(targets("x86_64+avx2+fma"))]
fn square_pass_in(mask: &mut [u8], w: usize, h: usize, n: usize, erode: bool, bounds: Bounds) {
    let (x0, y0, x1, y1) = bounds;
    let (rx0, ry0) = (x0.saturating_sub(n), y0.saturating_sub(n));
    let (rx1, ry1) = ((x1 + n + 1).min(w), (y1 + n + 1).min(h));
    let (rw, rh) = (rx1 - rx0, ry1 - ry0);
    let op = |a: u8, b: u8| if erode { a.min(b) } else { a.max(b) };
    let region_row = |y: usize| (ry0 + y) * w + rx0..(ry0 + y) * w + rx1;
    // The row pass of the rows that hold a set pixel only, one after the
    // other (nothing to zero first); `slot[y]`: where row y's is in `tmp`
    // (`None`: a row of zeros, which stays one under either operation).
    let mut tmp: Vec<u8> = Vec::with_capacity(rw * rh);
    let mut slot: Vec<Option<usize>> = vec![None; rh];
    // Rows: tmp[x] = op over mask[x−n ..= x+n], by whole shifted slices.
    for (y, s) in slot.iter_mut().enumerate() {
        let row = &mask[region_row(y)];
        if !any_set(row) {
            continue;
        }
        let start = tmp.len();
        *s = Some(start);
        tmp.extend_from_slice(row);
        let out = &mut tmp[start..start + rw];
        for k in 1..=n.min(rw - 1) {
            for (o, &v) in out[k..].iter_mut().zip(&row[..rw - k]) {
                *o = op(*o, v);
            }
            for (o, &v) in out[..rw - k].iter_mut().zip(&row[k..]) {
                *o = op(*o, v);
            }
        }
    }
    // Columns: mask row y = op over tmp rows y−n ..= y+n. A dilation's rows
    // of zeros add nothing to its maxima; an erosion's window with one is
    // zero.
    for y in 0..rh {
        let out = &mut mask[region_row(y)];
        let window = &slot[y.saturating_sub(n)..(y + n + 1).min(rh)];
        let zero = if erode {
            window.iter().any(Option::is_none)
        } else {
            window.iter().all(Option::is_none)
        };
        if zero {
            out.fill(0);
            continue;
        }
        let mut rows = window.iter().flatten().map(|&s| &tmp[s..s + rw]);
        out.copy_from_slice(rows.next().expect("a row that holds a set pixel"));
        for row in rows {
            for (o, &v) in out.iter_mut().zip(row) {
                *o = op(*o, v);
            }
        }
    }
}

/// Whether any byte of `row` is non-zero (no early exit: the OR of the
/// whole row vectorises).
#[inline(always)]
fn any_set(row: &[u8]) -> bool {
    row.iter().fold(0u8, |a, &v| a | v) != 0
}

/// The bounding box `(x0, y0, x1, y1)` (inclusive) of the non-zero pixels
/// of a mask `w` wide; `None` if there are none. (Compiled for AVX2 too:
/// the rows' ORs are most of it.)
#[multiversion(targets("x86_64+avx2+fma"))]
pub fn set_bounds(mask: &[u8], w: usize) -> Option<(usize, usize, usize, usize)> {
    let mut bounds: Option<(usize, usize, usize, usize)> = None;
    for (y, row) in mask.chunks_exact(w).enumerate() {
        if !any_set(row) {
            continue;
        }
        let (first, last) = (first_set(row), last_set(row));
        bounds = Some(match bounds {
            None => (first, y, last, y),
            Some((x0, y0, x1, _)) => (x0.min(first), y0, x1.max(last), y),
        });
    }
    bounds
}

/// Chunks [`first_set`] and [`last_set`] test at once (a byte at a time,
/// the search was most of a dilation's time).
const SEARCH_CHUNK: usize = 32;

/// The index of the first non-zero byte of `row` (0 if none).
fn first_set(row: &[u8]) -> usize {
    row.chunks(SEARCH_CHUNK)
        .enumerate()
        .find(|(_, c)| any_set(c))
        .and_then(|(k, c)| Some(k * SEARCH_CHUNK + c.iter().position(|&v| v != 0)?))
        .unwrap_or(0)
}

/// The index of the last non-zero byte of `row` (0 if none).
fn last_set(row: &[u8]) -> usize {
    row.rchunks(SEARCH_CHUNK)
        .enumerate()
        .find(|(_, c)| any_set(c))
        .and_then(|(k, c)| {
            let start = row.len().saturating_sub((k + 1) * SEARCH_CHUNK);
            Some(start + c.iter().rposition(|&v| v != 0)?)
        })
        .unwrap_or(0)
}

/// Morphological opening (`n` erosions then `n` dilations): removes specks
/// and threads thinner than about 2n+1 pixels, keeps larger regions' shape.
pub fn open(mask: &mut [u8], w: usize, h: usize, n: u32) {
    erode(mask, w, h, n);
    dilate(mask, w, h, n);
}

/// Fills the holes of labelled regions: background pixels inside a region's
/// bounding box that the background outside cannot reach (4-connected).
/// Updates `mask`, `labels` and the regions' pixel counts; work is confined
/// to the bounding boxes.
pub fn fill_holes(mask: &mut [u8], labels: &mut [u32], blobs: &mut [Blob], w: usize) {
    let mut reached = Vec::new();
    let mut stack = Vec::new();
    for (k, b) in blobs.iter_mut().enumerate() {
        let id = k as u32 + 1;
        let (x0, y0) = (b.x0 as usize, b.y0 as usize);
        let (bw, bh) = ((b.x1 - b.x0 + 1) as usize, (b.y1 - b.y0 + 1) as usize);
        if bw < 3 || bh < 3 {
            continue;
        }
        reached.clear();
        reached.resize(bw * bh, false);
        let open = |lx: usize, ly: usize| labels[(y0 + ly) * w + x0 + lx] != id;
        for lx in 0..bw {
            for ly in [0, bh - 1] {
                if open(lx, ly) && !reached[ly * bw + lx] {
                    reached[ly * bw + lx] = true;
                    stack.push((lx, ly));
                }
            }
        }
        for ly in 1..bh - 1 {
            for lx in [0, bw - 1] {
                if open(lx, ly) && !reached[ly * bw + lx] {
                    reached[ly * bw + lx] = true;
                    stack.push((lx, ly));
                }
            }
        }
        while let Some((lx, ly)) = stack.pop() {
            let mut visit = |nx: usize, ny: usize| {
                if open(nx, ny) && !reached[ny * bw + nx] {
                    reached[ny * bw + nx] = true;
                    stack.push((nx, ny));
                }
            };
            if lx > 0 {
                visit(lx - 1, ly);
            }
            if lx + 1 < bw {
                visit(lx + 1, ly);
            }
            if ly > 0 {
                visit(lx, ly - 1);
            }
            if ly + 1 < bh {
                visit(lx, ly + 1);
            }
        }
        for ly in 0..bh {
            for lx in 0..bw {
                let i = (y0 + ly) * w + x0 + lx;
                // Other regions enclosed by this one keep their own label.
                if !reached[ly * bw + lx] && labels[i] == 0 {
                    labels[i] = id;
                    mask[i] = 1;
                    b.pixels += 1;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(w: usize, h: usize, x0: usize, y0: usize, side: usize) -> Vec<u8> {
        let mut m = vec![0u8; w * h];
        for y in y0..y0 + side {
            for x in x0..x0 + side {
                m[y * w + x] = 1;
            }
        }
        m
    }

    #[test]
    fn opening_removes_specks_and_keeps_blocks() {
        let (w, h) = (30, 20);
        let mut m = square(w, h, 10, 5, 8);
        m[2 * w + 2] = 1; // a speck
        m[15 * w + 25] = 1;
        let before = m.iter().filter(|&&v| v != 0).count();
        open(&mut m, w, h, 1);
        assert_eq!(m, square(w, h, 10, 5, 8));
        assert_eq!(before, 64 + 2);
    }

    #[test]
    fn dilation_grows_by_one_per_pass() {
        let (w, h) = (20, 20);
        let mut m = square(w, h, 8, 8, 2);
        dilate(&mut m, w, h, 2);
        assert_eq!(m, square(w, h, 6, 6, 6));
        erode(&mut m, w, h, 2);
        assert_eq!(m, square(w, h, 8, 8, 2));
    }

    /// `n` passes of the 3×3 square over `bits`: what the big square is
    /// held to.
    fn repeated_3x3(bits: &[u8], w: usize, h: usize, n: u32, erode: bool) -> Vec<u8> {
        let mut want = bits.to_vec();
        let (mut out, mut tmp) = (vec![0; w * h], vec![0; w * h]);
        for _ in 0..n {
            pass3(&want, &mut out, &mut tmp, w, h, erode);
            want.copy_from_slice(&out);
        }
        want
    }

    proptest::proptest! {
        /// One pass with the big square is n passes with the 3×3 one.
        #[test]
        fn square_is_repeated_3x3(
            bits in proptest::collection::vec(proptest::prop_oneof![3 => proptest::strategy::Just(0u8), 1 => proptest::strategy::Just(1u8)], 23 * 17),
            n in 1u32..5,
            erode in proptest::bool::ANY,
        ) {
            let (w, h) = (23, 17);
            let want = repeated_3x3(&bits, w, h, n, erode);
            let mut got = bits;
            square_pass(&mut got, w, h, n as usize, erode);
            proptest::prop_assert_eq!(got, want);
        }

        /// Sparse masks (the work confined to their bounding box): a few
        /// blocks anywhere, the border included, or none at all.
        #[test]
        fn sparse_masks_are_repeated_3x3_too(
            blocks in proptest::collection::vec((0usize..29, 0usize..19, 1usize..6, 1usize..6, 1u8..=255), 0..4),
            n in 1u32..6,
            erode in proptest::bool::ANY,
        ) {
            let (w, h) = (29, 19);
            let mut bits = vec![0u8; w * h];
            for (x0, y0, bw, bh, v) in blocks {
                for y in y0..(y0 + bh).min(h) {
                    for x in x0..(x0 + bw).min(w) {
                        bits[y * w + x] = v;
                    }
                }
            }
            let want = repeated_3x3(&bits, w, h, n, erode);
            let mut got = bits;
            square_pass(&mut got, w, h, n as usize, erode);
            proptest::prop_assert_eq!(got, want);
        }

        /// A dilation within a box that holds the set pixels (theirs, or a
        /// larger one) is the plain one, and the box it returns holds the
        /// result's.
        #[test]
        fn a_dilation_within_known_bounds_is_the_plain_one(
            blocks in proptest::collection::vec((0usize..29, 0usize..19, 1usize..6, 1usize..6, 1u8..=255), 1..4),
            n in 0u32..7,
            (w, h) in (1usize..29, 1usize..19),
            loose in (0usize..4, 0usize..4, 0usize..4, 0usize..4),
        ) {
            let mut bits = vec![0u8; w * h];
            for (x0, y0, bw, bh, v) in blocks {
                for y in y0.min(h - 1)..(y0 + bh).min(h) {
                    for x in x0.min(w - 1)..(x0 + bw).min(w) {
                        bits[y * w + x] = v;
                    }
                }
            }
            let (x0, y0, x1, y1) = set_bounds(&bits, w).expect("a set pixel");
            let wider = (
                x0.saturating_sub(loose.0),
                y0.saturating_sub(loose.1),
                (x1 + loose.2).min(w - 1),
                (y1 + loose.3).min(h - 1),
            );
            let mut want = bits.clone();
            dilate(&mut want, w, h, n);
            for bounds in [(x0, y0, x1, y1), wider] {
                let mut got = bits.clone();
                let grown = dilate_within(&mut got, w, h, n, bounds);
                proptest::prop_assert_eq!(&got, &want);
                let (gx0, gy0, gx1, gy1) = set_bounds(&got, w).expect("a set pixel");
                proptest::prop_assert!(grown.0 <= gx0 && grown.1 <= gy0 && grown.2 >= gx1 && grown.3 >= gy1);
                if bounds == (x0, y0, x1, y1) {
                    proptest::prop_assert_eq!(grown, (gx0, gy0, gx1, gy1));
                }
            }
        }

        #[test]
        fn the_chunked_searches_find_the_first_and_last_set_bytes(
            row in proptest::collection::vec(proptest::sample::select(vec![0u8, 0, 0, 0, 0, 0, 0, 1, 7]), 0..140),
        ) {
            proptest::prop_assert_eq!(first_set(&row), row.iter().position(|&v| v != 0).unwrap_or(0));
            proptest::prop_assert_eq!(last_set(&row), row.iter().rposition(|&v| v != 0).unwrap_or(0));
        }
    }

    #[test]
    fn holes_are_filled_but_bays_are_not() {
        let (w, h) = (10, 10);
        let mut m = square(w, h, 2, 2, 5);
        m[4 * w + 4] = 0; // enclosed hole
        m[2 * w + 4] = 0; // a bay open to the outside
        let mut labels = Vec::new();
        let mut blobs = super::super::label::label(&m, w, h, &mut labels);
        fill_holes(&mut m, &mut labels, &mut blobs, w);
        let mut want = square(w, h, 2, 2, 5);
        want[2 * w + 4] = 0;
        assert_eq!(m, want);
        assert_eq!(blobs[0].pixels, 24);
        assert_eq!(labels[4 * w + 4], 1);
    }
}
