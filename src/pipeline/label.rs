//! Connected-component labelling (8-connectivity) with region statistics.

/// A labelled region.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Blob {
    pub pixels: u32,
    pub x0: u32,
    pub y0: u32,
    pub x1: u32,
    pub y1: u32,
}

impl Blob {
    /// `[x, y, w, h]`.
    pub fn bbox(&self) -> [u32; 4] {
        [
            self.x0,
            self.y0,
            self.x1 - self.x0 + 1,
            self.y1 - self.y0 + 1,
        ]
    }
}

/// The labelled regions of a mask: the label image (0 = none, `k + 1` for
/// `blobs[k]`), one [`Blob`] per label, and the frame size they cover.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Regions {
    pub labels: Vec<u32>,
    pub blobs: Vec<Blob>,
    pub width: usize,
    pub height: usize,
}

impl Regions {
    /// The label of region `k`.
    pub fn id(k: usize) -> u32 {
        k as u32 + 1
    }
}

fn find(parent: &mut [u32], mut a: u32) -> u32 {
    while parent[a as usize] != a {
        let p = parent[a as usize];
        parent[a as usize] = parent[p as usize];
        a = p;
    }
    a
}

/// A horizontal run of set pixels, `x0..x1` (exclusive) on row `y`, with its
/// provisional label.
#[derive(Debug, Clone, Copy)]
struct Run {
    y: u32,
    x0: u32,
    x1: u32,
    label: u32,
}

/// Appends the runs of set pixels of `row` (row number `y`) to `runs`. Masks
/// are mostly empty, so zeros are skipped eight bytes at a time.
fn find_runs(row: &[u8], y: u32, runs: &mut Vec<Run>) {
    // Most rows hold none: the OR of the whole row (it vectorises) first.
    if row.iter().fold(0u8, |a, &v| a | v) == 0 {
        return;
    }
    let w = row.len();
    let mut x = 0;
    while x < w {
        while x + 32 <= w && row[x..x + 32].iter().fold(0u8, |a, &v| a | v) == 0 {
            x += 32;
        }
        while x + 8 <= w && u64::from_ne_bytes(row[x..x + 8].try_into().unwrap()) == 0 {
            x += 8;
        }
        while x < w && row[x] == 0 {
            x += 1;
        }
        if x == w {
            break;
        }
        let start = x;
        while x < w && row[x] != 0 {
            x += 1;
        }
        runs.push(Run {
            y,
            x0: start as u32,
            x1: x as u32,
            label: 0,
        });
    }
}

/// Labels the non-zero pixels of `mask` into `labels` (0 = background,
/// regions 1..=n in raster order of their first pixel) and returns the
/// regions, index `k` describing label `k + 1`.
///
/// Works on runs: each row's runs are merged (union-find) with the runs of
/// the row above that touch them, including diagonally, so the cost is one
/// fast scan of the mask plus work proportional to the runs.
pub fn label(mask: &[u8], w: usize, h: usize, labels: &mut Vec<u32>) -> Vec<Blob> {
    labels.clear();
    labels.resize(w * h, 0);
    label_cleared(mask, w, h, labels)
}

