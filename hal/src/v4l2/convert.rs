//! Wire formats to RGB8: pure functions over flat buffers.
//!
//! Every function writes exactly `width * height * 3` bytes into `out` and
//! checks all sizes first, so a short or odd-sized buffer from a driver is an
//! error, never a panic.

use std::io::Cursor;

use image::{ColorType, ImageDecoder, codecs::jpeg::JpegDecoder};

/// Why a frame could not be converted.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ConvertError {
    #[error("frame size {width}x{height} is empty or too large")]
    BadSize { width: u32, height: u32 },
    #[error("row stride {stride} is shorter than a {width}-pixel row ({row_bytes} bytes)")]
    BadStride {
        width: u32,
        stride: usize,
        row_bytes: usize,
    },
    #[error("frame has {got} bytes, {needed} needed")]
    ShortInput { needed: usize, got: usize },
    #[error("output buffer has {got} bytes, {needed} expected (width * height * 3)")]
    OutputSize { needed: usize, got: usize },
    #[error("corrupt JPEG frame: {0}")]
    Jpeg(String),
    #[error("JPEG frame is {got_width}x{got_height}, {width}x{height} expected")]
    JpegSize {
        width: u32,
        height: u32,
        got_width: u32,
        got_height: u32,
    },
}

/// Largest accepted side; far beyond any surveillance camera, small enough
/// that `width * height * 3` cannot overflow.
pub const MAX_SIDE: u32 = 1 << 15;

/// Bytes of an RGB8 frame of this size.
pub fn rgb_len(width: u32, height: u32) -> Result<usize, ConvertError> {
    if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
        return Err(ConvertError::BadSize { width, height });
    }
    Ok(width as usize * height as usize * 3)
}

/// Bytes of one packed YUYV row: pixels come in pairs sharing U and V, so an
/// odd width still occupies a whole last pair.
pub fn yuyv_row_bytes(width: u32) -> usize {
    (width as usize).div_ceil(2) * 4
}

fn check_out(out: &[u8], width: u32, height: u32) -> Result<usize, ConvertError> {
    let needed = rgb_len(width, height)?;
    if out.len() != needed {
        return Err(ConvertError::OutputSize {
            needed,
            got: out.len(),
        });
    }
    Ok(needed)
}

/// Checks a strided source and returns the bytes it must hold: every row but
/// the last is padded to `stride`.
fn check_strided(
    src: &[u8],
    width: u32,
    height: u32,
    stride: usize,
    row_bytes: usize,
) -> Result<(), ConvertError> {
    if stride < row_bytes {
        return Err(ConvertError::BadStride {
            width,
            stride,
            row_bytes,
        });
    }
    let needed = stride
        .checked_mul(height as usize - 1)
        .and_then(|n| n.checked_add(row_bytes))
        .ok_or(ConvertError::BadSize { width, height })?;
    if src.len() < needed {
        return Err(ConvertError::ShortInput {
            needed,
            got: src.len(),
        });
    }
    Ok(())
}

#[inline]
fn clamp_u8(v: i32) -> u8 {
    v.clamp(0, 255) as u8
}

/// The chroma parts of R, G and B for one pixel pair (see [`ycc_pixel`]).
#[inline]
fn chroma_terms(u: u8, v: u8) -> (i32, i32, i32) {
    let u = i32::from(u) - 128;
    let v = i32::from(v) - 128;
    (409 * v, -100 * u - 208 * v, 516 * u)
}

/// One BT.601 limited-range pixel (Y 16–235, Cb/Cr 16–240) to RGB, given the
/// chroma terms already scaled. Fixed point with 8 fractional bits:
/// 298/256 = 255/219, 409/256 = 1.596, 100/256 = 0.392, 208/256 = 0.813,
/// 516/256 = 2.017.
#[inline]
fn ycc_pixel(y: u8, (r_uv, g_uv, b_uv): (i32, i32, i32)) -> [u8; 3] {
    let luma = 298 * (i32::from(y) - 16) + 128;
    [
        clamp_u8((luma + r_uv) >> 8),
        clamp_u8((luma + g_uv) >> 8),
        clamp_u8((luma + b_uv) >> 8),
    ]
}

/// Packed YUYV (Y0 U Y1 V per pixel pair), rows of [`yuyv_row_bytes`], to
/// RGB8 by BT.601 limited range.
pub fn yuyv_to_rgb(
    src: &[u8],
    width: u32,
    height: u32,
    out: &mut [u8],
) -> Result<(), ConvertError> {
    yuyv_to_rgb_strided(src, width, height, yuyv_row_bytes(width), out)
}

