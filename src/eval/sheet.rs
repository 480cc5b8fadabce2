//! A contact sheet of one evaluated pair, so a person can look: inputs,
//! truth and outputs side by side in one PNG.

use super::suite::Evaluated;
use image::{GrayImage, Rgb, RgbImage};

/// The panels, row by row (four per row).
pub const PANELS: [&str; 8] = [
    "reference (raw)",
    "rotated (raw)",
    "truth noise",
    "found noise (reference)",
    "found moving",
    "restored reference",
    "restored rotated",
    "truth clean reference",
];

const GAP: u32 = 4;
const COLUMNS: u32 = 4;

fn grey_to_rgb(m: &GrayImage) -> RgbImage {
    RgbImage::from_fn(m.width(), m.height(), |x, y| {
        let v = m.get_pixel(x, y)[0];
        Rgb([v, v, v])
    })
}

/// The sheet: [`PANELS`] in a 4x2 grid on a dark background.
pub fn contact_sheet(e: &Evaluated) -> RgbImage {
    let r = &e.restoration;
    let panels = [
        e.reference.image.clone(),
        e.rotated.image.clone(),
        grey_to_rgb(&e.reference.truth.noise),
        grey_to_rgb(&r.noise_reference),
        grey_to_rgb(&r.moving),
        r.restored_reference.clone(),
        r.restored_rotated.clone(),
        e.reference.truth.clean.clone(),
    ];
    let (w, h) = (panels[0].width(), panels[0].height());
    let rows = (panels.len() as u32).div_ceil(COLUMNS);
    let mut sheet = RgbImage::from_pixel(
        COLUMNS * w + (COLUMNS + 1) * GAP,
        rows * h + (rows + 1) * GAP,
        Rgb([40, 40, 40]),
    );
    for (i, p) in panels.iter().enumerate() {
        let (col, row) = (i as u32 % COLUMNS, i as u32 / COLUMNS);
        let (x0, y0) = (GAP + col * (w + GAP), GAP + row * (h + GAP));
        image::imageops::replace(&mut sheet, p, x0 as i64, y0 as i64);
    }
    sheet
}