/// [`label`] into `labels` that are already `w·h` zeros, as [`clear`]
/// leaves them: a pipeline that labels a frame per pair then writes only
/// the regions' pixels, not the whole map.
pub fn label_cleared(mask: &[u8], w: usize, h: usize, labels: &mut [u32]) -> Vec<Blob> {
    assert_eq!(labels.len(), w * h, "a label per pixel");
    debug_assert!(labels.iter().all(|&l| l == 0), "labels must come cleared");
    let mut runs: Vec<Run> = Vec::new();
    let mut parent: Vec<u32> = vec![0];
    let mut above = 0..0;
    for y in 0..h {
        let first = runs.len();
        find_runs(&mask[y * w..(y + 1) * w], y as u32, &mut runs);
        let mut a = above.start;
        for r in first..runs.len() {
            let Run { x0, x1, .. } = runs[r];
            // Runs above that end left of this one can touch no later run.
            while a < above.end && runs[a].x1 < x0 {
                a += 1;
            }
            let mut k = a;
            let mut id = 0;
            while k < above.end && runs[k].x0 <= x1 {
                let root = find(&mut parent, runs[k].label);
                if id == 0 {
                    id = root;
                } else if root != id {
                    let (lo, hi) = (root.min(id), root.max(id));
                    parent[hi as usize] = lo;
                    id = lo;
                }
                k += 1;
            }
            if id == 0 {
                id = parent.len() as u32;
                parent.push(id);
            }
            runs[r].label = id;
        }
        above = first..runs.len();
    }
    // Compact: roots to 1..=n in order of first appearance (runs are in
    // raster order, so a region's first run comes first).
    let mut compact = vec![0u32; parent.len()];
    let mut blobs: Vec<Blob> = Vec::new();
    for run in &runs {
        let root = find(&mut parent, run.label) as usize;
        if compact[root] == 0 {
            blobs.push(Blob {
                pixels: 0,
                x0: run.x0,
                y0: run.y,
                x1: run.x1 - 1,
                y1: run.y,
            });
            compact[root] = blobs.len() as u32;
        }
        let l = compact[root];
        let row = run.y as usize * w;
        labels[row + run.x0 as usize..row + run.x1 as usize].fill(l);
        let b = &mut blobs[l as usize - 1];
        b.pixels += run.x1 - run.x0;
        b.x0 = b.x0.min(run.x0);
        b.x1 = b.x1.max(run.x1 - 1);
        b.y1 = run.y;
    }
    blobs
}

