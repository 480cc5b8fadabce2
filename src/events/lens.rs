//! Lens health: how much of the view is glass noise, how many blobs, and
//! whether the glass needs cleaning. The coverage comes from the frame's
//! noise mask where there is one (the restorer's glass model or pair
//! judgment), else from the record's `noise_fraction`.

use super::LensHealth;

/// When the glass counts as dirty.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LensSettings {
    /// Coverage above which the glass is dirty (`lens.dirty_fraction`).
    pub dirty_fraction: f64,
    /// How long the coverage must stay above it (and then below the clean
    /// mark) before `needs_cleaning` turns on (off), seconds.
    pub dirty_after_s: f64,
    /// The clean mark, as a fraction of `dirty_fraction`: the hysteresis.
    pub clean_ratio: f64,
    /// Blobs of fewer pixels are speckle, not counted.
    pub min_blob_px: u32,
    /// Blobs covering at least this fraction of the frame count as mud,
    /// smaller ones as drops (an opaque smear is large, a drop is small).
    pub mud_min_fraction: f64,
}

impl Default for LensSettings {
    fn default() -> Self {
        LensSettings {
            dirty_fraction: 0.05,
            dirty_after_s: 60.0,
            clean_ratio: 0.6,
            min_blob_px: 4,
            // A blob of radius 12 px in a 640x480 frame.
            mud_min_fraction: 0.0015,
        }
    }
}

/// Blobs of a mask: 8-connected components of its set pixels.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Blobs {
    pub drops: u32,
    pub mud: u32,
    /// Set pixels in all.
    pub pixels: u64,
}

/// Counts the blobs of `mask` (row-major, `width` wide, non-zero = set),
/// split into drops and mud by size.
pub fn count_blobs(mask: &[u8], width: usize, settings: &LensSettings) -> Blobs {
    let mut blobs = Blobs::default();
    if width == 0 || mask.is_empty() {
        return blobs;
    }
    let height = mask.len() / width;
    let mud_min_px = (settings.mud_min_fraction * (width * height) as f64).max(1.0);
    let mut visited = vec![false; width * height];
    let mut stack = Vec::new();
    for start in 0..width * height {
        if mask[start] == 0 || visited[start] {
            continue;
        }
        visited[start] = true;
        stack.push(start);
        let mut size = 0u64;
        while let Some(i) = stack.pop() {
            size += 1;
            let (x, y) = (i % width, i / width);
            for ny in y.saturating_sub(1)..=(y + 1).min(height - 1) {
                for nx in x.saturating_sub(1)..=(x + 1).min(width - 1) {
                    let n = ny * width + nx;
                    if mask[n] != 0 && !visited[n] {
                        visited[n] = true;
                        stack.push(n);
                    }
                }
            }
        }
        blobs.pixels += size;
        if size < settings.min_blob_px as u64 {
            continue;
        }
        if size as f64 >= mud_min_px {
            blobs.mud += 1;
        } else {
            blobs.drops += 1;
        }
    }
    blobs
}

/// What one frame said about the glass.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LensSample {
    /// Unix seconds.
    pub time: f64,
    pub coverage: f64,
    pub drops: u32,
    pub mud: u32,
    /// From a mask (`true`) or only a fraction.
    pub from_mask: bool,
}

/// Judges `needs_cleaning` over time, with hysteresis both ways.
#[derive(Debug, Clone)]
pub struct LensJudge {
    settings: LensSettings,
    camera: String,
    needs_cleaning: bool,
    since: Option<f64>,
    /// Since when the coverage has been on the other side of the mark that
    /// would flip the state.
    crossing_since: Option<f64>,
}

impl LensJudge {
    pub fn new(camera: &str, settings: LensSettings) -> Self {
        LensJudge {
            settings,
            camera: camera.to_string(),
            needs_cleaning: false,
            since: None,
            crossing_since: None,
        }
    }

    pub fn needs_cleaning(&self) -> bool {
        self.needs_cleaning
    }

