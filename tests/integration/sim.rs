//! Integration tests: the simulated pan-tilt rig and `wiperd simulate-pair`.

use image::{GrayImage, RgbImage};
use std::sync::Arc;
use std::time::Duration;
use wiperd_hal::sim::FixedPan;
use wiperd_hal::sim::camera::{SimCamera, SimCameraError, SimCameraOptions};
use wiperd_hal::sim::scene::{BlobKind, Photo, Scene, SceneConfig};
use wiperd_hal::{Camera, ErrorKind, Timestamp};

/// A plain scene: no lens effects, no noise, no blobs, no walkers.
fn plain(width: u32, height: u32, focal_px: f64) -> SceneConfig {
    SceneConfig {
        width,
        height,
        focal_px,
        k1: 0.0,
        shading: false,
        drops: 0,
        mud: 0,
        walkers: 0,
        noise_sigma: 0.0,
        max_pan_deg: 8.0,
        seed: 3,
        ..SceneConfig::default()
    }
}

/// A dark photo with small Gaussian dots at the given photo pixels.
fn dots_photo(w: u32, h: u32, dots: &[(f64, f64)]) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        let mut v = 10.0;
        for &(dx, dy) in dots {
            let r2 = (x as f64 - dx).powi(2) + (y as f64 - dy).powi(2);
            v += 240.0 * (-r2 / (2.0 * 1.5 * 1.5)).exp();
        }
        let v = v.min(255.0) as u8;
        image::Rgb([v, v, v])
    })
}

/// Intensity-weighted centroid (above the background) of the bright spot
/// near `near`: a window of `radius` pixels, re-centred once on the result.
fn centroid(img: &RgbImage, near: (f64, f64), radius: i64) -> (f64, f64) {
    let once = |near: (f64, f64)| {
        let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
        let (nx, ny) = (near.0.round() as i64, near.1.round() as i64);
        for y in ny - radius..=ny + radius {
            for x in nx - radius..=nx + radius {
                if x < 0 || y < 0 || x >= img.width() as i64 || y >= img.height() as i64 {
                    continue;
                }
                let v = img.get_pixel(x as u32, y as u32)[0] as f64 - 12.0;
                if v > 0.0 {
                    sx += v * x as f64;
                    sy += v * y as f64;
                    sw += v;
                }
            }
        }
        assert!(sw > 0.0, "no spot near {near:?}");
        (sx / sw, sy / sw)
    };
    once(once(near))
}

/// Paper eq. 5–6, written out from the README (not the simulator's code).
fn eq56(u1: f64, v1: f64, theta_deg: f64, f: f64) -> (f64, f64) {
    let t = theta_deg.to_radians().tan();
    (
        f * (u1 + f * t) / (f - u1 * t),
        f * v1 * (1.0 + t * t).sqrt() / (f - u1 * t),
    )
}

#[test]
fn a_point_rendered_at_pan_theta_lands_where_eq56_says() {
    let (w, h, f) = (320u32, 240u32, 280.0);
    let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    // Dots across the photo; the photo covers the pan range at about one
    // photo pixel per camera pixel.
    // Sized so that the photo just covers ±8° (no resampling of the photo).
    let (pw, ph) = (440u32, 300u32);
    let dots: Vec<(f64, f64)> = [
        (0.5, 0.5),
        (0.35, 0.4),
        (0.62, 0.35),
        (0.42, 0.62),
        (0.58, 0.6),
        (0.5, 0.3),
    ]
    .iter()
    .map(|&(a, b)| (a * pw as f64 + 0.3, b * ph as f64 - 0.2))
    .collect();
    let scene = Scene::with_photo(plain(w, h, f), dots_photo(pw, ph, &dots)).unwrap();
    for theta in [5.0, -6.0, 3.3] {
        let reference = scene.render(0.0, 0.0, 1.0, 1);
        let rotated = scene.render(theta, 0.0, 1.0, 2);
        let mut checked = 0;
        for &(dx, dy) in &dots {
            // Where the dot is at pan 0 (photo centre = principal point at pan 0).
            let k = f / scene.photo_focal_px();
            let guess = (
                cx + (dx - (pw as f64 - 1.0) / 2.0) * k,
                cy + (dy - (ph as f64 - 1.0) / 2.0) * k,
            );
            if guess.0 < 8.0
                || guess.1 < 8.0
                || guess.0 > w as f64 - 9.0
                || guess.1 > h as f64 - 9.0
            {
                continue;
            }
            let p1 = centroid(&reference.truth.clean, guess, 6);
            let (u2, v2) = eq56(p1.0 - cx, p1.1 - cy, theta, f);
            let expected = (u2 + cx, v2 + cy);
            if expected.0 < 8.0
                || expected.1 < 8.0
                || expected.0 > w as f64 - 9.0
                || expected.1 > h as f64 - 9.0
            {
                continue;
            }
            // Both in the ideal truth frame and in the raw frame (k1 = 0, no shading).
            for img in [&rotated.truth.clean, &rotated.image] {
                let p2 = centroid(img, expected, 6);
                let err = ((p2.0 - expected.0).powi(2) + (p2.1 - expected.1).powi(2)).sqrt();
                assert!(
                    err < 0.1,
                    "theta {theta}: dot at {p1:?} -> {p2:?}, eq. 5-6 says {expected:?} ({err:.3} px)"
                );
            }
            checked += 1;
        }
        assert!(checked >= 3, "only {checked} dots in view at {theta}°");
    }
}

