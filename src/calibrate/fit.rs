//! Robust Levenberg–Marquardt over f, k1 and every frame's pan.
//!
//! Each correspondence says: the point seen at `in_a` from frame a's pan is
//! seen at `in_b` from frame b's. The residual is the model's transfer of
//! `in_a` minus `in_b`, divided by the pyramid scale it was measured at
//! (coarser levels measure less precisely). Huber weights (IRLS) let drops,
//! mud and walkers, which do not follow the pan, pull only linearly. One
//! pan (the anchor frame's) stays at its commanded value: only differences
//! of pans are visible.

use super::lens::Lens;
use super::matching::Correspondence;
use nalgebra::{DMatrix, DVector};

/// A correspondence between frames `a` and `b` (indices into the pans).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    pub a: usize,
    pub b: usize,
    pub c: Correspondence,
}

/// The unknowns.
#[derive(Debug, Clone, PartialEq)]
pub struct Model {
    pub focal_px: f64,
    pub k1: f64,
    /// Each frame's true pan, radians.
    pub pans_rad: Vec<f64>,
}

/// What the fit may change.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitSettings {
    /// The frame whose pan stays fixed.
    pub anchor: usize,
    /// Fit k1 too (else it stays as given).
    pub free_k1: bool,
    /// Huber threshold, pixels at the measuring scale.
    pub huber: f64,
    /// The principal point, full-size pixels.
    pub centre: (f64, f64),
    pub max_iterations: usize,
}

/// A settled fit.
#[derive(Debug, Clone, PartialEq)]
pub struct Fitted {
    pub model: Model,
    /// Standard deviations of f (px), k1 and each pan (radians; 0 for the
    /// anchor): the sandwich covariance, its residuals clustered by scene
    /// block (see [`clustered_meat`]).
    pub focal_sigma: f64,
    pub k1_sigma: f64,
    pub pan_sigmas: Vec<f64>,
    /// RMS of the inliers' residuals, full-size pixels.
    pub rms_px: f64,
    /// Correspondences within three Huber thresholds of the model.
    pub inliers: usize,
    pub iterations: usize,
}

/// Why a fit failed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FitFailure {
    /// Fewer observations than unknowns.
    TooFew,
    /// No settling within the iterations.
    NoConvergence,
    /// The normal matrix is singular: the data do not pin the unknowns.
    Singular,
}

/// Unknown index of each model entry: f, k1 (if free), pans but the anchor.
#[derive(Debug)]
struct Layout {
    free_k1: bool,
    pan_index: Vec<Option<usize>>,
    len: usize,
}

impl Layout {
    fn new(frames: usize, s: &FitSettings) -> Layout {
        let mut next = if s.free_k1 { 2 } else { 1 };
        let pan_index = (0..frames)
            .map(|i| {
                (i != s.anchor).then(|| {
                    next += 1;
                    next - 1
                })
            })
            .collect();
        Layout {
            free_k1: s.free_k1,
            pan_index,
            len: next,
        }
    }

    fn apply(&self, m: &Model, step: &DVector<f64>) -> Model {
        let mut out = m.clone();
        out.focal_px += step[0];
        if self.free_k1 {
            out.k1 += step[1];
        }
        for (p, idx) in out.pans_rad.iter_mut().zip(&self.pan_index) {
            if let Some(i) = idx {
                *p += step[*i];
            }
        }
        out
    }
}

fn lens(m: &Model, centre: (f64, f64)) -> Lens {
    Lens {
        focal_px: m.focal_px,
        k1: m.k1,
        cx: centre.0,
        cy: centre.1,
    }
}

/// The scaled residual of one observation under `m`.
fn residual(m: &Model, o: &Observation, centre: (f64, f64)) -> Option<(f64, f64)> {
    let l = lens(m, centre);
    let (x, y) = l.transfer(m.pans_rad[o.a], m.pans_rad[o.b], o.c.in_a.0, o.c.in_a.1)?;
    Some(((x - o.c.in_b.0) / o.c.scale, (y - o.c.in_b.1) / o.c.scale))
}

fn huber_weight(e: f64, delta: f64) -> f64 {
    if e <= delta { 1.0 } else { delta / e }
}