    /// Takes one frame's sample; the health, and whether `needs_cleaning`
    /// flipped with it.
    pub fn observe(&mut self, sample: LensSample) -> (LensHealth, bool) {
        let s = &self.settings;
        let since = *self.since.get_or_insert(sample.time);
        let crossing = if self.needs_cleaning {
            sample.coverage < s.dirty_fraction * s.clean_ratio
        } else {
            sample.coverage > s.dirty_fraction
        };
        let mut flipped = false;
        if crossing {
            let from = *self.crossing_since.get_or_insert(sample.time);
            if sample.time - from >= s.dirty_after_s {
                self.needs_cleaning = !self.needs_cleaning;
                self.since = Some(sample.time);
                self.crossing_since = None;
                flipped = true;
            }
        } else {
            self.crossing_since = None;
        }
        let health = LensHealth {
            camera: self.camera.clone(),
            time: sample.time,
            coverage: sample.coverage,
            drops: sample.drops,
            mud: sample.mud,
            needs_cleaning: self.needs_cleaning,
            since: if flipped { sample.time } else { since },
            source: if sample.from_mask {
                "mask"
            } else {
                "noise_fraction"
            }
            .to_string(),
        };
        (health, flipped)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn disc(mask: &mut [u8], width: usize, cx: usize, cy: usize, r: usize) {
        let height = mask.len() / width;
        for y in cy.saturating_sub(r)..(cy + r + 1).min(height) {
            for x in cx.saturating_sub(r)..(cx + r + 1).min(width) {
                let (dx, dy) = (x as f64 - cx as f64, y as f64 - cy as f64);
                if dx * dx + dy * dy <= (r * r) as f64 {
                    mask[y * width + x] = 255;
                }
            }
        }
    }

    fn sample(time: f64, coverage: f64) -> LensSample {
        LensSample {
            time,
            coverage,
            drops: 0,
            mud: 0,
            from_mask: true,
        }
    }

    #[test]
    fn blobs_split_into_drops_and_mud_by_size() {
        let (w, h) = (640, 480);
        let mut mask = vec![0u8; w * h];
        disc(&mut mask, w, 50, 50, 6); // ~113 px: a drop
        disc(&mut mask, w, 200, 50, 8); // ~200 px: a drop
        disc(&mut mask, w, 400, 300, 20); // ~1250 px: mud (>= 461 px)
        mask[470 * w + 600] = 255; // one pixel: speckle
        let b = count_blobs(&mask, w, &LensSettings::default());
        assert_eq!((b.drops, b.mud), (2, 1));
        assert_eq!(b.pixels, mask.iter().filter(|&&v| v > 0).count() as u64);
    }

    #[test]
    fn diagonal_neighbours_are_one_blob() {
        let w = 10;
        let mut mask = vec![0u8; w * 10];
        for i in 0..6 {
            mask[i * w + i] = 255;
        }
        let b = count_blobs(&mask, w, &LensSettings::default());
        assert_eq!(b.drops + b.mud, 1);
    }

    #[test]
    fn needs_cleaning_waits_for_the_coverage_to_last_and_clears_with_hysteresis() {
        let s = LensSettings {
            dirty_after_s: 10.0,
            ..LensSettings::default()
        };
        let mut j = LensJudge::new("cam", s);
        // Dirty, but a clean frame in between restarts the wait.
        for t in 0..8 {
            assert!(!j.observe(sample(t as f64, 0.08)).1);
        }
        j.observe(sample(8.0, 0.01));
        for t in 9..19 {
            assert!(!j.observe(sample(t as f64, 0.08)).1, "at {t}");
        }
        let (health, flipped) = j.observe(sample(19.0, 0.08));
        assert!(flipped && health.needs_cleaning);
        assert_eq!(health.since, 19.0);
        // Between the marks (0.03 .. 0.05) it stays dirty however long.
        for t in 20..60 {
            let (h, f) = j.observe(sample(t as f64, 0.04));
            assert!(h.needs_cleaning && !f);
            assert_eq!(h.since, 19.0);
        }
        // Below the clean mark for the hold time: clean.
        for t in 60..70 {
            assert!(!j.observe(sample(t as f64, 0.01)).1);
        }
        let (health, flipped) = j.observe(sample(70.0, 0.01));
        assert!(flipped && !health.needs_cleaning);
    }

    proptest! {
        #[test]
        fn separate_discs_are_counted_one_each(
            n in 0usize..8,
            r in 2usize..9,
        ) {
            let w = 400;
            let mut mask = vec![0u8; w * 60];
            for i in 0..n {
                disc(&mut mask, w, 25 + 48 * i, 30, r);
            }
            let s = LensSettings { mud_min_fraction: 1.0, ..LensSettings::default() };
            let b = count_blobs(&mask, w, &s);
            prop_assert_eq!(b.drops as usize, n);
            prop_assert_eq!(b.mud, 0);
        }

        #[test]
        fn coverage_always_below_the_mark_never_needs_cleaning(
            coverages in proptest::collection::vec(0.0f64..0.05, 1..200),
        ) {
            let mut j = LensJudge::new("cam", LensSettings { dirty_after_s: 1.0, ..LensSettings::default() });
            for (t, c) in coverages.iter().enumerate() {
                prop_assert!(!j.observe(sample(t as f64, *c)).0.needs_cleaning);
            }
        }
    }
}