#[test]
fn lens_distortion_moves_points_radially_as_opencv_k1_says() {
    let (w, h, f, k1) = (320u32, 240u32, 280.0, -0.08);
    let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    let (pw, ph) = (440u32, 300u32);
    let dots = [(150.3, 105.2), (310.4, 200.1), (225.0, 150.0)];
    let cfg = SceneConfig {
        k1,
        ..plain(w, h, f)
    };
    let scene = Scene::with_photo(cfg, dots_photo(pw, ph, &dots)).unwrap();
    let frame = scene.render(2.0, 0.0, 1.0, 1);
    let k = f / scene.photo_focal_px();
    for &(dx, dy) in &dots {
        let ideal_guess = eq56(
            (dx - (pw as f64 - 1.0) / 2.0) * k,
            (dy - (ph as f64 - 1.0) / 2.0) * k,
            2.0,
            f,
        );
        let ideal = centroid(
            &frame.truth.clean,
            (ideal_guess.0 + cx, ideal_guess.1 + cy),
            6,
        );
        let (x, y) = ((ideal.0 - cx) / f, (ideal.1 - cy) / f);
        let s = 1.0 + k1 * (x * x + y * y);
        let expected = (x * s * f + cx, y * s * f + cy);
        let observed = centroid(&frame.image, expected, 6);
        let err = ((observed.0 - expected.0).powi(2) + (observed.1 - expected.1).powi(2)).sqrt();
        assert!(
            err < 0.15,
            "ideal {ideal:?}: observed {observed:?}, x_d = x(1+k1 r²) says {expected:?}"
        );
    }
}

fn dilate(mask: &GrayImage, r: i64) -> GrayImage {
    GrayImage::from_fn(mask.width(), mask.height(), |x, y| {
        let on = (-r..=r).any(|dy| {
            (-r..=r).any(|dx| {
                let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                nx >= 0
                    && ny >= 0
                    && nx < mask.width() as i64
                    && ny < mask.height() as i64
                    && mask.get_pixel(nx as u32, ny as u32)[0] == 255
            })
        });
        image::Luma([if on { 255 } else { 0 }])
    })
}

fn differs(a: &RgbImage, b: &RgbImage, x: u32, y: u32, by: i32) -> bool {
    let (p, q) = (a.get_pixel(x, y), b.get_pixel(x, y));
    (0..3).any(|k| (p[k] as i32 - q[k] as i32).abs() > by)
}