fn huber_cost(e: f64, delta: f64) -> f64 {
    if e <= delta {
        0.5 * e * e
    } else {
        delta * (e - 0.5 * delta)
    }
}

/// The robust cost; observations the model cannot map cost as a far outlier.
fn cost(m: &Model, obs: &[Observation], s: &FitSettings) -> f64 {
    obs.iter()
        .map(|o| match residual(m, o, s.centre) {
            Some((rx, ry)) => huber_cost(rx.hypot(ry), s.huber),
            None => huber_cost(100.0 * s.huber, s.huber),
        })
        .sum()
}

/// One observation's part in the normal equations: the residual, its
/// Huber weight and length, and its Jacobian's non-zero columns (unknown
/// index, d residual / d unknown).
struct Linearised {
    r: (f64, f64),
    w: f64,
    e: f64,
    cols: Vec<(usize, (f64, f64))>,
}

impl Linearised {
    /// This observation's w·Jᵀr, added into `g`.
    fn add_gradient(&self, g: &mut DVector<f64>) {
        for &(i, ji) in &self.cols {
            g[i] += self.w * (ji.0 * self.r.0 + ji.1 * self.r.1);
        }
    }
}

/// `o` linearised at `m`; `None` where the model cannot map it.
fn linearise(m: &Model, o: &Observation, s: &FitSettings, layout: &Layout) -> Option<Linearised> {
    let df = 1e-4 * m.focal_px;
    let (dk, dp) = (1e-6, 1e-7);
    let r = residual(m, o, s.centre)?;
    let e = r.0.hypot(r.1);
    let w = huber_weight(e, s.huber);
    // Central differences of the residual in each unknown it depends on.
    let diff = |change: &dyn Fn(&mut Model, f64), h: f64| -> Option<(f64, f64)> {
        let (mut p, mut q) = (m.clone(), m.clone());
        change(&mut p, h);
        change(&mut q, -h);
        let (rp, rq) = (residual(&p, o, s.centre)?, residual(&q, o, s.centre)?);
        Some(((rp.0 - rq.0) / (2.0 * h), (rp.1 - rq.1) / (2.0 * h)))
    };
    let mut cols: Vec<(usize, (f64, f64))> = Vec::with_capacity(4);
    cols.push((0, diff(&|m, h| m.focal_px += h, df)?));
    if layout.free_k1 {
        cols.push((1, diff(&|m, h| m.k1 += h, dk)?));
    }
    for frame in [o.a, o.b] {
        if let Some(i) = layout.pan_index[frame] {
            cols.push((i, diff(&|m, h| m.pans_rad[frame] += h, dp)?));
        }
    }
    Some(Linearised { r, w, e, cols })
}

/// The weighted normal equations JᵀWJ, JᵀWr, and Σ w·e² with the count of
/// residual components used.
fn normal_equations(
    m: &Model,
    obs: &[Observation],
    s: &FitSettings,
    layout: &Layout,
) -> (DMatrix<f64>, DVector<f64>, f64, usize) {
    let n = layout.len;
    let mut a = DMatrix::<f64>::zeros(n, n);
    let mut g = DVector::<f64>::zeros(n);
    let mut weighted = 0.0;
    let mut used = 0;
    for l in obs.iter().filter_map(|o| linearise(m, o, s, layout)) {
        l.add_gradient(&mut g);
        for &(i, ji) in &l.cols {
            for &(k, jk) in &l.cols {
                a[(i, k)] += l.w * (ji.0 * jk.0 + ji.1 * jk.1);
            }
        }
        weighted += l.w * l.e * l.e;
        used += 2;
    }
    (a, g, weighted, used)
}

/// Side of the scene blocks whose matches share their errors, pixels.
const SCENE_BLOCK_PX: f64 = 32.0;

/// Which block of the scene an observation's point lies in: its azimuth
/// (the frame's pan plus the point's angle off the axis) and height, in
/// blocks of [`SCENE_BLOCK_PX`].
fn scene_block(m: &Model, o: &Observation, s: &FitSettings) -> (i64, i64) {
    let azimuth = m.pans_rad[o.a] + ((o.c.in_a.0 - s.centre.0) / m.focal_px).atan();
    (
        (azimuth * m.focal_px / SCENE_BLOCK_PX).floor() as i64,
        (o.c.in_a.1 / SCENE_BLOCK_PX).floor() as i64,
    )
}

