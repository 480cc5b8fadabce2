//! Quality metrics against ground truth: mask overlap and PSNR, free
//! functions over images and masks (255 = set, anything else = clear).

use image::{GrayImage, RgbImage};

/// Peak signal-to-noise ratio reported for identical images, dB.
pub const PSNR_IDENTICAL_DB: f64 = 100.0;

/// Pixel counts of a predicted mask against a true one.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MaskCounts {
    pub true_positive: u64,
    pub false_positive: u64,
    pub false_negative: u64,
}

impl MaskCounts {
    /// Counts over the pixels where `within` is set (all pixels when `None`).
    /// Masks of different sizes compare over their common top-left part.
    pub fn compare(
        predicted: &GrayImage,
        truth: &GrayImage,
        within: Option<&GrayImage>,
    ) -> MaskCounts {
        let mut c = MaskCounts::default();
        let (w, h) = (
            predicted.width().min(truth.width()),
            predicted.height().min(truth.height()),
        );
        for y in 0..h {
            for x in 0..w {
                if within.is_some_and(|m| m.get_pixel_checked(x, y).is_none_or(|p| p[0] != 255)) {
                    continue;
                }
                let p = predicted.get_pixel(x, y)[0] == 255;
                let t = truth.get_pixel(x, y)[0] == 255;
                match (p, t) {
                    (true, true) => c.true_positive += 1,
                    (true, false) => c.false_positive += 1,
                    (false, true) => c.false_negative += 1,
                    (false, false) => {}
                }
            }
        }
        c
    }

    /// Intersection over union; `None` when both masks are empty.
    pub fn iou(&self) -> Option<f64> {
        ratio(
            self.true_positive,
            self.true_positive + self.false_positive + self.false_negative,
        )
    }

    /// Of the predicted pixels, the fraction that are true; `None` when
    /// nothing was predicted.
    pub fn precision(&self) -> Option<f64> {
        ratio(self.true_positive, self.true_positive + self.false_positive)
    }

    /// Of the true pixels, the fraction predicted; `None` when there are none.
    pub fn recall(&self) -> Option<f64> {
        ratio(self.true_positive, self.true_positive + self.false_negative)
    }
}

impl std::ops::Add for MaskCounts {
    type Output = MaskCounts;
    fn add(self, o: MaskCounts) -> MaskCounts {
        MaskCounts {
            true_positive: self.true_positive + o.true_positive,
            false_positive: self.false_positive + o.false_positive,
            false_negative: self.false_negative + o.false_negative,
        }
    }
}

fn ratio(num: u64, den: u64) -> Option<f64> {
    (den > 0).then(|| num as f64 / den as f64)
}

/// Sum of squared errors over some pixels, to pool PSNR over several
/// images.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SquaredError {
    pub sum: f64,
    /// Number of channel samples.
    pub samples: u64,
}

impl SquaredError {
    /// Squared error of `image` against `truth` over the pixels where `mask`
    /// is set.
    pub fn over_mask(image: &RgbImage, truth: &RgbImage, mask: &GrayImage) -> SquaredError {
        let mut e = SquaredError::default();
        let (w, h) = (
            image.width().min(truth.width()).min(mask.width()),
            image.height().min(truth.height()).min(mask.height()),
        );
        for y in 0..h {
            for x in 0..w {
                if mask.get_pixel(x, y)[0] != 255 {
                    continue;
                }
                let (a, b) = (image.get_pixel(x, y), truth.get_pixel(x, y));
                for k in 0..3 {
                    let d = a[k] as f64 - b[k] as f64;
                    e.sum += d * d;
                }
                e.samples += 3;
            }
        }
        e
    }

    /// PSNR for 8-bit samples, dB; `None` without samples, capped at
    /// [`PSNR_IDENTICAL_DB`].
    pub fn psnr(&self) -> Option<f64> {
        if self.samples == 0 {
            return None;
        }
        let mse = self.sum / self.samples as f64;
        if mse <= 0.0 {
            return Some(PSNR_IDENTICAL_DB);
        }
        Some((10.0 * (255.0f64 * 255.0 / mse).log10()).min(PSNR_IDENTICAL_DB))
    }
}