#[test]
fn drops_and_mud_stay_at_the_same_pixels_whatever_the_pan() {
    let (w, h) = (320u32, 240u32);
    let cfg = SceneConfig {
        drops: 5,
        mud: 4,
        radius_px: (5.0, 12.0),
        seed: 11,
        ..plain(w, h, 280.0)
    };
    let with = Scene::new(cfg.clone()).unwrap();
    let without = Scene::new(SceneConfig {
        drops: 0,
        mud: 0,
        ..cfg
    })
    .unwrap();
    let truth = with.noise_mask().clone();
    let near_truth = dilate(&truth, 2);
    let truth_pixels = truth.pixels().filter(|p| p[0] == 255).count();
    assert!(truth_pixels > 500, "{truth_pixels}");
    let mut mud_at_pan = Vec::new();
    for pan in [0.0, 5.0, -4.0] {
        let a = with.render(pan, 0.0, 1.0, 1);
        let b = without.render(pan, 0.0, 1.0, 1);
        assert_eq!(
            a.truth.noise, truth,
            "the truth mask is the same at every pan"
        );
        // Where the glass changes the image: only near the truth mask, and
        // over most of it.
        let (mut outside, mut covered) = (0, 0);
        for y in 0..h {
            for x in 0..w {
                let changed = differs(&a.image, &b.image, x, y, 6);
                if changed && near_truth.get_pixel(x, y)[0] != 255 {
                    outside += 1;
                }
                if changed && truth.get_pixel(x, y)[0] == 255 {
                    covered += 1;
                }
            }
        }
        assert_eq!(
            outside, 0,
            "pan {pan}: the glass changed pixels away from its blobs"
        );
        assert!(
            covered as f64 > 0.7 * truth_pixels as f64,
            "pan {pan}: {covered} of {truth_pixels}"
        );
        // The clean truth has no blobs.
        assert_eq!(a.truth.clean, b.truth.clean);
        mud_at_pan.push(a.image);
    }
    // Mud is opaque: at its centres the raw frames agree across pans, while
    // the scene itself moves.
    let mud: Vec<_> = with
        .blobs()
        .iter()
        .filter(|b| b.kind == BlobKind::Mud)
        .collect();
    assert_eq!(mud.len(), 4);
    for b in mud {
        let (x, y) = (b.x.round() as u32, b.y.round() as u32);
        assert!(
            !differs(&mud_at_pan[0], &mud_at_pan[1], x, y, 4),
            "mud at {x},{y} changed with pan"
        );
        assert!(
            !differs(&mud_at_pan[0], &mud_at_pan[2], x, y, 4),
            "mud at {x},{y} changed with pan"
        );
    }
    let scene_change = (0..h)
        .flat_map(|y| (0..w).map(move |x| (x, y)))
        .filter(|&(x, y)| near_truth.get_pixel(x, y)[0] != 255)
        .filter(|&(x, y)| differs(&mud_at_pan[0], &mud_at_pan[1], x, y, 4))
        .count();
    assert!(
        scene_change as f64 > 0.5 * (w * h) as f64,
        "the scene should move with the pan: {scene_change}"
    );
}

#[test]
fn drops_refract_and_darken_toward_the_rim() {
    // A drop shows the scene inverted and minified: across a horizontal
    // gradient the drop's gradient runs the other way and is flatter.
    let (w, h) = (320u32, 240u32);
    let photo = RgbImage::from_fn(900, 600, |x, _| {
        let v = (40.0 + 170.0 * x as f64 / 899.0) as u8;
        image::Rgb([v, v, v])
    });
    // A seed that puts the drop near the middle, so that its wide refracted
    // view stays on the photo.
    let scene = (0..100)
        .map(|seed| {
            let cfg = SceneConfig {
                drops: 1,
                mud: 0,
                radius_px: (14.0, 14.0),
                seed,
                ..plain(w, h, 280.0)
            };
            Scene::with_photo(cfg, photo.clone()).unwrap()
        })
        .find(|s| (s.blobs()[0].x - 159.5).abs() < 40.0 && (s.blobs()[0].y - 119.5).abs() < 40.0)
        .expect("some seed puts the drop in the middle");
    let drop = scene.blobs()[0];
    let frame = scene.render(0.0, 0.0, 1.0, 1);
    let at = |dx: f64, dy: f64| {
        frame
            .image
            .get_pixel((drop.x + dx).round() as u32, (drop.y + dy).round() as u32)[0] as f64
    };
    let (x, y) = (drop.x.round() as u32, (drop.y + 40.0).round() as u32);
    let scene_slope =
        frame.image.get_pixel(x + 5, y)[0] as f64 - frame.image.get_pixel(x - 5, y)[0] as f64;
    let drop_slope = at(5.0, 0.0) - at(-5.0, 0.0);
    assert!(scene_slope > 2.0, "{scene_slope}");
    // Inverted: the gradient runs the other way; minified: a wider view is
    // squeezed into the drop, so it is steeper.
    assert!(
        drop_slope < -2.0 * scene_slope,
        "drop {drop_slope} vs scene {scene_slope}"
    );
    // The rim is darker than the middle (compare up and down, where the
    // horizontal gradient does not change the refracted view).
    let middle = at(0.0, 0.0);
    let rim = 0.5 * (at(0.0, 0.8 * drop.radius) + at(0.0, -0.8 * drop.radius));
    assert!(rim < middle - 5.0, "rim {rim} middle {middle}");
}