/// The middle of the sandwich covariance A⁻¹·B·A⁻¹, clustered by scene
/// block: B = Σ over blocks of (Σ w·Jᵀr)(Σ w·Jᵀr)ᵀ, times G/(G−1) for G
/// blocks.
///
/// Why clustered: the same patch of scene is matched in every pair of
/// frames that sees it, and its texture biases each of those matches
/// alike (sub-pixel interpolation, a corner that is not a point), so its
/// residuals are not independent. Treating them as independent, as
/// σ²·A⁻¹ does, counted one patch's error a dozen times as a dozen
/// measurements: the sigmas came out about half what the spread of the
/// estimates over simulated seeds is.
fn clustered_meat(
    m: &Model,
    obs: &[Observation],
    s: &FitSettings,
    layout: &Layout,
) -> Option<DMatrix<f64>> {
    let n = layout.len;
    let mut blocks: std::collections::HashMap<(i64, i64), DVector<f64>> =
        std::collections::HashMap::new();
    for o in obs {
        if let Some(l) = linearise(m, o, s, layout) {
            l.add_gradient(
                blocks
                    .entry(scene_block(m, o, s))
                    .or_insert_with(|| DVector::zeros(n)),
            );
        }
    }
    let groups = blocks.len();
    // Fewer blocks than unknowns cannot estimate their spread.
    if groups <= n {
        return None;
    }
    let mut meat = DMatrix::<f64>::zeros(n, n);
    for g in blocks.values() {
        meat += g * g.transpose();
    }
    Some(meat * (groups as f64 / (groups - 1) as f64))
}

/// Observations within this many Huber thresholds of the model are inliers;
/// the others are left out of the final fits (Huber alone still lets a far
/// outlier pull linearly).
const INLIER_THRESHOLDS: f64 = 3.0;

/// Fits `start` to the observations: a Huber fit on all of them, then
/// refits on its inliers until the set holds still.
pub fn fit(obs: &[Observation], start: &Model, s: &FitSettings) -> Result<Fitted, FitFailure> {
    let layout = Layout::new(start.pans_rad.len(), s);
    if 2 * obs.len() <= layout.len + 2 {
        return Err(FitFailure::TooFew);
    }
    let (mut m, mut iterations) = settle(obs, start, s, &layout)?;
    let mut kept: Vec<Observation> = Vec::new();
    for _ in 0..4 {
        let inliers: Vec<Observation> = obs
            .iter()
            .filter(|o| {
                residual(&m, o, s.centre)
                    .is_some_and(|r| r.0.hypot(r.1) <= INLIER_THRESHOLDS * s.huber)
            })
            .copied()
            .collect();
        if 2 * inliers.len() <= layout.len + 2 {
            return Err(FitFailure::TooFew);
        }
        let same = inliers.len() == kept.len();
        kept = inliers;
        if same {
            break;
        }
        let (refit, n) = settle(&kept, &m, s, &layout)?;
        m = refit;
        iterations += n;
    }
    finish(m, &kept, s, &layout, iterations)
}