/// As [`yuyv_to_rgb`], with rows `stride` bytes apart (V4L2 `bytesperline`).
pub fn yuyv_to_rgb_strided(
    src: &[u8],
    width: u32,
    height: u32,
    stride: usize,
    out: &mut [u8],
) -> Result<(), ConvertError> {
    check_out(out, width, height)?;
    let row_bytes = yuyv_row_bytes(width);
    check_strided(src, width, height, stride, row_bytes)?;
    let out_row_bytes = width as usize * 3;
    for (y, out_row) in out.chunks_exact_mut(out_row_bytes).enumerate() {
        let row = &src[y * stride..y * stride + row_bytes];
        let mut pairs = out_row.chunks_exact_mut(6);
        for (pair, px) in row.chunks_exact(4).zip(&mut pairs) {
            let chroma = chroma_terms(pair[1], pair[3]);
            px[..3].copy_from_slice(&ycc_pixel(pair[0], chroma));
            px[3..].copy_from_slice(&ycc_pixel(pair[2], chroma));
        }
        // An odd width leaves one pixel: the first half of the last pair.
        let last = pairs.into_remainder();
        if !last.is_empty() {
            let pair = &row[row_bytes - 4..];
            last.copy_from_slice(&ycc_pixel(pair[0], chroma_terms(pair[1], pair[3])));
        }
    }
    Ok(())
}

/// Packed RGB 8:8:8 (V4L2 `RGB3`) rows of `width * 3` bytes: a checked copy.
pub fn rgb3_copy(src: &[u8], width: u32, height: u32, out: &mut [u8]) -> Result<(), ConvertError> {
    rgb3_copy_strided(src, width, height, width as usize * 3, out)
}

/// As [`rgb3_copy`], with rows `stride` bytes apart.
pub fn rgb3_copy_strided(
    src: &[u8],
    width: u32,
    height: u32,
    stride: usize,
    out: &mut [u8],
) -> Result<(), ConvertError> {
    check_out(out, width, height)?;
    let row_bytes = width as usize * 3;
    check_strided(src, width, height, stride, row_bytes)?;
    for (y, out_row) in out.chunks_exact_mut(row_bytes).enumerate() {
        out_row.copy_from_slice(&src[y * stride..y * stride + row_bytes]);
    }
    Ok(())
}

