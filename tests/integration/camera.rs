//! Integration tests: the V4L2 camera through its public API, as far as a
//! machine without a camera allows, plus a real-camera test that runs when
//! `WIPERD_TEST_CAMERA` names a device:
//! `WIPERD_TEST_CAMERA=/dev/video0 cargo test --test integration camera:: -- --ignored`.

use std::time::Duration;

use wiperd_hal::v4l2::{V4l2Camera, V4l2Settings, convert};
use wiperd_hal::{Camera, ErrorKind, PixelFormat, Timestamp};

#[test]
fn missing_camera_reads_as_disconnected_and_names_the_path() {
    let path = "/dev/v4l/by-id/usb-wiperd-no-such-camera-video-index0";
    let e = V4l2Camera::open(path, &V4l2Settings::default()).unwrap_err();
    assert_eq!(e.kind(), ErrorKind::Disconnected, "{e}");
    let message = e.to_string();
    assert!(message.contains(path), "{message}");
    assert!(!message.contains('\n'), "one line: {message}");
}

#[test]
fn dev_null_is_not_a_camera() {
    let e = V4l2Camera::open("/dev/null", &V4l2Settings::default()).unwrap_err();
    assert_eq!(e.kind(), ErrorKind::InvalidInput);
    assert_eq!(
        e.to_string(),
        format!(
            "camera /dev/null: not a V4L2 device (VIDIOC_QUERYCAP refused); give the camera's /dev/videoN or /dev/v4l/by-id/ path"
        )
    );
}

#[test]
fn regular_file_is_not_a_camera() {
    let file = tempfile::NamedTempFile::new().unwrap();
    let path = file.path().to_str().unwrap();
    let e = V4l2Camera::open(path, &V4l2Settings::default()).unwrap_err();
    assert_eq!(e.kind(), ErrorKind::InvalidInput);
    assert!(e.to_string().contains("not a V4L2 device"), "{e}");
}

#[test]
fn settings_from_toml() {
    let s: V4l2Settings =
        toml::from_str("width = 1280\nheight = 720\npixel_format = \"mjpg\"").unwrap();
    assert_eq!(s.width, 1280);
    assert_eq!(s.pixel_format, Some(PixelFormat::Mjpg));
    // Unset keys keep their defaults.
    assert_eq!(s.fps, V4l2Settings::default().fps);
    assert_eq!(s.timeout_ms, 2000);
    s.validate().unwrap();

    let empty: V4l2Settings = toml::from_str("").unwrap();
    assert_eq!(empty, V4l2Settings::default());

    let typo = toml::from_str::<V4l2Settings>("widht = 640").unwrap_err();
    assert!(typo.to_string().contains("widht"), "{typo}");
    let bad_format = toml::from_str::<V4l2Settings>("pixel_format = \"h264\"").unwrap_err();
    assert!(bad_format.to_string().contains("h264"), "{bad_format}");

    let zero: V4l2Settings = toml::from_str("buffers = 0").unwrap();
    assert!(zero.validate().unwrap_err().starts_with("buffers"));
}

/// A 100% colour-bar YUYV frame (BT.801 values), one bar per pixel pair,
/// and the RGB it must turn into.
#[test]
fn yuyv_colour_bar_frame() {
    const BARS: [([u8; 3], [u8; 3]); 8] = [
        ([235, 128, 128], [255, 255, 255]),
        ([210, 16, 146], [255, 255, 0]),
        ([170, 166, 16], [0, 255, 255]),
        ([145, 54, 34], [0, 255, 0]),
        ([106, 202, 222], [255, 0, 255]),
        ([81, 90, 240], [255, 0, 0]),
        ([41, 240, 110], [0, 0, 255]),
        ([16, 128, 128], [0, 0, 0]),
    ];
    let (width, height) = (16u32, 3u32);
    let row: Vec<u8> = BARS
        .iter()
        .flat_map(|([y, u, v], _)| [*y, *u, *y, *v])
        .collect();
    let frame = row.repeat(height as usize);
    let mut rgb = vec![0u8; convert::rgb_len(width, height).unwrap()];
    convert::yuyv_to_rgb(&frame, width, height, &mut rgb).unwrap();
    let image = image::RgbImage::from_raw(width, height, rgb).unwrap();
    for (x, y, px) in image.enumerate_pixels() {
        let want = BARS[x as usize / 2].1;
        for c in 0..3 {
            assert!(
                px.0[c].abs_diff(want[c]) <= 2,
                "pixel ({x},{y}) = {:?}, want {want:?}",
                px.0
            );
        }
    }
}

#[test]
fn corrupt_mjpeg_is_an_error_not_a_panic() {
    let mut out = vec![0u8; 8 * 8 * 3];
    let e = convert::mjpeg_to_rgb(&[0xFF, 0xD8, 0xFF, 0xDB, 0x00], 8, 8, &mut out).unwrap_err();
    assert!(e.to_string().contains("JPEG"), "{e}");
}

#[test]
#[ignore = "needs a camera: set WIPERD_TEST_CAMERA=/dev/videoN"]
fn real_camera_streams_frames() {
    let path = std::env::var("WIPERD_TEST_CAMERA")
        .expect("set WIPERD_TEST_CAMERA to a camera device path");
    let settings = V4l2Settings::default();
    let mut camera = V4l2Camera::open(&path, &settings).unwrap();
    let format = camera.format();
    assert!(format.fps > 0.0);
    camera.start().unwrap();
    let first = camera.next_frame().unwrap();
    let second = camera.next_frame().unwrap();
    assert_eq!(first.image.dimensions(), (format.width, format.height));
    assert!(second.timestamp > first.timestamp, "timestamps advance");
    assert!(second.sequence > first.sequence, "sequence advances");
    assert!(
        Timestamp::now().since(second.timestamp) < Duration::from_secs(2),
        "stamps are CLOCK_MONOTONIC"
    );

    // After discard_before, no earlier frame comes out of the ring.
    let cut = Timestamp::now();
    camera.discard_before(cut);
    assert!(camera.next_frame().unwrap().timestamp >= cut);

    // Restart works and the sequence stays monotonic.
    camera.stop().unwrap();
    camera.start().unwrap();
    let third = camera.next_frame().unwrap();
    assert!(third.sequence > second.sequence);
    println!(
        "{path}: {format:?}, corrupt frames {}",
        camera.corrupt_frames()
    );
}