/// Levenberg–Marquardt from `start` until the steps vanish.
fn settle(
    obs: &[Observation],
    start: &Model,
    s: &FitSettings,
    layout: &Layout,
) -> Result<(Model, usize), FitFailure> {
    let mut m = start.clone();
    let mut current = cost(&m, obs, s);
    let mut lambda = 1e-3;
    let mut iterations = 0;
    let mut settled = false;
    while iterations < s.max_iterations {
        iterations += 1;
        let (a, g, _, _) = normal_equations(&m, obs, s, layout);
        let mut accepted = false;
        while lambda < 1e10 {
            let mut damped = a.clone();
            for i in 0..layout.len {
                damped[(i, i)] += lambda * a[(i, i)].max(1e-12);
            }
            let Some(step) = damped.cholesky().map(|c| c.solve(&(-&g))) else {
                lambda *= 10.0;
                continue;
            };
            let trial = layout.apply(&m, &step);
            if !(trial.focal_px > 0.0 && trial.focal_px.is_finite()) {
                lambda *= 10.0;
                continue;
            }
            let c = cost(&trial, obs, s);
            if c <= current {
                let small = step[0].abs() < 1e-7 * m.focal_px
                    && step.iter().skip(1).all(|v| v.abs() < 1e-9);
                let relative = (current - c) / current.max(1e-300);
                m = trial;
                current = c;
                lambda = (lambda * 0.3).max(1e-9);
                accepted = true;
                if small || relative < 1e-12 {
                    settled = true;
                }
                break;
            }
            lambda *= 5.0;
        }
        // No step lowers the cost: a minimum (or a saddle the damping
        // cannot leave); the gradient decides.
        if !accepted {
            settled = g.norm() <= 1e-6 * (1.0 + current);
            break;
        }
        if settled {
            break;
        }
    }
    if !settled {
        return Err(FitFailure::NoConvergence);
    }
    Ok((m, iterations))
}