#[test]
fn same_seed_same_frames() {
    let cfg = SceneConfig {
        width: 200,
        height: 150,
        focal_px: 180.0,
        seed: 9,
        ..SceneConfig::default()
    };
    let a = Scene::new(cfg.clone()).unwrap().render(3.0, 1.5, 1.02, 77);
    let b = Scene::new(cfg.clone()).unwrap().render(3.0, 1.5, 1.02, 77);
    assert_eq!(a.image, b.image);
    assert_eq!(a.truth.clean, b.truth.clean);
    assert_eq!(a.truth.moving, b.truth.moving);
    // Another noise seed changes only the sensor noise.
    let c = Scene::new(cfg.clone()).unwrap().render(3.0, 1.5, 1.02, 78);
    assert_ne!(a.image, c.image);
    assert_eq!(a.truth.clean, c.truth.clean);
    // Another scene seed moves the blobs.
    let d = Scene::new(SceneConfig { seed: 10, ..cfg })
        .unwrap()
        .render(3.0, 1.5, 1.02, 77);
    assert_ne!(a.truth.noise, d.truth.noise);
}

fn mask_centroid(m: &GrayImage) -> Option<(f64, f64, usize)> {
    let (mut sx, mut sy, mut n) = (0.0, 0.0, 0usize);
    for (x, y, p) in m.enumerate_pixels() {
        if p[0] == 255 {
            sx += x as f64;
            sy += y as f64;
            n += 1;
        }
    }
    (n > 0).then(|| (sx / n as f64, sy / n as f64, n))
}

/// Mean column of the top 8 rows of a mask, and its top row.
fn head(m: &GrayImage) -> (f64, u32) {
    let top = m
        .enumerate_pixels()
        .filter(|p| p.2[0] == 255)
        .map(|p| p.1)
        .min()
        .expect("walker in view");
    let xs: Vec<u32> = m
        .enumerate_pixels()
        .filter(|p| p.2[0] == 255 && p.1 < top + 8)
        .map(|p| p.0)
        .collect();
    (
        xs.iter().map(|&x| x as f64).sum::<f64>() / xs.len() as f64,
        top,
    )
}

