//! How fast camera frames become RGB8: at 30 frames/s a 640x480 frame has
//! 33 ms, and the conversion should take a small part of it.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use std::hint::black_box;
use wiperd_hal::v4l2::convert;

/// A YUYV frame with texture in luma and chroma, like a real scene.
fn yuyv_frame(width: u32, height: u32) -> Vec<u8> {
    let mut frame = Vec::with_capacity(convert::yuyv_row_bytes(width) * height as usize);
    for y in 0..height {
        for x in (0..width).step_by(2) {
            let luma = (16 + (x * 7 + y * 3) % 220) as u8;
            frame.extend_from_slice(&[
                luma,
                (x % 240) as u8 + 16,
                luma.wrapping_add(3),
                (y % 240) as u8 + 16,
            ]);
        }
    }
    frame
}

fn jpeg_frame(width: u32, height: u32) -> Vec<u8> {
    let image = image::RgbImage::from_fn(width, height, |x, y| {
        image::Rgb([
            (x * 255 / width) as u8,
            (y * 255 / height) as u8,
            ((x ^ y) & 0xFF) as u8,
        ])
    });
    let mut bytes = Vec::new();
    image
        .write_with_encoder(image::codecs::jpeg::JpegEncoder::new_with_quality(
            &mut bytes, 85,
        ))
        .unwrap();
    bytes
}

fn conversions(c: &mut Criterion) {
    let mut group = c.benchmark_group("convert");
    for (width, height) in [(640u32, 480u32), (1280, 720)] {
        let mut out = vec![0u8; convert::rgb_len(width, height).unwrap()];
        group.throughput(Throughput::Elements(u64::from(width * height)));

        let yuyv = yuyv_frame(width, height);
        group.bench_function(format!("yuyv_{width}x{height}"), |b| {
            b.iter(|| convert::yuyv_to_rgb(black_box(&yuyv), width, height, &mut out).unwrap())
        });

        let rgb = vec![0x5Au8; out.len()];
        group.bench_function(format!("rgb3_{width}x{height}"), |b| {
            b.iter(|| convert::rgb3_copy(black_box(&rgb), width, height, &mut out).unwrap())
        });

        let jpeg = jpeg_frame(width, height);
        group.bench_function(format!("mjpeg_{width}x{height}"), |b| {
            b.iter(|| convert::mjpeg_to_rgb(black_box(&jpeg), width, height, &mut out).unwrap())
        });
    }
    group.finish();
}

criterion_group!(benches, conversions);
criterion_main!(benches);
