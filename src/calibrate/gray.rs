//! Grey frames for matching: luminance in floats, halved per pyramid level.

use image::RgbImage;

/// A grey image, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Gray {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

impl Gray {
    /// Rec. 601 luminance of an RGB frame.
    pub fn from_rgb(image: &RgbImage) -> Gray {
        let data = image
            .pixels()
            .map(|p| 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32)
            .collect();
        Gray {
            width: image.width(),
            height: image.height(),
            data,
        }
    }

    #[inline]
    pub fn at(&self, x: u32, y: u32) -> f32 {
        self.data[(y * self.width + x) as usize]
    }

    /// Half the size, each pixel the mean of a 2×2 block (an odd last row
    /// or column is dropped), so full-size pixel p is (p + ½)/2 − ½ here.
    pub fn halved(&self) -> Gray {
        let (w, h) = (self.width / 2, self.height / 2);
        let mut data = Vec::with_capacity((w * h) as usize);
        for y in 0..h {
            for x in 0..w {
                let s = self.at(2 * x, 2 * y)
                    + self.at(2 * x + 1, 2 * y)
                    + self.at(2 * x, 2 * y + 1)
                    + self.at(2 * x + 1, 2 * y + 1);
                data.push(0.25 * s);
            }
        }
        Gray {
            width: w,
            height: h,
            data,
        }
    }

    /// Bilinear sample at `(x, y)`; `None` outside the pixel centres.
    #[inline]
    pub fn sample(&self, x: f64, y: f64) -> Option<f32> {
        let (xm, ym) = ((self.width - 1) as f64, (self.height - 1) as f64);
        if !(x >= 0.0 && y >= 0.0 && x <= xm && y <= ym) {
            return None;
        }
        // The last column or row is reached with a weight of one.
        let x0 = (x as u32).min(self.width.saturating_sub(2));
        let y0 = (y as u32).min(self.height.saturating_sub(2));
        let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
        let w = self.width as usize;
        let i = y0 as usize * w + x0 as usize;
        let (a, b, c, d) = (
            self.data[i],
            self.data[i + 1],
            self.data[i + w],
            self.data[i + w + 1],
        );
        let top = a + (b - a) * fx;
        let bottom = c + (d - c) * fx;
        Some(top + (bottom - top) * fy)
    }
}

/// The frame and its halvings down to about `min_width` pixels wide (level 0
/// first).
pub fn pyramid(image: &RgbImage, min_width: u32) -> Vec<Gray> {
    let mut levels = vec![Gray::from_rgb(image)];
    while let Some(last) = levels.last()
        && last.width / 2 >= min_width
        && last.height / 2 >= 16
    {
        let next = last.halved();
        levels.push(next);
    }
    levels
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(w: u32, h: u32) -> Gray {
        Gray {
            width: w,
            height: h,
            data: (0..w * h)
                .map(|i| ((i % w) * 2 + (i / w) * 3) as f32)
                .collect(),
        }
    }

    #[test]
    fn bilinear_sampling_is_exact_on_a_ramp() {
        let g = ramp(10, 8);
        assert_eq!(g.sample(2.25, 3.5), Some(2.25 * 2.0 + 3.5 * 3.0));
        assert_eq!(g.sample(9.0, 7.0), Some(18.0 + 21.0));
        assert_eq!(g.sample(9.5, 1.0), None);
        assert_eq!(g.sample(-0.1, 1.0), None);
    }

    #[test]
    fn halving_keeps_the_pixel_centre_convention() {
        // A ramp halved is the ramp sampled at (p + ½)·2 − ½.
        let g = ramp(10, 8);
        let h = g.halved();
        assert_eq!((h.width, h.height), (5, 4));
        for (x, y) in [(0u32, 0u32), (3, 2), (4, 3)] {
            let want = g
                .sample(2.0 * x as f64 + 0.5, 2.0 * y as f64 + 0.5)
                .unwrap();
            assert!((h.at(x, y) - want).abs() < 1e-4);
        }
        let p = pyramid(&RgbImage::new(640, 480), 150);
        assert_eq!(
            p.iter().map(|g| g.width).collect::<Vec<_>>(),
            vec![640, 320, 160]
        );
    }
}
