//! Four f32 lanes, for the per-pixel loops that do R, G and B (and a spare
//! fourth lane) at once: bilinear resampling, box filtering.
//!
//! On x86-64 a [`F4`] is an SSE2 register. SSE2 is part of the x86-64
//! baseline, so nothing is detected at run time; the `unsafe` blocks are
//! there only because Rust asks for one around every `std::arch` intrinsic,
//! and no intrinsic here touches memory except the store into a local array.
//! Elsewhere a [`F4`] is an array, which the compiler maps onto NEON or
//! scalars. Written out because the compiler, left alone, splits three
//! channels into a pair and a scalar.

use std::ops::{Add, Mul, Sub};

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64 as arch;

/// Four f32 lanes.
#[derive(Clone, Copy, Debug)]
pub struct F4(
    #[cfg(target_arch = "x86_64")] arch::__m128,
    #[cfg(not(target_arch = "x86_64"))] [f32; 4],
);

#[cfg(target_arch = "x86_64")]
impl F4 {
    #[inline(always)]
    pub fn splat(v: f32) -> F4 {
        // SAFETY: SSE2 is always present on x86-64; no memory is accessed.
        F4(unsafe { arch::_mm_set1_ps(v) })
    }

    /// The first four values of `s` (which must hold at least four).
    #[inline(always)]
    pub fn load(s: &[f32]) -> F4 {
        let a: &[f32; 4] = s[..4].try_into().unwrap();
        // SAFETY: `a` is four readable f32; the load is unaligned.
        F4(unsafe { arch::_mm_loadu_ps(a.as_ptr()) })
    }

    /// Lanes 0–2 kept, lane 3 zeroed, without a trip through memory (which
    /// would stall: four narrow stores read back as one wide load).
    #[inline(always)]
    pub fn rgb(self) -> F4 {
        // SAFETY: SSE2 is always present on x86-64; no memory is accessed.
        unsafe {
            let keep = arch::_mm_castsi128_ps(arch::_mm_set_epi32(0, -1, -1, -1));
            F4(arch::_mm_and_ps(self.0, keep))
        }
    }

    /// Four bytes as four lanes.
    #[inline(always)]
    pub fn from_bytes(b: [u8; 4]) -> F4 {
        // SAFETY: SSE2 is always present on x86-64; no memory is accessed.
        unsafe {
            let zero = arch::_mm_setzero_si128();
            let v = arch::_mm_cvtsi32_si128(i32::from_le_bytes(b));
            let v = arch::_mm_unpacklo_epi16(arch::_mm_unpacklo_epi8(v, zero), zero);
            F4(arch::_mm_cvtepi32_ps(v))
        }
    }

    #[inline(always)]
    pub fn to_array(self) -> [f32; 4] {
        let mut out = [0.0f32; 4];
        // SAFETY: `out` is four writable f32; the store is unaligned.
        unsafe { arch::_mm_storeu_ps(out.as_mut_ptr(), self.0) };
        out
    }

    /// The lanes rounded to the nearest byte (ties to even), clamped to
    /// 0–255; NaN gives 0.
    #[inline(always)]
    pub fn to_bytes(self) -> [u8; 4] {
        // SAFETY: SSE2 is always present on x86-64; no memory is accessed.
        // Rounding follows MXCSR, round-to-nearest-even unless changed.
        // `min(255, v)` keeps NaN (the second operand wins when unordered)
        // and bounds the rest below i32 overflow; NaN then converts to
        // i32::MIN, which the saturating packs take to 0.
        unsafe {
            let v = arch::_mm_min_ps(arch::_mm_set1_ps(255.0), self.0);
            let i = arch::_mm_cvtps_epi32(v);
            let w = arch::_mm_packs_epi32(i, i);
            let b = arch::_mm_packus_epi16(w, w);
            arch::_mm_cvtsi128_si32(b).to_le_bytes()
        }
    }
}

#[cfg(target_arch = "x86_64")]
macro_rules! lanewise {
    ($trait:ident, $method:ident, $intrinsic:ident) => {
        impl $trait for F4 {
            type Output = F4;
            #[inline(always)]
            fn $method(self, rhs: F4) -> F4 {
                // SAFETY: SSE2 is always present on x86-64; no memory is accessed.
                F4(unsafe { arch::$intrinsic(self.0, rhs.0) })
            }
        }
    };
}

#[cfg(target_arch = "x86_64")]
lanewise!(Add, add, _mm_add_ps);
#[cfg(target_arch = "x86_64")]
lanewise!(Sub, sub, _mm_sub_ps);
#[cfg(target_arch = "x86_64")]
lanewise!(Mul, mul, _mm_mul_ps);

#[cfg(not(target_arch = "x86_64"))]
impl F4 {
    #[inline(always)]
    pub fn splat(v: f32) -> F4 {
        F4([v; 4])
    }

    #[inline(always)]
    pub fn load(s: &[f32]) -> F4 {
        F4(s[..4].try_into().unwrap())
    }

    #[inline(always)]
    pub fn rgb(self) -> F4 {
        F4([self.0[0], self.0[1], self.0[2], 0.0])
    }

    #[inline(always)]
    pub fn from_bytes(b: [u8; 4]) -> F4 {
        F4(b.map(f32::from))
    }

    #[inline(always)]
    pub fn to_array(self) -> [f32; 4] {
        self.0
    }