#[test]
fn the_walker_moves_in_the_world_with_time_and_with_the_pan() {
    let cfg = SceneConfig {
        walkers: 1,
        walker_speed_px_s: 50.0,
        seed: 4,
        ..plain(640, 480, 560.0)
    };
    let scene = Scene::new(cfg).unwrap();
    let cam_per_photo = 560.0 / scene.photo_focal_px();
    let a = scene.render(0.0, 0.0, 1.0, 1);
    let b = scene.render(0.0, 0.5, 1.0, 1);
    let (ax, ay, an) = mask_centroid(&a.truth.moving).expect("walker in view");
    // The head does not swing with the gait: track it.
    let (head_a, top_a) = head(&a.truth.moving);
    let (head_b, top_b) = head(&b.truth.moving);
    // Person-sized: 70–110 px tall, 25–40 px wide at 640x480, f 560.
    let rows: Vec<u32> = a
        .truth
        .moving
        .enumerate_pixels()
        .filter(|p| p.2[0] == 255)
        .map(|p| p.1)
        .collect();
    let height = rows.iter().max().unwrap() - rows.iter().min().unwrap() + 1;
    assert!((70..=115).contains(&height), "height {height}");
    assert!((600..4000).contains(&an), "area {an}");
    // 0.5 s at 50 photo px/s (±15 % per walker), horizontally.
    let moved = (head_b - head_a).abs();
    let expected = 25.0 * cam_per_photo;
    assert!(
        moved > 0.8 * expected && moved < 1.2 * expected,
        "moved {moved}, expected about {expected}"
    );
    assert_eq!(top_a, top_b, "walking on level ground");
    // Same instant, camera turned left by 3°: the walker shows further right by about f·tan 3°.
    let c = scene.render(3.0, 0.0, 1.0, 1);
    let (cxm, _, _) = mask_centroid(&c.truth.moving).unwrap();
    let (u2, _) = eq56(ax - 319.5, ay - 239.5, 3.0, 560.0);
    assert!((cxm - (u2 + 319.5)).abs() < 1.5, "{cxm} vs {}", u2 + 319.5);
    // And it is drawn in the raw frame: the pixels differ from an empty scene.
    let empty = Scene::new(SceneConfig {
        walkers: 0,
        ..scene.config().clone()
    })
    .unwrap()
    .render(0.0, 0.0, 1.0, 1);
    let changed = a
        .truth
        .moving
        .enumerate_pixels()
        .filter(|p| p.2[0] == 255 && differs(&a.image, &empty.image, p.0, p.1, 10))
        .count();
    assert!(changed as f64 > 0.7 * an as f64, "{changed} of {an}");
}

#[test]
fn brightness_gain_scales_the_frame_and_the_truth() {
    let scene = Scene::new(plain(200, 150, 180.0)).unwrap();
    let a = scene.render(1.0, 0.0, 1.0, 1);
    let b = scene.render(1.0, 0.0, 1.1, 1);
    let ratio = |x: &RgbImage, y: &RgbImage| {
        let (mut sx, mut sy) = (0.0, 0.0);
        for (p, q) in x.pixels().zip(y.pixels()) {
            // Only unsaturated pixels.
            if (0..3).all(|k| q[k] < 250 && p[k] > 20) {
                sx += p.0.iter().map(|&v| v as f64).sum::<f64>();
                sy += q.0.iter().map(|&v| v as f64).sum::<f64>();
            }
        }
        sy / sx
    };
    assert!((ratio(&a.image, &b.image) - 1.1).abs() < 0.01);
    assert!((ratio(&a.truth.clean, &b.truth.clean) - 1.1).abs() < 0.01);
}

#[test]
fn shading_darkens_the_corners_by_cos4() {
    let (w, h, f) = (320u32, 240u32, 200.0);
    let grey = RgbImage::from_pixel(900, 600, image::Rgb([200, 200, 200]));
    let scene = Scene::with_photo(
        SceneConfig {
            shading: true,
            ..plain(w, h, f)
        },
        grey,
    )
    .unwrap();
    let img = scene.render(0.0, 0.0, 1.0, 1).image;
    let corner = img.get_pixel(0, 0)[0] as f64;
    let r2 = (159.5f64.powi(2) + 119.5f64.powi(2)) / (f * f);
    let expected = 200.0 / (1.0 + r2).powi(2);
    assert!((corner - expected).abs() <= 1.0, "{corner} vs {expected}");
    assert!((img.get_pixel(160, 120)[0] as f64 - 200.0).abs() <= 1.0);
}

#[test]
fn frame_sizes_from_320x240_to_1280x720() {
    for photo in Photo::ALL {
        for (w, h, f) in [(320u32, 240u32, 280.0), (1280, 720, 1120.0)] {
            let cfg = SceneConfig {
                photo,
                width: w,
                height: h,
                focal_px: f,
                ..SceneConfig::default()
            };
            let frame = Scene::new(cfg).unwrap().render(8.0, 0.0, 1.0, 1);
            assert_eq!(frame.image.dimensions(), (w, h), "{photo}");
        }
    }
}

#[test]
fn every_photo_builds_and_a_pan_beyond_it_is_an_error() {
    for photo in Photo::ALL {
        let cfg = SceneConfig {
            photo,
            width: 320,
            height: 240,
            focal_px: 280.0,
            ..SceneConfig::default()
        };
        let scene = Scene::new(cfg.clone()).unwrap();
        assert_eq!(
            scene.render(-7.0, 0.0, 1.0, 1).image.dimensions(),
            (320, 240)
        );
        let err = Scene::new(SceneConfig {
            max_pan_deg: 60.0,
            ..cfg
        })
        .unwrap_err();
        assert!(err.to_string().contains("covers at most"), "{err}");
    }
}