impl std::ops::Add for SquaredError {
    type Output = SquaredError;
    fn add(self, o: SquaredError) -> SquaredError {
        SquaredError {
            sum: self.sum + o.sum,
            samples: self.samples + o.samples,
        }
    }
}

/// PSNR of `image` against `truth` over the pixels of `mask`, dB.
pub fn psnr_masked(image: &RgbImage, truth: &RgbImage, mask: &GrayImage) -> Option<f64> {
    SquaredError::over_mask(image, truth, mask).psnr()
}

/// A pixel is wrong where a channel is off the truth by more than this many
/// levels: far beyond sensor noise and resampling, a visibly different thing.
pub const WRONG_LEVELS: i16 = 40;

/// People smaller than this in a frame (pixels) are not scored for erasure:
/// a sliver at the frame's edge would make a fraction of a few pixels.
pub const MIN_PERSON_PIXELS: u64 = 50;

/// What a restoration did to some pixels that the input (`before`) showed
/// right: how many of them the output (`after`) shows wrong.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MadeWrong {
    /// Pixels considered.
    pub pixels: u64,
    /// Of those, the ones `before` showed within [`WRONG_LEVELS`] of the truth.
    pub shown_right: u64,
    /// Of those, the ones `after` shows more than [`WRONG_LEVELS`] off.
    pub made_wrong: u64,
}

impl MadeWrong {
    /// Counts over the pixels where `within` is set.
    pub fn count(
        before: &RgbImage,
        after: &RgbImage,
        truth: &RgbImage,
        within: &GrayImage,
    ) -> MadeWrong {
        let wrong = |a: &image::Rgb<u8>, b: &image::Rgb<u8>| {
            (0..3).any(|k| (a[k] as i16 - b[k] as i16).abs() > WRONG_LEVELS)
        };
        let mut c = MadeWrong::default();
        for (((b, a), t), m) in before
            .pixels()
            .zip(after.pixels())
            .zip(truth.pixels())
            .zip(within.pixels())
        {
            if m[0] != 255 {
                continue;
            }
            c.pixels += 1;
            if !wrong(b, t) {
                c.shown_right += 1;
                if wrong(a, t) {
                    c.made_wrong += 1;
                }
            }
        }
        c
    }

    /// Harm: of the pixels shown right, the fraction made wrong.
    pub fn rate(&self) -> Option<f64> {
        ratio(self.made_wrong, self.shown_right)
    }

    /// Erasure: of all the pixels, the fraction made wrong; `None` below
    /// [`MIN_PERSON_PIXELS`].
    pub fn fraction_erased(&self) -> Option<f64> {
        (self.pixels >= MIN_PERSON_PIXELS).then(|| self.made_wrong as f64 / self.pixels as f64)
    }
}

/// The complement of a mask.
pub fn not(a: &GrayImage) -> GrayImage {
    zip(a, a, |x, _| !x)
}

/// Number of set pixels.
pub fn count(mask: &GrayImage) -> u64 {
    mask.as_raw().iter().filter(|&&p| p == 255).count() as u64
}

/// Pixel-wise AND of two masks of the same size.
pub fn and(a: &GrayImage, b: &GrayImage) -> GrayImage {
    zip(a, b, |x, y| x && y)
}

/// Pixel-wise OR of two masks of the same size.
pub fn or(a: &GrayImage, b: &GrayImage) -> GrayImage {
    zip(a, b, |x, y| x || y)
}

/// `a` where `b` is clear.
pub fn and_not(a: &GrayImage, b: &GrayImage) -> GrayImage {
    zip(a, b, |x, y| x && !y)
}

fn zip(a: &GrayImage, b: &GrayImage, op: impl Fn(bool, bool) -> bool) -> GrayImage {
    let (w, h) = (a.width().min(b.width()), a.height().min(b.height()));
    GrayImage::from_fn(w, h, |x, y| {
        image::Luma([
            if op(a.get_pixel(x, y)[0] == 255, b.get_pixel(x, y)[0] == 255) {
                255
            } else {
                0
            },
        ])
    })
}

