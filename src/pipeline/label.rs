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

fn find(parent: &mut [u32], mut a: u32) -> u32 {
    while parent[a as usize] != a {
        let p = parent[a as usize];
        parent[a as usize] = parent[p as usize];
        a = p;
    }
    a
}

/// Labels the non-zero pixels of `mask` into `labels` (0 = background,
/// regions 1..=n in raster order of their first pixel) and returns the
/// regions, index `k` describing label `k + 1`.
pub fn label(mask: &[u8], w: usize, h: usize, labels: &mut Vec<u32>) -> Vec<Blob> {
    labels.clear();
    labels.resize(w * h, 0);
    let mut parent: Vec<u32> = vec![0];
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if mask[i] == 0 {
                continue;
            }
            // Already-visited neighbours: W, NW, N, NE.
            let mut best = 0u32;
            let mut neigh = [0u32; 4];
            if x > 0 {
                neigh[0] = labels[i - 1];
            }
            if y > 0 {
                neigh[2] = labels[i - w];
                if x > 0 {
                    neigh[1] = labels[i - w - 1];
                }
                if x + 1 < w {
                    neigh[3] = labels[i - w + 1];
                }
            }
            for &n in &neigh {
                if n != 0 {
                    let r = find(&mut parent, n);
                    if best == 0 || r < best {
                        best = r;
                    }
                }
            }
            if best == 0 {
                best = parent.len() as u32;
                parent.push(best);
            } else {
                for &n in &neigh {
                    if n != 0 {
                        let r = find(&mut parent, n);
                        if r != best {
                            parent[r as usize] = best;
                        }
                    }
                }
            }
            labels[i] = best;
        }
    }
    // Compact: roots to 1..=n in order of first appearance.
    let mut compact = vec![0u32; parent.len()];
    let mut blobs: Vec<Blob> = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if labels[i] == 0 {
                continue;
            }
            let r = find(&mut parent, labels[i]) as usize;
            if compact[r] == 0 {
                blobs.push(Blob {
                    pixels: 0,
                    x0: x as u32,
                    y0: y as u32,
                    x1: x as u32,
                    y1: y as u32,
                });
                compact[r] = blobs.len() as u32;
            }
            let l = compact[r];
            labels[i] = l;
            let b = &mut blobs[l as usize - 1];
            b.pixels += 1;
            b.x0 = b.x0.min(x as u32);
            b.x1 = b.x1.max(x as u32);
            b.y1 = y as u32;
        }
    }
    blobs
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

    proptest! {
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
