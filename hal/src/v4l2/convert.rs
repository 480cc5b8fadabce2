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
    /// A side is zero or above [`MAX_SIDE`].
    #[error("frame size {width}x{height} is empty or too large")]
    BadSize {
        /// Pixels.
        width: u32,
        /// Pixels.
        height: u32,
    },
    /// The driver's bytes-per-line is less than one row of pixels needs.
    #[error("row stride {stride} is shorter than a {width}-pixel row ({row_bytes} bytes)")]
    BadStride {
        /// Pixels.
        width: u32,
        /// Bytes per line, as the driver reported it.
        stride: usize,
        /// Bytes one row of `width` pixels takes in the source format.
        row_bytes: usize,
    },
    /// The source buffer holds fewer bytes than its size and stride imply.
    #[error("frame has {got} bytes, {needed} needed")]
    ShortInput {
        /// Bytes.
        needed: usize,
        /// Bytes.
        got: usize,
    },
    /// The RGB8 output buffer is not exactly `width * height * 3` bytes.
    #[error("output buffer has {got} bytes, {needed} expected (width * height * 3)")]
    OutputSize {
        /// Bytes.
        needed: usize,
        /// Bytes.
        got: usize,
    },
    /// The JPEG decoder refused the frame; its message.
    #[error("corrupt JPEG frame: {0}")]
    Jpeg(String),
    /// The frame ends early; what is missing.
    #[error("MJPEG frame is cut short: {0}")]
    Truncated(&'static str),
    /// The JPEG header's size is not the negotiated one.
    #[error("JPEG frame is {got_width}x{got_height}, {width}x{height} expected")]
    JpegSize {
        /// Negotiated width, pixels.
        width: u32,
        /// Negotiated height, pixels.
        height: u32,
        /// Width in the JPEG header, pixels.
        got_width: u32,
        /// Height in the JPEG header, pixels.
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

/// Checks that a strided source holds the whole frame: every row but the
/// last is padded to `stride`.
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

/// The DC tables' values, the same for luminance and chrominance (the
/// difference categories 0..=11).
const DC_VALUES: [u8; 12] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11];

/// The standard Huffman tables of JPEG (ITU-T T.81 Annex K.3): per table,
/// its class/id byte, the count of codes of each length 1..=16, the values.
///
/// Hand-written on purpose: the `image` crate's JPEG decoder refuses a scan
/// without a DHT segment and has no way to be given default tables, and no
/// crate we keep inserts them. The tables are data copied from the
/// standard, and inserting them is one segment prepended to the frame.
const STD_HUFFMAN_TABLES: [(u8, [u8; 16], &[u8]); 4] = [
    // K.3: luminance DC.
    (
        0x00,
        [0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0],
        &DC_VALUES,
    ),
    // K.5: luminance AC.
    (
        0x10,
        [0, 2, 1, 3, 3, 2, 4, 3, 5, 5, 4, 4, 0, 0, 1, 0x7d],
        &[
            0x01, 0x02, 0x03, 0x00, 0x04, 0x11, 0x05, 0x12, 0x21, 0x31, 0x41, 0x06, 0x13, 0x51,
            0x61, 0x07, 0x22, 0x71, 0x14, 0x32, 0x81, 0x91, 0xa1, 0x08, 0x23, 0x42, 0xb1, 0xc1,
            0x15, 0x52, 0xd1, 0xf0, 0x24, 0x33, 0x62, 0x72, 0x82, 0x09, 0x0a, 0x16, 0x17, 0x18,
            0x19, 0x1a, 0x25, 0x26, 0x27, 0x28, 0x29, 0x2a, 0x34, 0x35, 0x36, 0x37, 0x38, 0x39,
            0x3a, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48, 0x49, 0x4a, 0x53, 0x54, 0x55, 0x56, 0x57,
            0x58, 0x59, 0x5a, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68, 0x69, 0x6a, 0x73, 0x74, 0x75,
            0x76, 0x77, 0x78, 0x79, 0x7a, 0x83, 0x84, 0x85, 0x86, 0x87, 0x88, 0x89, 0x8a, 0x92,
            0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9a, 0xa2, 0xa3, 0xa4, 0xa5, 0xa6, 0xa7,
            0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba, 0xc2, 0xc3,
            0xc4, 0xc5, 0xc6, 0xc7, 0xc8, 0xc9, 0xca, 0xd2, 0xd3, 0xd4, 0xd5, 0xd6, 0xd7, 0xd8,
            0xd9, 0xda, 0xe1, 0xe2, 0xe3, 0xe4, 0xe5, 0xe6, 0xe7, 0xe8, 0xe9, 0xea, 0xf1, 0xf2,
            0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8, 0xf9, 0xfa,
        ],
    ),
    // K.4: chrominance DC.
    (
        0x01,
        [0, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0],
        &DC_VALUES,
    ),
    // K.6: chrominance AC.
    (
        0x11,
        [0, 2, 1, 2, 4, 4, 3, 4, 7, 5, 4, 4, 0, 1, 2, 0x77],
        &[
            0x00, 0x01, 0x02, 0x03, 0x11, 0x04, 0x05, 0x21, 0x31, 0x06, 0x12, 0x41, 0x51, 0x07,
            0x61, 0x71, 0x13, 0x22, 0x32, 0x81, 0x08, 0x14, 0x42, 0x91, 0xa1, 0xb1, 0xc1, 0x09,
            0x23, 0x33, 0x52, 0xf0, 0x15, 0x62, 0x72, 0xd1, 0x0a, 0x16, 0x24, 0x34, 0xe1, 0x25,
            0xf1, 0x17, 0x18, 0x19, 0x1a, 0x26, 0x27, 0x28, 0x29, 0x2a, 0x35, 0x36, 0x37, 0x38,
            0x39, 0x3a, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48, 0x49, 0x4a, 0x53, 0x54, 0x55, 0x56,
            0x57, 0x58, 0x59, 0x5a, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68, 0x69, 0x6a, 0x73, 0x74,
            0x75, 0x76, 0x77, 0x78, 0x79, 0x7a, 0x82, 0x83, 0x84, 0x85, 0x86, 0x87, 0x88, 0x89,
            0x8a, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9a, 0xa2, 0xa3, 0xa4, 0xa5,
            0xa6, 0xa7, 0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba,
            0xc2, 0xc3, 0xc4, 0xc5, 0xc6, 0xc7, 0xc8, 0xc9, 0xca, 0xd2, 0xd3, 0xd4, 0xd5, 0xd6,
            0xd7, 0xd8, 0xd9, 0xda, 0xe2, 0xe3, 0xe4, 0xe5, 0xe6, 0xe7, 0xe8, 0xe9, 0xea, 0xf2,
            0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8, 0xf9, 0xfa,
        ],
    ),
];

/// What the marker segments before a JPEG's first scan say.
struct Layout {
    /// A DHT (define Huffman table) segment came before the scan.
    huffman_tables: bool,
    /// Where the first scan's entropy-coded data begins.
    scan_data: usize,
}

/// Walks the marker segments from SOI to the first SOS; `None` when the
/// bytes are not a JPEG or end before a scan begins.
fn layout(jpeg: &[u8]) -> Option<Layout> {
    if !jpeg.starts_with(&[0xFF, 0xD8]) {
        return None;
    }
    let mut huffman_tables = false;
    let mut i = 2;
    while i + 4 <= jpeg.len() {
        if jpeg[i] != 0xFF {
            return None;
        }
        let marker = jpeg[i + 1];
        // A fill byte before a marker.
        if marker == 0xFF {
            i += 1;
            continue;
        }
        let next = i + 2 + usize::from(u16::from_be_bytes([jpeg[i + 2], jpeg[i + 3]]));
        match marker {
            0xC4 => huffman_tables = true,
            0xDA => {
                return (next <= jpeg.len()).then_some(Layout {
                    huffman_tables,
                    scan_data: next,
                });
            }
            _ => {}
        }
        i = next;
    }
    None
}

/// Whether a JPEG defines Huffman tables before its first scan. A frame
/// too malformed to tell counts as having them: the decoder then reports
/// what is wrong with it.
fn has_huffman_tables(jpeg: &[u8]) -> bool {
    layout(jpeg).is_none_or(|l| l.huffman_tables)
}

/// Refuses a frame cut short: the decoder would fill the missing part
/// grey and call it a picture. A whole frame has a scan and, after it, the
/// EOI marker (`FF D9` cannot occur inside entropy-coded data, where every
/// `FF` is followed by `00` or a restart marker); cameras may pad after EOI.
fn check_complete(jpeg: &[u8]) -> Result<(), ConvertError> {
    if !jpeg.starts_with(&[0xFF, 0xD8]) {
        // Not a JPEG at all: the decoder says so.
        return Ok(());
    }
    let layout = layout(jpeg).ok_or(ConvertError::Truncated("it ends before its scan"))?;
    if jpeg[layout.scan_data..]
        .windows(2)
        .rev()
        .any(|w| w == [0xFF, 0xD9])
    {
        Ok(())
    } else {
        Err(ConvertError::Truncated(
            "no end-of-image marker after the scan",
        ))
    }
}

/// `jpeg` with the standard Huffman tables inserted after its SOI marker.
fn with_standard_huffman_tables(jpeg: &[u8]) -> Vec<u8> {
    let body: usize = STD_HUFFMAN_TABLES
        .iter()
        .map(|(_, _, values)| 17 + values.len())
        .sum();
    let mut out = Vec::with_capacity(jpeg.len() + 4 + body);
    out.extend_from_slice(&jpeg[..2]);
    out.extend_from_slice(&[0xFF, 0xC4]);
    // The segment length counts its own two bytes: 418 for these tables.
    out.extend_from_slice(&((body + 2) as u16).to_be_bytes());
    for (class_id, counts, values) in STD_HUFFMAN_TABLES {
        out.push(class_id);
        out.extend_from_slice(&counts);
        out.extend_from_slice(values);
    }
    out.extend_from_slice(&jpeg[2..]);
    out
}

/// One Motion-JPEG frame to RGB8. The frame must have the negotiated size
/// (checked from the header before anything is decoded, so a corrupt header
/// cannot make us allocate a huge image) and be whole: a frame cut short is
/// an error, not a partly grey picture. Grey JPEGs are expanded to RGB.
/// Webcam MJPEG often omits the Huffman tables (it relies on the standard
/// ones, as Motion-JPEG in AVI did); they are inserted when missing.
pub fn mjpeg_to_rgb(
    src: &[u8],
    width: u32,
    height: u32,
    out: &mut [u8],
) -> Result<(), ConvertError> {
    check_out(out, width, height)?;
    check_complete(src)?;
    let jpeg_err = |e: image::ImageError| ConvertError::Jpeg(e.to_string());
    let patched;
    let src = if has_huffman_tables(src) {
        src
    } else {
        patched = with_standard_huffman_tables(src);
        &patched
    };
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

    /// Drops every DHT (define Huffman table) segment, as UVC webcams do:
    /// their MJPEG frames rely on the standard tables of JPEG Annex K.
    fn strip_huffman_tables(jpeg: &[u8]) -> Vec<u8> {
        let mut out = jpeg[..2].to_vec();
        let mut i = 2;
        while i + 4 <= jpeg.len() && jpeg[i] == 0xFF {
            let marker = jpeg[i + 1];
            if marker == 0xDA {
                break; // start of scan: the rest is entropy-coded data
            }
            let len = usize::from(u16::from_be_bytes([jpeg[i + 2], jpeg[i + 3]]));
            if marker != 0xC4 {
                out.extend_from_slice(&jpeg[i..i + 2 + len]);
            }
            i += 2 + len;
        }
        out.extend_from_slice(&jpeg[i..]);
        out
    }

    #[test]
    fn mjpeg_without_huffman_tables_uses_the_standard_ones() {
        let img = test_image(64, 48);
        let full = encode_jpeg(&img);
        let stripped = strip_huffman_tables(&full);
        assert!(
            stripped.len() < full.len(),
            "the encoder wrote DHT segments"
        );
        assert!(has_huffman_tables(&full) && !has_huffman_tables(&stripped));
        let patched = with_standard_huffman_tables(&stripped);
        assert_eq!(patched.len(), stripped.len() + 2 + 418);
        assert!(has_huffman_tables(&patched));
        assert!(
            !stripped
                .windows(2)
                .take_while(|w| w != &[0xFF, 0xDA])
                .any(|w| w == [0xFF, 0xC4])
        );
        let mut with_tables = vec![0u8; 64 * 48 * 3];
        let mut without = vec![0u8; 64 * 48 * 3];
        mjpeg_to_rgb(&full, 64, 48, &mut with_tables).unwrap();
        mjpeg_to_rgb(&stripped, 64, 48, &mut without).unwrap();
        assert_eq!(with_tables, without);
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
            Err(ConvertError::Truncated(_))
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

    #[test]
    fn truncated_mjpeg_frames_are_refused() {
        // Issue 14 #1: a frame cut after its scan header, or at 10 % or 50 %
        // of its bytes, used to decode into a flat grey picture.
        let img = test_image(64, 48);
        let whole = encode_jpeg(&img);
        let scan = layout(&whole).unwrap().scan_data;
        let mut out = vec![0u8; 64 * 48 * 3];
        for cut in [
            whole.len() / 10,
            scan - 1,
            scan,
            scan + 1,
            whole.len() / 2,
            whole.len() * 9 / 10,
            whole.len() - 2,
            whole.len() - 1,
        ] {
            let e = mjpeg_to_rgb(&whole[..cut], 64, 48, &mut out).unwrap_err();
            assert!(
                matches!(e, ConvertError::Truncated(_)),
                "cut at {cut} of {}: {e}",
                whole.len()
            );
        }
        // Webcams tables stripped, then cut: still refused.
        let stripped = strip_huffman_tables(&whole);
        let e = mjpeg_to_rgb(&stripped[..stripped.len() / 2], 64, 48, &mut out).unwrap_err();
        assert!(matches!(e, ConvertError::Truncated(_)), "{e}");
        // Padding after EOI, as some drivers' bytesused include, is fine.
        let mut padded = whole.clone();
        padded.extend([0u8; 64]);
        mjpeg_to_rgb(&padded, 64, 48, &mut out).unwrap();
        let mut whole_out = vec![0u8; 64 * 48 * 3];
        mjpeg_to_rgb(&whole, 64, 48, &mut whole_out).unwrap();
        assert_eq!(out, whole_out);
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

        /// Any frame cut before its end-of-image marker is refused as cut
        /// short: never a partly grey picture.
        #[test]
        fn every_cut_frame_is_refused(cut in any::<prop::sample::Index>()) {
            let whole = encode_jpeg(&test_image(24, 16));
            let cut = cut.index(whole.len() - 1);
            let mut out = vec![0u8; 24 * 16 * 3];
            let e = mjpeg_to_rgb(&whole[..cut], 24, 16, &mut out).unwrap_err();
            prop_assert!(matches!(e, ConvertError::Truncated(_) | ConvertError::Jpeg(_)), "{}", e);
            prop_assert!(!e.to_string().is_empty());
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