    /// The lanes rounded to the nearest byte (ties to even), clamped to
    /// 0–255; NaN gives 0.
    #[inline(always)]
    pub fn to_bytes(self) -> [u8; 4] {
        self.0.map(super::to_u8)
    }
}

#[cfg(not(target_arch = "x86_64"))]
macro_rules! lanewise {
    ($trait:ident, $method:ident, $op:tt) => {
        impl $trait for F4 {
            type Output = F4;
            #[inline(always)]
            fn $method(self, rhs: F4) -> F4 {
                F4(std::array::from_fn(|k| self.0[k] $op rhs.0[k]))
            }
        }
    };
}

#[cfg(not(target_arch = "x86_64"))]
lanewise!(Add, add, +);
#[cfg(not(target_arch = "x86_64"))]
lanewise!(Sub, sub, -);
#[cfg(not(target_arch = "x86_64"))]
lanewise!(Mul, mul, *);

impl F4 {
    /// The pixel at the start of `s` (interleaved RGB, at least three
    /// values), lane 3 zero.
    #[inline(always)]
    pub fn load_rgb(s: &[f32]) -> F4 {
        match s.get(..4) {
            Some(four) => F4::load(four).rgb(),
            None => F4::load(&[s[0], s[1], s[2], 0.0]),
        }
    }

    /// Lanes 0 + 1 + 2.
    #[inline(always)]
    pub fn sum3(self) -> f32 {
        let a = self.to_array();
        a[0] + a[1] + a[2]
    }

    /// Linear interpolation `self + t·(other − self)`.
    #[inline(always)]
    pub fn lerp(self, other: F4, t: F4) -> F4 {
        self + t * (other - self)
    }
}

/// `v` truncated toward zero, for `v` within i32's range; any other input
/// (NaN included) gives some value, never undefined behaviour. Callers test
/// the range first. One instruction, where `as i32` adds fix-ups for NaN
/// and saturation that the compiler cannot prove unneeded.
#[inline(always)]
pub fn truncate(v: f32) -> i32 {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: SSE is part of x86-64; no memory is accessed.
    return unsafe { arch::_mm_cvttss_si32(arch::_mm_set_ss(v)) };
    #[cfg(not(target_arch = "x86_64"))]
    return v as i32;
}

/// Fills an interleaved RGB row with `px(x)` for each of its pixels, four
/// lanes a pixel: the fourth lands on the next pixel's red, which that pixel
/// then overwrites, and the last pixel writes three. `px` is called at one
/// place only, so that the compiler inlines it; the last pixel's store is
/// element by element, so that the two stores do not merge into a `memcpy`
/// call of variable size.
#[inline(always)]
pub fn fill_rgb_row(row: &mut [f32], mut px: impl FnMut(usize) -> [f32; 4]) {
    let w = row.len() / 3;
    for x in 0..w {
        let v = px(x);
        if x + 1 < w {
            row[3 * x..3 * x + 4].copy_from_slice(&v);
        } else {
            row[3 * x] = v[0];
            row[3 * x + 1] = v[1];
            row[3 * x + 2] = v[2];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_get_three_channels_a_pixel() {
        let mut row = [0.0f32; 9];
        fill_rgb_row(&mut row, |x| {
            [x as f32, 10.0 + x as f32, 20.0 + x as f32, -1.0]
        });
        assert_eq!(row, [0.0, 10.0, 20.0, 1.0, 11.0, 21.0, 2.0, 12.0, 22.0]);
    }

    #[test]
    fn lanes_compute_lanewise() {
        let a = F4::load(&[1.0, 2.0, 3.0, 4.0, 99.0]);
        let b = F4::from_bytes([10, 20, 30, 255]);
        assert_eq!((a + b).to_array(), [11.0, 22.0, 33.0, 259.0]);
        assert_eq!((b - a).to_array(), [9.0, 18.0, 27.0, 251.0]);
        assert_eq!((a * F4::splat(0.5)).to_array(), [0.5, 1.0, 1.5, 2.0]);
        assert_eq!(a.rgb().to_array(), [1.0, 2.0, 3.0, 0.0]);
        assert_eq!(
            F4::load_rgb(&[5.0, 6.0, 7.0]).to_array(),
            [5.0, 6.0, 7.0, 0.0]
        );
        assert_eq!(
            F4::load_rgb(&[5.0, 6.0, 7.0, 8.0]).to_array(),
            [5.0, 6.0, 7.0, 0.0]
        );
        assert_eq!(a.sum3(), 6.0);
        assert_eq!(
            a.lerp(b, F4::splat(0.25)).to_array(),
            [3.25, 6.5, 9.75, 66.75]
        );
    }

    #[test]
    fn truncation_agrees_with_a_cast_in_range() {
        for v in [0.0f32, 0.25, 0.999, 1.0, 7.5, 1279.99, 2e9, -0.5, -3.7] {
            assert_eq!(truncate(v), v as i32, "{v}");
        }
    }

    #[test]
    fn bytes_round_and_saturate_like_to_u8() {
        for v in [
            0.0,
            0.49,
            0.5,
            1.5,
            2.5,
            127.6,
            254.5,
            255.4,
            300.0,
            -7.0,
            f32::NAN,
            1e12,
        ] {
            let want = super::super::to_u8(v);
            assert_eq!(F4::splat(v).to_bytes(), [want; 4], "{v}");
        }
    }
}
