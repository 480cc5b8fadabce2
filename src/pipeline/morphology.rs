//! Binary morphology on flat masks (0 = background, non-zero = set), 3×3
//! structuring element, separable so the inner loops stay flat.

/// One 3×3 erosion (`min`) or dilation (`max`). Pixels beyond the border are
/// ignored, so a region touching the border is not eaten from outside.
fn pass3(src: &[u8], dst: &mut [u8], tmp: &mut [u8], w: usize, h: usize, erode: bool) {
    let op = |a: u8, b: u8| if erode { a.min(b) } else { a.max(b) };
    for y in 0..h {
        let r = &src[y * w..(y + 1) * w];
        let t = &mut tmp[y * w..(y + 1) * w];
        for x in 0..w {
            let mut v = r[x];
            if x > 0 {
                v = op(v, r[x - 1]);
            }
            if x + 1 < w {
                v = op(v, r[x + 1]);
            }
            t[x] = v;
        }
    }
    for y in 0..h {
        let (up, down) = (y.saturating_sub(1), (y + 1).min(h - 1));
        for x in 0..w {
            dst[y * w + x] = op(op(tmp[up * w + x], tmp[y * w + x]), tmp[down * w + x]);
        }
    }
}

/// Erodes `mask` in place `n` times.
pub fn erode(mask: &mut [u8], w: usize, h: usize, n: u32) {
    repeat(mask, w, h, n, true);
}

/// Dilates `mask` in place `n` times.
pub fn dilate(mask: &mut [u8], w: usize, h: usize, n: u32) {
    repeat(mask, w, h, n, false);
}

fn repeat(mask: &mut [u8], w: usize, h: usize, n: u32, erode: bool) {
    if n == 0 || mask.is_empty() {
        return;
    }
    let mut tmp = vec![0u8; mask.len()];
    let mut out = vec![0u8; mask.len()];
    for _ in 0..n {
        pass3(mask, &mut out, &mut tmp, w, h, erode);
        mask.copy_from_slice(&out);
    }
}

/// Morphological opening (`n` erosions then `n` dilations): removes specks
/// and threads thinner than about 2n+1 pixels, keeps larger regions' shape.
pub fn open(mask: &mut [u8], w: usize, h: usize, n: u32) {
    erode(mask, w, h, n);
    dilate(mask, w, h, n);
}

/// Fills holes: background components that do not touch the border.
pub fn fill_holes(mask: &mut [u8], w: usize, h: usize) {
    // Flood the background from the border; what stays unreached is a hole.
    let mut reached = vec![false; mask.len()];
    let mut stack: Vec<usize> = Vec::new();
    let push = |i: usize, reached: &mut Vec<bool>, stack: &mut Vec<usize>| {
        if mask[i] == 0 && !reached[i] {
            reached[i] = true;
            stack.push(i);
        }
    };
    for x in 0..w {
        push(x, &mut reached, &mut stack);
        push((h - 1) * w + x, &mut reached, &mut stack);
    }
    for y in 0..h {
        push(y * w, &mut reached, &mut stack);
        push(y * w + w - 1, &mut reached, &mut stack);
    }
    while let Some(i) = stack.pop() {
        let (x, y) = (i % w, i / w);
        if x > 0 {
            push(i - 1, &mut reached, &mut stack);
        }
        if x + 1 < w {
            push(i + 1, &mut reached, &mut stack);
        }
        if y > 0 {
            push(i - w, &mut reached, &mut stack);
        }
        if y + 1 < h {
            push(i + w, &mut reached, &mut stack);
        }
    }
    for (m, r) in mask.iter_mut().zip(reached) {
        if *m == 0 && !r {
            *m = 1;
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

    #[test]
    fn holes_are_filled_but_bays_are_not() {
        let (w, h) = (10, 10);
        let mut m = square(w, h, 2, 2, 5);
        m[4 * w + 4] = 0; // enclosed hole
        m[2 * w + 9] = 0;
        fill_holes(&mut m, w, h);
        assert_eq!(m, square(w, h, 2, 2, 5));
    }
}