/// The median of the values, `None` when there are none. NaNs are ignored.
pub fn median(values: impl IntoIterator<Item = f64>) -> Option<f64> {
    let mut v: Vec<f64> = values.into_iter().filter(|x| !x.is_nan()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    })
}

/// Where reference pixel (u1, v1) (from the principal point) is seen in
/// the rotated image, camera turned by `theta_rad` (paper eq. 5–6); `None`
/// for points behind the rotated camera.
pub fn rotated_position(u1: f64, v1: f64, theta_rad: f64, focal_px: f64) -> Option<(f64, f64)> {
    let t = theta_rad.tan();
    let den = focal_px - u1 * t;
    if den <= 1e-9 {
        return None;
    }
    Some((
        focal_px * (u1 + focal_px * t) / den,
        focal_px * v1 * (1.0 + t * t).sqrt() / den,
    ))
}

/// The rotated frame's mask seen in reference pixels: each reference pixel
/// takes the nearest rotated pixel its eq. 5–6 twin falls on (clear where it
/// falls outside the rotated frame).
pub fn rotated_mask_in_reference(mask: &GrayImage, theta_rad: f64, focal_px: f64) -> GrayImage {
    let (w, h) = mask.dimensions();
    let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    GrayImage::from_fn(w, h, |x, y| {
        let on = rotated_position(x as f64 - cx, y as f64 - cy, theta_rad, focal_px)
            .map(|(u2, v2)| ((u2 + cx).round(), (v2 + cy).round()))
            .filter(|&(x2, y2)| x2 >= 0.0 && y2 >= 0.0 && x2 < w as f64 && y2 < h as f64)
            .is_some_and(|(x2, y2)| mask.get_pixel(x2 as u32, y2 as u32)[0] == 255);
        image::Luma([if on { 255 } else { 0 }])
    })
}