/// One Motion-JPEG frame to RGB8. The frame must have the negotiated size
/// (checked from the header before anything is decoded, so a corrupt header
/// cannot make us allocate a huge image). Grey JPEGs are expanded to RGB.
/// Webcam MJPEG often omits the Huffman tables; the decoder then uses the
/// standard ones.
pub fn mjpeg_to_rgb(
    src: &[u8],
    width: u32,
    height: u32,
    out: &mut [u8],
) -> Result<(), ConvertError> {
    check_out(out, width, height)?;
    let jpeg_err = |e: image::ImageError| ConvertError::Jpeg(e.to_string());
    let decoder = JpegDecoder::new(Cursor::new(src)).map_err(jpeg_err)?;
    let (got_width, got_height) = decoder.dimensions();
    if (got_width, got_height) != (width, height) {
        return Err(ConvertError::JpegSize {
            width,
            height,
            got_width,
            got_height,
        });
    }
    match decoder.color_type() {
        ColorType::Rgb8 => decoder.read_image(out).map_err(jpeg_err),
        ColorType::L8 => {
            let mut grey = vec![0u8; width as usize * height as usize];
            decoder.read_image(&mut grey).map_err(jpeg_err)?;
            for (px, &g) in out.chunks_exact_mut(3).zip(&grey) {
                px.fill(g);
            }
            Ok(())
        }
        other => Err(ConvertError::Jpeg(format!(
            "unsupported colour type {other:?}"
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The BT.601 limited-range equations in floating point, as published:
    /// R = 1.164(Y-16) + 1.596(Cr-128), G = 1.164(Y-16) - 0.392(Cb-128) -
    /// 0.813(Cr-128), B = 1.164(Y-16) + 2.017(Cb-128).
    fn reference(y: u8, u: u8, v: u8) -> [f64; 3] {
        let c = 255.0 / 219.0 * (f64::from(y) - 16.0);
        let d = f64::from(u) - 128.0;
        let e = f64::from(v) - 128.0;
        [c + 1.596 * e, c - 0.392 * d - 0.813 * e, c + 2.017 * d].map(|x| x.clamp(0.0, 255.0))
    }

    fn one_pair(y0: u8, u: u8, y1: u8, v: u8) -> [u8; 6] {
        let mut out = [0u8; 6];
        yuyv_to_rgb(&[y0, u, y1, v], 2, 1, &mut out).unwrap();
        out
    }

    #[test]
    fn black_and_white_levels() {
        // Limited range: Y=16 is black, Y=235 is full white; beyond clamps.
        assert_eq!(one_pair(16, 128, 235, 128), [0, 0, 0, 255, 255, 255]);
        assert_eq!(one_pair(0, 128, 255, 128), [0, 0, 0, 255, 255, 255]);
        // Mid grey: (126 - 16) * 255 / 219 = 128.08.
        assert_eq!(one_pair(126, 128, 126, 128), [128; 6]);
    }

    #[test]
    fn colour_bars() {
        // 100% colour bars in BT.601 limited-range YCbCr (ITU-R BT.801) and the
        // RGB they encode.
        let bars: [(&str, [u8; 3], [u8; 3]); 8] = [
            ("white", [235, 128, 128], [255, 255, 255]),
            ("yellow", [210, 16, 146], [255, 255, 0]),
            ("cyan", [170, 166, 16], [0, 255, 255]),
            ("green", [145, 54, 34], [0, 255, 0]),
            ("magenta", [106, 202, 222], [255, 0, 255]),
            ("red", [81, 90, 240], [255, 0, 0]),
            ("blue", [41, 240, 110], [0, 0, 255]),
            ("black", [16, 128, 128], [0, 0, 0]),
        ];
        for (name, [y, u, v], rgb) in bars {
            let got = one_pair(y, u, y, v);
            for (c, (&g, &want)) in got[..3].iter().zip(&rgb).enumerate() {
                assert!(
                    g.abs_diff(want) <= 2,
                    "{name} channel {c}: got {g}, want {want}"
                );
            }
            assert_eq!(
                got[..3],
                got[3..],
                "{name}: both pixels of a pair share chroma"
            );
        }
    }

    #[test]
    fn pair_shares_chroma_but_not_luma() {
        // 75% yellow bar (Y=162 Cb=44 Cr=142) next to a 75% white pixel
        // would need other chroma; here both have the yellow chroma.
        let out = one_pair(162, 44, 180, 142);
        let [r0, g0, b0] = reference(162, 44, 142);
        let [r1, g1, b1] = reference(180, 44, 142);
        for (got, want) in out.iter().zip([r0, g0, b0, r1, g1, b1]) {
            assert!((f64::from(*got) - want).abs() <= 1.0, "{out:?}");
        }
    }

    #[test]
    fn odd_width_and_stride() {
        // 3x2 image, rows padded to 12 bytes (stride 12 > 8 packed bytes).
        #[rustfmt::skip]
        let src = [
            16, 128, 235, 128,   81, 90, 0, 240,   9, 9, 9, 9,
            235, 128, 16, 128,   41, 240, 0, 110,
        ];
        let mut out = [0u8; 18];
        yuyv_to_rgb_strided(&src, 3, 2, 12, &mut out).unwrap();
        assert_eq!(out[..6], [0, 0, 0, 255, 255, 255]);
        assert!(
            out[6] >= 253 && out[7] <= 2 && out[8] <= 2,
            "red: {:?}",
            &out[6..9]
        );
        assert_eq!(out[9..15], [255, 255, 255, 0, 0, 0]);
        assert!(
            out[15] <= 2 && out[16] <= 2 && out[17] >= 253,
            "blue: {:?}",
            &out[15..]
        );
    }

    #[test]
    fn size_errors() {
        let mut out = [0u8; 12];
        assert_eq!(
            yuyv_to_rgb(&[0; 7], 2, 2, &mut out),
            Err(ConvertError::ShortInput { needed: 8, got: 7 })
        );
        assert_eq!(
            yuyv_to_rgb(&[0; 8], 2, 2, &mut out[..11]),
            Err(ConvertError::OutputSize {
                needed: 12,
                got: 11
            })
        );
        assert!(matches!(
            yuyv_to_rgb(&[0; 8], 0, 2, &mut out),
            Err(ConvertError::BadSize { .. })
        ));
        assert!(matches!(
            yuyv_to_rgb_strided(&[0; 8], 2, 2, 3, &mut out),
            Err(ConvertError::BadStride {
                stride: 3,
                row_bytes: 4,
                ..
            })
        ));
        assert!(matches!(
            rgb3_copy(&[0; 11], 2, 2, &mut out),
            Err(ConvertError::ShortInput { .. })
        ));
    }

    #[test]
    fn rgb3_copy_drops_padding() {
        let src = [1, 2, 3, 4, 5, 6, 0xEE, 0xEE, 7, 8, 9, 10, 11, 12];
        let mut out = [0u8; 12];
        rgb3_copy_strided(&src, 2, 2, 8, &mut out).unwrap();
        assert_eq!(out, [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]);
        rgb3_copy(&out.clone(), 2, 2, &mut out).unwrap();
    }

    fn encode_jpeg(img: &image::RgbImage) -> Vec<u8> {
        let mut bytes = Vec::new();
        let encoder = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 95);
        img.write_with_encoder(encoder).unwrap();
        bytes
    }

    fn test_image(width: u32, height: u32) -> image::RgbImage {
        // Smooth colour ramps: JPEG reproduces them to within a few levels.
        image::RgbImage::from_fn(width, height, |x, y| {
            image::Rgb([(x * 255 / width) as u8, (y * 255 / height) as u8, 128])
        })
    }

    #[test]
    fn mjpeg_round_trip() {
        let img = test_image(64, 48);
        let mut out = vec![0u8; 64 * 48 * 3];
        mjpeg_to_rgb(&encode_jpeg(&img), 64, 48, &mut out).unwrap();
        let worst = img
            .as_raw()
            .iter()
            .zip(&out)
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap();
        assert!(worst <= 12, "worst channel error {worst}");
    }

    #[test]
    fn mjpeg_grey_expands_to_rgb() {
        let grey = image::GrayImage::from_fn(16, 8, |x, _| image::Luma([(x * 16) as u8]));
        let mut bytes = Vec::new();
        grey.write_with_encoder(image::codecs::jpeg::JpegEncoder::new_with_quality(
            &mut bytes, 100,
        ))
        .unwrap();
        let mut out = vec![0u8; 16 * 8 * 3];
        mjpeg_to_rgb(&bytes, 16, 8, &mut out).unwrap();
        for (i, px) in out.chunks_exact(3).enumerate() {
            assert!(
                px[0] == px[1] && px[1] == px[2],
                "pixel {i} not grey: {px:?}"
            );
            assert!(
                px[0].abs_diff(((i % 16) * 16) as u8) <= 4,
                "pixel {i}: {px:?}"
            );
        }
    }

    #[test]
    fn mjpeg_errors() {
        let mut out = vec![0u8; 64 * 48 * 3];
        assert!(matches!(
            mjpeg_to_rgb(b"not a jpeg", 64, 48, &mut out),
            Err(ConvertError::Jpeg(_))
        ));
        assert!(matches!(
            mjpeg_to_rgb(&[], 64, 48, &mut out),
            Err(ConvertError::Jpeg(_))
        ));
        let bytes = encode_jpeg(&test_image(64, 48));
        assert!(matches!(
            mjpeg_to_rgb(&bytes[..20], 64, 48, &mut out),
            Err(ConvertError::Jpeg(_))
        ));
        let mut small = vec![0u8; 32 * 48 * 3];
        assert_eq!(
            mjpeg_to_rgb(&bytes, 32, 48, &mut small),
            Err(ConvertError::JpegSize {
                width: 32,
                height: 48,
                got_width: 64,
                got_height: 48
            })
        );
    }

    proptest! {
        #[test]
        fn yuyv_matches_float_reference(y0: u8, u: u8, y1: u8, v: u8) {
            let out = one_pair(y0, u, y1, v);
            let want = [reference(y0, u, v), reference(y1, u, v)].concat();
            for (got, want) in out.iter().zip(want) {
                prop_assert!((f64::from(*got) - want).abs() <= 1.0, "{:?} vs {:?}", out, want);
            }
        }

        #[test]
        fn conversions_never_panic(
            src in proptest::collection::vec(any::<u8>(), 0..400),
            width in 0u32..20,
            height in 0u32..20,
            pad in 0usize..6,
            out_delta in -2i64..3,
        ) {
            let out_len = (width as i64 * height as i64 * 3 + out_delta).max(0) as usize;
            let mut out = vec![0u8; out_len];
            let ok_len = rgb_len(width, height).is_ok_and(|n| n == out_len);
            let yuyv = yuyv_to_rgb_strided(&src, width, height, yuyv_row_bytes(width) + pad, &mut out);
            let rgb = rgb3_copy_strided(&src, width, height, width as usize * 3 + pad, &mut out);
            let jpeg = mjpeg_to_rgb(&src, width, height, &mut out);
            if !ok_len {
                prop_assert!(yuyv.is_err() && rgb.is_err() && jpeg.is_err());
            }
            let needed = (yuyv_row_bytes(width) + pad) * (height as usize).saturating_sub(1)
                + yuyv_row_bytes(width);
            if ok_len {
                prop_assert_eq!(yuyv.is_ok(), src.len() >= needed);
            }
        }

        #[test]
        fn corrupted_jpeg_never_panics(
            flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8),
            cut in any::<prop::sample::Index>(),
        ) {
            let mut bytes = encode_jpeg(&test_image(24, 16));
            for (at, value) in flips {
                let i = at.index(bytes.len());
                bytes[i] = value;
            }
            bytes.truncate(cut.index(bytes.len()) + 1);
            let mut out = vec![0u8; 24 * 16 * 3];
            let _ = mjpeg_to_rgb(&bytes, 24, 16, &mut out);
        }
    }
}
