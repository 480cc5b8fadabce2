//! Synthetic pairs for the pipeline's own tests: a smooth procedural scene
//! seen through an ideal pinhole at any pan, with drops pasted on the "glass"
//! and objects placed in the world. Independent of the simulator in
//! `wiperd-hal`, so that the maths is checked against a second rendering.

use image::{Rgb, RgbImage};

/// A camera-fixed blob: same raw pixels in every frame.
#[derive(Debug, Clone, Copy)]
pub struct Blob {
    pub x: f64,
    pub y: f64,
    pub radius: f64,
    pub rgb: [f64; 3],
}

/// A world-fixed disc at azimuth/elevation (radians) with angular radius.
#[derive(Debug, Clone, Copy)]
pub struct Object {
    pub azimuth: f64,
    pub elevation: f64,
    pub radius: f64,
    pub rgb: [f64; 3],
}

/// The scene's colour in the world direction `(x, y, z)`.
fn scene(x: f64, y: f64, z: f64) -> [f64; 3] {
    let a = x.atan2(z);
    let e = y.atan2((x * x + z * z).sqrt());
    let waves = [
        (23.0, 5.0, 0.3, 40.0),
        (61.0, -37.0, 1.1, 30.0),
        (97.0, 71.0, 2.0, 20.0),
        (-41.0, 113.0, 0.7, 25.0),
        (150.0, 13.0, 2.9, 12.0),
    ];
    let mut out = [0.0; 3];
    for (c, o) in out.iter_mut().enumerate() {
        let mut v = 128.0;
        for (k, &(fa, fe, ph, amp)) in waves.iter().enumerate() {
            let phase = ph + 1.3 * c as f64 + 0.7 * k as f64 * c as f64;
            v += amp * (fa * a + fe * e + phase).sin();
        }
        *o = v;
    }
    out
}

/// Renders the `w`×`h` frame seen at pan `theta_rad` with image distance `f`.
pub fn render(
    w: u32,
    h: u32,
    f: f64,
    theta_rad: f64,
    blobs: &[Blob],
    objects: &[Object],
) -> RgbImage {
    let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    let (s, c) = theta_rad.sin_cos();
    RgbImage::from_fn(w, h, |px, py| {
        let (u, v) = (px as f64 - cx, py as f64 - cy);
        // World ray = R_y(θ)·(u, v, f).
        let (x, y, z) = (c * u - s * f, v, s * u + c * f);
        let mut rgb = scene(x, y, z);
        let a = x.atan2(z);
        let e = y.atan2((x * x + z * z).sqrt());
        for o in objects {
            if (a - o.azimuth).hypot(e - o.elevation) < o.radius {
                rgb = o.rgb;
            }
        }
        for b in blobs {
            if (px as f64 - b.x).hypot(py as f64 - b.y) < b.radius {
                rgb = b.rgb;
            }
        }
        Rgb(rgb.map(|v| v.round().clamp(0.0, 255.0) as u8))
    })
}