fn test_camera(pan: Arc<FixedPan>, opts: SimCameraOptions) -> SimCamera {
    let scene = Arc::new(
        Scene::new(SceneConfig {
            seed: 2,
            ..plain(160, 120, 140.0)
        })
        .unwrap(),
    );
    SimCamera::new(scene, pan, opts)
}

#[test]
fn sim_camera_streams_at_the_pan_of_its_source() {
    let pan = Arc::new(FixedPan::new(2.0));
    let opts = SimCameraOptions {
        fps: 100.0,
        pan_error_deg: 0.2,
        timeout_ms: 500,
        ..SimCameraOptions::default()
    };
    let mut cam = test_camera(pan.clone(), opts);
    cam.start().unwrap();
    let first = cam.next_frame().unwrap();
    assert_eq!(first.image.dimensions(), (160, 120));
    assert!((cam.last_truth().unwrap().pan_deg - 2.2).abs() < 1e-12);
    pan.set(-3.0);
    cam.discard_before(Timestamp::now());
    let second = cam.next_frame().unwrap();
    assert!(second.sequence > first.sequence && second.timestamp > first.timestamp);
    assert!((cam.last_truth().unwrap().pan_deg + 2.8).abs() < 1e-12);
    // Paced in real time: consecutive frames 10 ms apart, none delivered
    // before its exposure time.
    let mut previous = second;
    for _ in 0..5 {
        let frame = cam.next_frame().unwrap();
        assert!(Timestamp::now() >= frame.timestamp);
        if frame.sequence == previous.sequence + 1 {
            let dt = frame.timestamp.since(previous.timestamp);
            assert!(
                dt.abs_diff(Duration::from_millis(10)) < Duration::from_micros(10),
                "{dt:?}"
            );
        }
        assert!(frame.sequence > previous.sequence);
        previous = frame;
    }
    let fmt = cam.format();
    assert_eq!((fmt.width, fmt.height, fmt.fps), (160, 120, 100.0));
}

#[test]
fn discard_before_skips_older_frames() {
    let mut cam = test_camera(
        Arc::new(FixedPan::new(0.0)),
        SimCameraOptions {
            fps: 100.0,
            timeout_ms: 500,
            ..SimCameraOptions::default()
        },
    );
    cam.start().unwrap();
    cam.next_frame().unwrap();
    // A slow reader gets queued frames exposed in the past...
    std::thread::sleep(Duration::from_millis(80));
    let stale = cam.next_frame().unwrap();
    assert!(Timestamp::now().since(stale.timestamp) > Duration::from_millis(15));
    // ...unless it discards them.
    let cutoff = Timestamp::now() + Duration::from_millis(30);
    cam.discard_before(cutoff);
    let fresh = cam.next_frame().unwrap();
    assert!(
        fresh.timestamp >= cutoff,
        "{:?} < {:?}",
        fresh.timestamp,
        cutoff
    );
    // Discarding beyond the timeout is a timeout, not a hang.
    let mut short = test_camera(
        Arc::new(FixedPan::new(0.0)),
        SimCameraOptions {
            fps: 100.0,
            timeout_ms: 40,
            ..SimCameraOptions::default()
        },
    );
    short.start().unwrap();
    short.discard_before(Timestamp::now() + Duration::from_secs(5));
    assert_eq!(short.next_frame().unwrap_err().kind(), ErrorKind::Timeout);
}