/// Zeroes every label inside the bounding boxes of `blobs`, which leaves a
/// map of zeros when every labelled pixel lies in one of them (as for
/// [`label`]'s regions, and the regions split from them).
pub fn clear(labels: &mut [u32], blobs: &[Blob], w: usize) {
    for b in blobs {
        for y in b.y0 as usize..=b.y1 as usize {
            labels[y * w + b.x0 as usize..=y * w + b.x1 as usize].fill(0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn diagonal_touch_is_one_region_and_gaps_split() {
        #[rustfmt::skip]
        let m = [
            1, 0, 0, 0, 1,
            0, 1, 0, 0, 1,
            0, 0, 0, 0, 0,
            1, 1, 0, 1, 1,
        ];
        let mut labels = Vec::new();
        let blobs = label(&m, 5, 4, &mut labels);
        assert_eq!(blobs.len(), 4);
        assert_eq!(
            blobs[0],
            Blob {
                pixels: 2,
                x0: 0,
                y0: 0,
                x1: 1,
                y1: 1
            }
        );
        assert_eq!(blobs[1].bbox(), [4, 0, 1, 2]);
        assert_eq!(labels[6], 1);
        assert_eq!(labels[15], 3);
        assert_eq!(labels[18], 4);
    }

    #[test]
    fn u_shape_merges_late() {
        #[rustfmt::skip]
        let m = [
            1, 0, 1,
            1, 0, 1,
            1, 1, 1,
        ];
        let mut labels = Vec::new();
        let blobs = label(&m, 3, 3, &mut labels);
        assert_eq!(blobs.len(), 1);
        assert_eq!(blobs[0].pixels, 7);
        assert!(labels.iter().zip(&m).all(|(&l, &v)| (l == 1) == (v == 1)));
    }

    /// Components by flood fill, the obvious way: the reference the run-based
    /// labeller is checked against.
    fn flood_labels(bits: &[u8], w: usize, h: usize) -> Vec<u32> {
        let mut out = vec![0u32; w * h];
        let mut next = 0;
        for start in 0..w * h {
            if bits[start] == 0 || out[start] != 0 {
                continue;
            }
            next += 1;
            out[start] = next;
            let mut stack = vec![start];
            while let Some(i) = stack.pop() {
                let (x, y) = ((i % w) as isize, (i / w) as isize);
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        let (nx, ny) = (x + dx, y + dy);
                        if nx < 0 || ny < 0 || nx >= w as isize || ny >= h as isize {
                            continue;
                        }
                        let j = ny as usize * w + nx as usize;
                        if bits[j] != 0 && out[j] == 0 {
                            out[j] = next;
                            stack.push(j);
                        }
                    }
                }
            }
        }
        out
    }

    proptest! {
        /// The same regions as a flood fill, numbered alike (raster order of
        /// the first pixel), with their boxes and pixel counts.
        #[test]
        fn labels_match_a_flood_fill(
            bits in proptest::collection::vec(prop_oneof![3 => Just(0u8), 2 => Just(1u8)], 21 * 13)
        ) {
            let (w, h) = (21, 13);
            let mut labels = Vec::new();
            let blobs = label(&bits, w, h, &mut labels);
            let want = flood_labels(&bits, w, h);
            prop_assert_eq!(&labels, &want);
            for (k, b) in blobs.iter().enumerate() {
                let id = k as u32 + 1;
                let pix: Vec<usize> = (0..w * h).filter(|&i| want[i] == id).collect();
                prop_assert_eq!(b.pixels as usize, pix.len());
                prop_assert_eq!(b.x0 as usize, pix.iter().map(|i| i % w).min().unwrap());
                prop_assert_eq!(b.x1 as usize, pix.iter().map(|i| i % w).max().unwrap());
                prop_assert_eq!(b.y0 as usize, pix[0] / w);
                prop_assert_eq!(b.y1 as usize, pix[pix.len() - 1] / w);
            }
            // Cleared by its regions, the map is all zeros again, and
            // labelling into it gives the same map.
            let mut reused = labels.clone();
            clear(&mut reused, &blobs, w);
            prop_assert!(reused.iter().all(|&l| l == 0));
            prop_assert_eq!(label_cleared(&bits, w, h, &mut reused), blobs);
            prop_assert_eq!(&reused, &want);
        }

        /// Sparse masks with wide rows (whole rows of zeros, and runs of
        /// zeros longer than the skipped chunks): still the flood fill's.
        #[test]
        fn sparse_wide_masks_label_as_a_flood_fill(
            bits in proptest::collection::vec(proptest::bool::weighted(0.04), 83 * 11)
        ) {
            let (w, h) = (83, 11);
            let bits: Vec<u8> = bits.into_iter().map(u8::from).collect();
            let mut labels = Vec::new();
            let blobs = label(&bits, w, h, &mut labels);
            prop_assert_eq!(&labels, &flood_labels(&bits, w, h));
            let total: u32 = blobs.iter().map(|b| b.pixels).sum();
            prop_assert_eq!(total as usize, bits.iter().filter(|&&b| b != 0).count());
        }

        /// Every set pixel gets a label, neighbours share it, pixel counts add up.
        #[test]
        fn labels_are_consistent(bits in proptest::collection::vec(0u8..2, 12 * 9)) {
            let (w, h) = (12, 9);
            let mut labels = Vec::new();
            let blobs = label(&bits, w, h, &mut labels);
            let total: u32 = blobs.iter().map(|b| b.pixels).sum();
            prop_assert_eq!(total as usize, bits.iter().filter(|&&b| b != 0).count());
            for y in 0..h {
                for x in 0..w {
                    let i = y * w + x;
                    prop_assert_eq!(labels[i] != 0, bits[i] != 0);
                    if bits[i] != 0 && x + 1 < w && bits[i + 1] != 0 {
                        prop_assert_eq!(labels[i], labels[i + 1]);
                    }
                    if bits[i] != 0 && y + 1 < h && x + 1 < w && bits[i + w + 1] != 0 {
                        prop_assert_eq!(labels[i], labels[i + w + 1]);
                    }
                }
            }
        }
    }
}