/// The uncertainty and residual of a settled fit on its inliers.
fn finish(
    m: Model,
    obs: &[Observation],
    s: &FitSettings,
    layout: &Layout,
    iterations: usize,
) -> Result<Fitted, FitFailure> {
    let (a, _, weighted, used) = normal_equations(&m, obs, s, layout);
    let inverse = a.try_inverse().ok_or(FitFailure::Singular)?;
    let covariance = match clustered_meat(&m, obs, s, layout) {
        Some(meat) => &inverse * meat * &inverse,
        None => {
            // Too few blocks to cluster: the independent estimate, which
            // is then all there is.
            let dof = used.saturating_sub(layout.len).max(1) as f64;
            &inverse * (weighted / dof)
        }
    };
    let sigma = |i: usize| covariance[(i, i)].max(0.0).sqrt();
    let focal_sigma = sigma(0);
    let k1_sigma = if layout.free_k1 { sigma(1) } else { 0.0 };
    if !(focal_sigma.is_finite() && k1_sigma.is_finite()) {
        return Err(FitFailure::Singular);
    }
    let pan_sigmas = layout
        .pan_index
        .iter()
        .map(|i| i.map_or(0.0, sigma))
        .collect();
    let (mut ss, mut inliers) = (0.0, 0usize);
    for o in obs {
        if let Some(r) = residual(&m, o, s.centre) {
            let e = r.0.hypot(r.1);
            if e <= INLIER_THRESHOLDS * s.huber {
                ss += (e * o.c.scale).powi(2);
                inliers += 1;
            }
        }
    }
    let rms_px = if inliers > 0 {
        (ss / inliers as f64).sqrt()
    } else {
        f64::INFINITY
    };
    Ok(Fitted {
        model: m,
        focal_sigma,
        k1_sigma,
        pan_sigmas,
        rms_px,
        inliers,
        iterations,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Exact correspondences of a known model on a grid, with a few gross
    /// outliers (points that stay put, as drops do).
    fn synthetic(truth: &Model, centre: (f64, f64), outliers: usize) -> Vec<Observation> {
        let l = lens(truth, centre);
        let mut obs = Vec::new();
        let n = truth.pans_rad.len();
        for a in 0..n {
            for b in 0..n {
                if a == b {
                    continue;
                }
                for gy in 0..12 {
                    for gx in 0..16 {
                        let p = (20.0 + 40.0 * gx as f64, 20.0 + 40.0 * gy as f64);
                        let Some(q) = l.transfer(truth.pans_rad[a], truth.pans_rad[b], p.0, p.1)
                        else {
                            continue;
                        };
                        if !(0.0..640.0).contains(&q.0) || !(0.0..480.0).contains(&q.1) {
                            continue;
                        }
                        let stays = obs.len() % 97 == 0 && outliers > 0;
                        obs.push(Observation {
                            a,
                            b,
                            c: Correspondence {
                                in_a: p,
                                in_b: if stays { p } else { q },
                                scale: 1.0,
                                ncc: 1.0,
                            },
                        });
                    }
                }
            }
        }
        obs
    }

    fn settings(anchor: usize) -> FitSettings {
        FitSettings {
            anchor,
            free_k1: true,
            huber: 1.0,
            centre: (319.5, 239.5),
            max_iterations: 100,
        }
    }

    #[test]
    fn a_known_rotation_is_recovered_from_a_poor_start_despite_outliers() {
        let truth = Model {
            focal_px: 612.0,
            k1: -0.09,
            pans_rad: [0.0, 3.2, -2.9, 6.1, -5.8, 10.2]
                .iter()
                .map(|d: &f64| d.to_radians())
                .collect(),
        };
        let obs = synthetic(&truth, (319.5, 239.5), 1);
        let start = Model {
            focal_px: 560.0,
            k1: 0.0,
            pans_rad: [0.0, 3.0, -3.0, 6.0, -6.0, 10.0]
                .iter()
                .map(|d: &f64| d.to_radians())
                .collect(),
        };
        let f = fit(&obs, &start, &settings(0)).unwrap();
        assert!(
            (f.model.focal_px - 612.0).abs() < 0.05,
            "{}",
            f.model.focal_px
        );
        assert!((f.model.k1 + 0.09).abs() < 1e-4, "{}", f.model.k1);
        for (got, want) in f.model.pans_rad.iter().zip(&truth.pans_rad) {
            assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        }
        assert!(f.inliers < obs.len(), "the outliers stay outliers");
        assert!(f.rms_px < 0.01, "{}", f.rms_px);
    }

    /// A value in [-1, 1) from `key`, the same for the same key.
    fn noise(key: u64) -> f64 {
        let mut x = key.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xD1B5_4A32_D192_ED03;
        x ^= x >> 31;
        x = x.wrapping_mul(0xBF58_476D_1CE4_E5B9);
        x ^= x >> 29;
        (x >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }

    /// The sandwich's clusters: matching errors shared by every match of
    /// one scene block make sigmas larger than errors of the same size
    /// drawn per match, which the independent formula could not tell apart.
    #[test]
    fn errors_shared_by_a_scene_block_widen_the_sigmas() {
        let truth = Model {
            focal_px: 600.0,
            k1: -0.05,
            pans_rad: [0.0, 3.0, -3.0, 6.0, -6.0]
                .iter()
                .map(|d: &f64| d.to_radians())
                .collect(),
        };
        let s = settings(0);
        let exact = synthetic(&truth, s.centre, 0);
        let noisy = |shared: bool| -> Vec<Observation> {
            exact
                .iter()
                .enumerate()
                .map(|(i, o)| {
                    let (bx, by) = scene_block(&truth, o, &s);
                    let key = if shared {
                        ((bx + 1000) as u64) << 20 | by as u64
                    } else {
                        i as u64 + (1 << 40)
                    };
                    let mut o = *o;
                    o.c.in_b.0 += 0.3 * noise(2 * key);
                    o.c.in_b.1 += 0.3 * noise(2 * key + 1);
                    o
                })
                .collect()
        };
        let independent = fit(&noisy(false), &truth, &s).unwrap();
        let shared = fit(&noisy(true), &truth, &s).unwrap();
        // The same size of error...
        let ratio = shared.rms_px / independent.rms_px;
        assert!((0.8..1.25).contains(&ratio), "{ratio}");
        // ...counted once a block, not once a match: a block holds a few
        // matches (one scene point seen in several pairs), so its sigmas
        // are larger by about the root of that.
        assert!(
            shared.focal_sigma > 1.5 * independent.focal_sigma,
            "{} vs {}",
            shared.focal_sigma,
            independent.focal_sigma
        );
        assert!(shared.k1_sigma > 1.5 * independent.k1_sigma);
        // And the truth is within a few of the wider sigmas.
        assert!((shared.model.focal_px - 600.0).abs() < 4.0 * shared.focal_sigma);
    }

    #[test]
    fn too_few_observations_are_refused() {
        let m = Model {
            focal_px: 500.0,
            k1: 0.0,
            pans_rad: vec![0.0, 0.1],
        };
        let obs = synthetic(&m, (319.5, 239.5), 0);
        assert_eq!(fit(&obs[..1], &m, &settings(0)), Err(FitFailure::TooFew));
    }
}