/// Reference pixels whose eq. 5–6 twin lies inside a `w`x`h` rotated frame.
pub fn common_view(w: u32, h: u32, theta_rad: f64, focal_px: f64) -> GrayImage {
    let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    GrayImage::from_fn(w, h, |x, y| {
        let inside = rotated_position(x as f64 - cx, y as f64 - cy, theta_rad, focal_px)
            .is_some_and(|(u2, v2)| {
                let (x2, y2) = (u2 + cx, v2 + cy);
                x2 >= 0.0 && y2 >= 0.0 && x2 <= w as f64 - 1.0 && y2 <= h as f64 - 1.0
            });
        image::Luma([if inside { 255 } else { 0 }])
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn mask(w: u32, h: u32, on: impl Fn(u32, u32) -> bool) -> GrayImage {
        GrayImage::from_fn(w, h, |x, y| image::Luma([if on(x, y) { 255 } else { 0 }]))
    }

    #[test]
    fn overlap_of_two_squares() {
        // 10x10 square at 0..10 and one shifted by 5 in x: overlap 50 px, union 150 px.
        let a = mask(30, 30, |x, y| x < 10 && y < 10);
        let b = mask(30, 30, |x, y| (5..15).contains(&x) && y < 10);
        let c = MaskCounts::compare(&a, &b, None);
        assert_eq!(
            c,
            MaskCounts {
                true_positive: 50,
                false_positive: 50,
                false_negative: 50
            }
        );
        assert!((c.iou().unwrap() - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(c.precision(), Some(0.5));
        assert_eq!(c.recall(), Some(0.5));
        // Restricted to the right half (x >= 10): only b's part is there.
        let within = mask(30, 30, |x, _| x >= 10);
        let c = MaskCounts::compare(&a, &b, Some(&within));
        assert_eq!(
            c,
            MaskCounts {
                true_positive: 0,
                false_positive: 0,
                false_negative: 50
            }
        );
        assert_eq!(c.precision(), None);
        assert_eq!(c.recall(), Some(0.0));
    }

    #[test]
    fn empty_masks_have_undefined_scores() {
        let e = mask(4, 4, |_, _| false);
        let c = MaskCounts::compare(&e, &e, None);
        assert_eq!((c.iou(), c.precision(), c.recall()), (None, None, None));
    }

    #[test]
    fn psnr_of_a_known_error() {
        // Every sample off by 5 over a masked half: MSE 25 -> 10 log10(65025/25) = 34.15 dB.
        let truth = RgbImage::from_pixel(8, 8, image::Rgb([100, 100, 100]));
        let mut img = truth.clone();
        for y in 0..8 {
            for x in 0..4 {
                img.put_pixel(x, y, image::Rgb([105, 95, 105]));
            }
        }
        let left = mask(8, 8, |x, _| x < 4);
        let expected = 10.0 * (65025.0f64 / 25.0).log10();
        assert!((psnr_masked(&img, &truth, &left).unwrap() - expected).abs() < 1e-9);
        // Over the whole image the MSE halves: +3.01 dB.
        let all = mask(8, 8, |_, _| true);
        assert!(
            (psnr_masked(&img, &truth, &all).unwrap() - expected - 10.0 * 2f64.log10()).abs()
                < 1e-9
        );
        let right = mask(8, 8, |x, _| x >= 4);
        assert_eq!(psnr_masked(&img, &truth, &right), Some(PSNR_IDENTICAL_DB));
        assert_eq!(psnr_masked(&img, &truth, &mask(8, 8, |_, _| false)), None);
    }

    #[test]
    fn median_odd_even_and_nan() {
        assert_eq!(median([3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median([4.0, 1.0, 2.0, 3.0]), Some(2.5));
        assert_eq!(median([f64::NAN, 5.0]), Some(5.0));
        assert_eq!(median(std::iter::empty()), None);
    }

    #[test]
    fn eq56_centre_and_inverse_direction() {
        let (f, th) = (560.0, 5f64.to_radians());
        let (u2, v2) = rotated_position(0.0, 0.0, th, f).unwrap();
        assert!((u2 - f * th.tan()).abs() < 1e-9 && v2.abs() < 1e-12);
        // Rotating by θ then by −θ returns (pure rotations compose).
        let (a, b) = rotated_position(-120.0, 80.0, th, f).unwrap();
        let (c, d) = rotated_position(a, b, -th, f).unwrap();
        assert!((c + 120.0).abs() < 1e-9 && (d - 80.0).abs() < 1e-9);
    }

    #[test]
    fn common_view_loses_a_strip_on_the_side_the_scene_leaves() {
        // θ > 0: content moves right in the rotated image, so the reference's
        // right edge has no twin.
        let (f, th) = (560.0, 5f64.to_radians());
        let cv = common_view(640, 480, th, f);
        assert_eq!(cv.get_pixel(10, 240)[0], 255);
        assert_eq!(cv.get_pixel(630, 240)[0], 0);
        // On the middle row the view ends where u2 reaches the right edge
        // c = 319.5: solving eq. 5 for u1 gives u1 = f(c − f·t)/(f + c·t).
        let (c, t) = (319.5, th.tan());
        let u_edge = f * (c - f * t) / (f + c * t);
        let kept_in_row = (0..640).filter(|&x| cv.get_pixel(x, 240)[0] == 255).count() as f64;
        assert!(
            (kept_in_row - (u_edge + c + 1.0).floor()).abs() <= 1.0,
            "{kept_in_row} vs {u_edge}"
        );
    }

    #[test]
    fn rotated_mask_lands_at_its_twin() {
        let th = 4f64.to_radians();
        let f = 500.0;
        // A dot at rotated pixel (x2, y2) must appear at the reference pixel whose twin is there.
        let (w, h) = (320u32, 240u32);
        let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
        let (x1, y1) = (100u32, 60u32);
        let (u2, v2) = rotated_position(x1 as f64 - cx, y1 as f64 - cy, th, f).unwrap();
        let (x2, y2) = ((u2 + cx).round() as u32, (v2 + cy).round() as u32);
        let dot = mask(w, h, |x, y| x == x2 && y == y2);
        let seen = rotated_mask_in_reference(&dot, th, f);
        assert_eq!(seen.get_pixel(x1, y1)[0], 255);
        assert!(count(&seen) >= 1 && count(&seen) <= 3);
    }

    #[test]
    fn made_wrong_counts_only_what_the_input_showed_right() {
        // Truth grey 100. Before: right (+10) on x < 6, wrong (+60) on x >= 6.
        // After: wrong (+41 on one channel) on x = 2..8; rows 0..2 only.
        let truth = RgbImage::from_pixel(10, 4, image::Rgb([100, 100, 100]));
        let before = RgbImage::from_fn(10, 4, |x, _| {
            let v = if x < 6 { 110 } else { 160 };
            image::Rgb([v, v, v])
        });
        let after = RgbImage::from_fn(10, 4, |x, _| {
            if (2..8).contains(&x) {
                image::Rgb([100, 141, 100])
            } else {
                image::Rgb([100, 100, 100])
            }
        });
        let within = mask(10, 4, |_, y| y < 2);
        let c = MadeWrong::count(&before, &after, &truth, &within);
        // 20 pixels; 12 shown right (x < 6); of those x = 2..6 made wrong: 8.
        assert_eq!(
            c,
            MadeWrong {
                pixels: 20,
                shown_right: 12,
                made_wrong: 8
            }
        );
        assert_eq!(c.rate(), Some(8.0 / 12.0));
        // Below MIN_PERSON_PIXELS there is no erasure figure.
        assert_eq!(c.fraction_erased(), None);
        let big = RgbImage::from_pixel(10, 10, image::Rgb([100, 100, 100]));
        let off = RgbImage::from_fn(10, 10, |x, _| {
            let v = if x < 3 { 141 } else { 140 };
            image::Rgb([v, 100, 100])
        });
        let all = mask(10, 10, |_, _| true);
        let c = MadeWrong::count(&big, &off, &big, &all);
        // 40 levels is still right; 41 is wrong: the 3 left columns.
        assert_eq!(c.fraction_erased(), Some(0.3));
        assert_eq!(c.rate(), Some(0.3));
        assert_eq!(MadeWrong::count(&big, &big, &big, &not(&all)).rate(), None);
    }

    proptest! {
        #[test]
        fn scores_are_fractions(bits_a in proptest::collection::vec(any::<bool>(), 64), bits_b in proptest::collection::vec(any::<bool>(), 64)) {
            let a = mask(8, 8, |x, y| bits_a[(y * 8 + x) as usize]);
            let b = mask(8, 8, |x, y| bits_b[(y * 8 + x) as usize]);
            let c = MaskCounts::compare(&a, &b, None);
            for s in [c.iou(), c.precision(), c.recall()].into_iter().flatten() {
                prop_assert!((0.0..=1.0).contains(&s));
            }
            // IoU never exceeds precision or recall.
            if let (Some(i), Some(p), Some(r)) = (c.iou(), c.precision(), c.recall()) {
                prop_assert!(i <= p + 1e-12 && i <= r + 1e-12);
            }
            // Swapping prediction and truth swaps precision and recall.
            let s = MaskCounts::compare(&b, &a, None);
            prop_assert_eq!(s.precision(), c.recall());
            prop_assert_eq!(count(&or(&a, &b)) + count(&and(&a, &b)), count(&a) + count(&b));
            prop_assert_eq!(count(&and_not(&a, &b)), c.false_positive);
        }

        #[test]
        fn psnr_is_symmetric_and_bounded(seed in any::<u64>()) {
            let mut s = seed;
            let mut next = || { s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407); (s >> 56) as u8 };
            let a = RgbImage::from_fn(6, 6, |_, _| image::Rgb([next(), next(), next()]));
            let b = RgbImage::from_fn(6, 6, |_, _| image::Rgb([next(), next(), next()]));
            let all = mask(6, 6, |_, _| true);
            let p = psnr_masked(&a, &b, &all).unwrap();
            prop_assert_eq!(p, psnr_masked(&b, &a, &all).unwrap());
            prop_assert!((0.0..=PSNR_IDENTICAL_DB).contains(&p));
        }
    }
}