#[test]
fn unplug_disconnects_and_reopen_recovers() {
    let mut cam = test_camera(
        Arc::new(FixedPan::new(0.0)),
        SimCameraOptions {
            fps: 100.0,
            timeout_ms: 300,
            ..SimCameraOptions::default()
        },
    );
    cam.start().unwrap();
    cam.next_frame().unwrap();
    let faults = cam.faults();
    faults.unplug();
    let e = cam.next_frame().unwrap_err();
    let cause = std::error::Error::source(&e).and_then(|s| s.downcast_ref());
    assert_eq!(cause, Some(&SimCameraError::Disconnected), "{e}");
    assert_eq!(e.kind(), ErrorKind::Disconnected);
    assert_eq!(cam.reopen().unwrap_err().kind(), ErrorKind::Disconnected);
    faults.replug();
    // The camera stays dead until reopened, as a V4L2 descriptor would.
    assert_eq!(
        cam.next_frame().unwrap_err().kind(),
        ErrorKind::Disconnected
    );
    cam.reopen().unwrap();
    let frame = cam.next_frame().unwrap();
    assert_eq!(frame.image.dimensions(), (160, 120));
    // The reopened camera still obeys the fault handle.
    faults.stall(true);
    assert_eq!(cam.next_frame().unwrap_err().kind(), ErrorKind::Timeout);
    faults.stall(false);
    assert!(cam.next_frame().is_ok());
}

#[test]
fn simulate_pair_writes_its_files() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pair");
    let run = |extra: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_wiperd"))
            .args([
                "simulate-pair",
                "--seed",
                "7",
                "--pan-deg",
                "-5",
                "--width",
                "320",
                "--height",
                "240",
            ])
            .args(["--focal-px", "280", "--out"])
            .arg(&out)
            .args(extra)
            .output()
            .unwrap()
    };
    let status = run(&[]);
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    for name in wiperd::eval::PAIR_FILES {
        assert!(out.join(name).is_file(), "{name} missing");
    }
    let truth: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("truth.json")).unwrap()).unwrap();
    assert_eq!(truth["commanded_pan_deg"], -5.0);
    let true_deg = truth["true_pan_deg"].as_f64().unwrap();
    assert!((true_deg + 5.0).abs() <= 0.25 && true_deg != -5.0);
    assert_eq!(truth["focal_px"], 280.0);
    assert!(
        truth["restore_command"]
            .as_str()
            .unwrap()
            .starts_with("wiperd restore ")
    );
    let noise = image::open(out.join("noise.png")).unwrap().to_luma8();
    assert_eq!(noise.dimensions(), (320, 240));
    assert!(noise.pixels().any(|p| p[0] == 255));
    let reference = image::open(out.join("reference.png")).unwrap().to_rgb8();
    let rotated = image::open(out.join("rotated.png")).unwrap().to_rgb8();
    assert_ne!(reference, rotated);
    // A second run refuses the non-empty directory and leaves it as it was.
    let again = run(&[]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("not empty"));
    assert_eq!(
        image::open(out.join("reference.png")).unwrap().to_rgb8(),
        reference
    );
    // Bad input fails with a message and writes nothing.
    let bad = dir.path().join("bad");
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_wiperd"))
        .args(["simulate-pair", "--pan-deg", "40", "--out"])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!status.status.success());
    assert!(!bad.exists());
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        1,
        "no temporary left behind"
    );
}

#[test]
fn eval_quick_prints_json_and_writes_a_sheet() {
    let dir = tempfile::tempdir().unwrap();
    let sheet = dir.path().join("sheet.png");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_wiperd"))
        .args(["eval", "--quick", "--json", "--sheet", "2", "--sheet-out"])
        .arg(&sheet)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let pairs = report["pairs"].as_array().unwrap();
    assert_eq!(pairs.len(), 8);
    for p in pairs {
        let err = p["angle_error_deg"].as_f64().unwrap();
        assert!(err.is_finite() && err >= 0.0);
        assert!(
            (p["true_deg"].as_f64().unwrap() - p["commanded_deg"].as_f64().unwrap()).abs() <= 0.25
        );
    }
    assert_eq!(report["summary"]["targets"].as_array().unwrap().len(), 7);
    // Eight 640x480 panels, four to a row, 4 px apart.
    let img = image::open(&sheet).unwrap();
    assert_eq!(
        (img.width(), img.height()),
        (4 * 640 + 5 * 4, 2 * 480 + 3 * 4)
    );
    // A pair index outside the suite is a usage error.
    let bad = std::process::Command::new(env!("CARGO_BIN_EXE_wiperd"))
        .args(["eval", "--quick", "--sheet", "99", "--sheet-out"])
        .arg(dir.path().join("x.png"))
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(64));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("not a pair"));
}
