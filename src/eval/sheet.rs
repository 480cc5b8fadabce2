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
    let grid: Vec<Vec<RgbImage>> = panels
        .chunks(COLUMNS as usize)
        .map(|row| row.to_vec())
        .collect();
    tile(&grid)
}

/// The columns of a sequence sheet, left to right.
pub const SEQUENCE_COLUMNS: [&str; 4] = ["raw", "restored", "glass noise", "moving objects"];

/// A sequence sheet: one row per frame, [`SEQUENCE_COLUMNS`] across, each
/// panel at half size (a page-sized picture), on a dark background.
pub fn sequence_sheet(rows: &[(&RgbImage, &super::sequences::FrameResult)]) -> RgbImage {
    let half = |img: RgbImage| {
        let (w, h) = ((img.width() / 2).max(1), (img.height() / 2).max(1));
        image::imageops::resize(&img, w, h, image::imageops::FilterType::Triangle)
    };
    let grid: Vec<Vec<RgbImage>> = rows
        .iter()
        .map(|(raw, r)| {
            [
                (*raw).clone(),
                r.restored.clone(),
                grey_to_rgb(&r.noise),
                grey_to_rgb(&r.moving),
            ]
            .into_iter()
            .map(half)
            .collect()
        })
        .collect();
    tile(&grid)
}

/// Panels of one size in rows, `GAP` apart.
fn tile(grid: &[Vec<RgbImage>]) -> RgbImage {
    let Some(first) = grid.first().and_then(|r| r.first()) else {
        return RgbImage::new(1, 1);
    };
    let (w, h) = first.dimensions();
    let columns = grid.iter().map(Vec::len).max().unwrap_or(0) as u32;
    let rows = grid.len() as u32;
    let mut sheet = RgbImage::from_pixel(
        columns * w + (columns + 1) * GAP,
        rows * h + (rows + 1) * GAP,
        Rgb([40, 40, 40]),
    );
    for (row, panels) in grid.iter().enumerate() {
        for (col, p) in panels.iter().enumerate() {
            let (x0, y0) = (GAP + col as u32 * (w + GAP), GAP + row as u32 * (h + GAP));
            image::imageops::replace(&mut sheet, p, x0 as i64, y0 as i64);
        }
    }
    sheet
}
