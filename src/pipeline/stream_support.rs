//! What the stateful stream restorer ([`crate::stream`]) needs of a
//! [`Pipeline`] beyond pair restoration: one frame's correction alone.

use super::{CLIP_LEVEL, Pipeline, correction};
use image::RgbImage;

impl Pipeline {
    /// Corrects one raw frame (undistorted, shading-corrected) into `rgb8`
    /// (resized when it does not fit). Uses the pipeline's finest pyramid
    /// level as scratch, which the next restoration overwrites anyway.
    pub fn correct_into(&mut self, raw: &RgbImage, rgb8: &mut RgbImage) {
        let m = self.model;
        assert_eq!(
            raw.dimensions(),
            (m.width, m.height),
            "a frame of the camera's size"
        );
        if rgb8.dimensions() != (m.width, m.height) {
            *rgb8 = RgbImage::new(m.width, m.height);
        }
        let l0 = &mut self.levels[0];
        self.correction.apply(
            [raw],
            [correction::Corrected {
                rgb: &mut l0.rotated,
                rgb8,
                clipped: &mut self.work.rot_clipped,
            }],
            CLIP_LEVEL,
        );
    }
}
