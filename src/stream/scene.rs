//! The scene model of one pan position: what the camera sees there without
//! moving objects, at unit exposure, in the pixels of the last frame taken
//! there (each new frame is registered to it with a small angle search,
//! since the pan unit lands only within its repeatability).

use super::buffers::{CHUNK, Channel, MapRows, warp_row_into};
use crate::pipeline::geometry::PanMap;
use multiversion::multiversion;
use multiversion::target::selected_target;

/// Half-width of the search of a frame's angle around its position's
/// model, degrees: well beyond a pan unit's repeatability (±0.15°).
pub const REGISTRATION_RANGE_DEG: f64 = 0.4;
/// Sample spacing of the registration along a row, pixels.
const REGISTRATION_STRIDE: usize = 4;
/// Spacing of the registration's sample rows, pixels: wider, because a pan
/// moves the scene sideways, so the columns matter more than the rows.
const REGISTRATION_ROW_STRIDE: usize = 12;
/// Learning rate of background pixels.
pub const LEARN_RATE: f32 = 0.3;
/// Learning rate of pixels that disagree with the model: a person standing
/// still becomes scene after some tens of frames, a passing one leaves no
/// trace.
pub const LEARN_RATE_FOREGROUND: f32 = 0.04;
/// Per-channel excess over the model's local range (levels, summed over
/// RGB) from which a pixel disagrees with the model.
pub const MOVING_L1: f32 = 40.0;

#[derive(Debug, Clone)]
pub struct SceneModel {
    /// Commanded position, degrees (identifies the model).
    pub position_deg: f64,
    /// Physical angle of the model's pixels, radians, relative to the
    /// stream's first frame.
    pub angle_rad: f64,
    /// Interleaved RGB at unit exposure.
    pub rgb: Vec<f32>,
    /// 1 where the model disagreed with the last frame (a moving object
    /// then, or one just gone): not a fill source.
    pub foreground: Vec<u8>,
    /// Frames learned.
    pub visits: u32,
    /// The last frame taken here, corrected RGB8, and its exposure: the
    /// glass as this position sees it, in sensor pixels.
    pub last: Vec<u8>,
    pub last_gain: f32,
    /// Inclusive pixel boxes `[x0, y0, x1, y1]` of the objects the chain's
    /// first pair found, whose pixels the model took from the other view or,
    /// where an object overlapped itself from one frame of the pair to the
    /// other, holds as the object: the other position's ghost test does not
    /// defer to this model's objects there (the same ghosts), and this
    /// position's last frame is a witness there too.
    pub start_held: Vec<[u32; 4]>,
}

impl SceneModel {
    /// A model from its first frame, corrected RGB8, divided by `gain`.
    pub fn new(position_deg: f64, angle_rad: f64, frame: &[u8], gain: f32) -> SceneModel {
        SceneModel {
            position_deg,
            angle_rad,
            rgb: frame.iter().map(|&v| v as f32 / gain).collect(),
            foreground: vec![0; frame.len() / 3],
            visits: 1,
            last: frame.to_vec(),
            last_gain: gain,
            start_held: Vec::new(),
        }
    }

    pub fn bytes(&self) -> usize {
        self.rgb.len() * 4
            + self.foreground.len()
            + self.last.len()
            + self.start_held.len() * std::mem::size_of::<[u32; 4]>()
    }

    /// Whether pixel `(x, y)` lies in one of [`Self::start_held`]'s boxes.
    pub fn held_since_start(&self, x: u32, y: u32) -> bool {
        self.start_held
            .iter()
            .any(|&[x0, y0, x1, y1]| x >= x0 && x <= x1 && y >= y0 && y <= y1)
    }
}

/// Sum of R, G and B of RGB8 pixel `i`.
#[inline]
fn grey(frame: &[u8], i: usize) -> f32 {
    frame[3 * i] as f32 + frame[3 * i + 1] as f32 + frame[3 * i + 2] as f32
}

/// The samples a registration score is taken over: every `stride`-th
/// pixel of every `row_stride`-th row, from `stride / 2` and
/// `row_stride / 2`.
#[derive(Clone, Copy)]
struct Samples<'a> {
    frame: &'a [u8],
    model: &'a [f32],
    skip: &'a [u8],
    size: (usize, usize),
    stride: usize,
    row_stride: usize,
}

impl Samples<'_> {
    /// How well the frame matches the model seen from `delta_rad`
    /// further: the residual of the best gain, Σc² − (Σcm)²/Σm², per
    /// sample, over samples not excluded (`skip` 1) and inside the model.
    /// `None` if too few samples.
    #[cfg(test)]
    fn score(&self, focal_px: f64, delta_rad: f64) -> Option<f64> {
        self.scores(focal_px, &[delta_rad])[0]
    }

    /// [`Self::score`] of each of `deltas`, all in one pass over the
    /// samples: the angles are a few pixels apart, so each sample row's
    /// model rows are read once for all of them, not once each. Each
    /// score sums its samples in the same order as alone (same bits).
    fn scores(&self, focal_px: f64, deltas: &[f64]) -> Vec<Option<f64>> {
        scores_of(*self, focal_px, deltas)
    }
}

/// Angles whose sums [`scores_of`] runs side by side, one a lane.
const LANES: usize = 4;

/// [`Samples::scores`]. Per sample row, each angle's terms go into one
/// lane of a row of lanes first (the blends, no sum carried from sample to
/// sample), then four angles' sums add a row's terms at once, lane by
/// lane in the samples' order: each sum the same chain of additions as
/// one angle alone, kept in registers.
#[multiversion(targets("x86_64+avx2+fma"))]
fn scores_of<'a>(samples: Samples<'a>, focal_px: f64, deltas: &[f64]) -> Vec<Option<f64>> {
    let Samples {
        frame,
        model,
        skip,
        size: (w, h),
        stride,
        row_stride,
    } = samples;
    let (cx, cy) = crate::pipeline::geometry::principal_point(w as u32, h as u32);
    // The sampled columns only: column index k is x = stride/2 + k·stride.
    let columns: Vec<usize> = (stride / 2..w).step_by(stride).collect();
    let maps: Vec<MapRows> = deltas
        .iter()
        .map(|&d| {
            MapRows::over_columns(
                &PanMap::new(-d, focal_px, cx, cy),
                columns.iter().copied(),
                w,
            )
        })
        .collect();
    // Per sample of a row, what every angle reads of the frame: whether it
    // is taken (not skipped), its grey c and c².
    let mut taken = vec![false; columns.len()];
    let (mut grey, mut grey_squared) = (vec![0.0f64; columns.len()], vec![0.0f64; columns.len()]);
    // Per sample of a row and angle (lane) of a group: what the sample
    // adds to Σc² and its model's grey m, both 0 where it is not taken or
    // leaves the model (adding +0 changes no sum: they start at +0).
    let mut cc_terms = vec![[0.0f64; LANES]; columns.len()];
    let mut m_terms = vec![[0.0f64; LANES]; columns.len()];
    // Per group of angles, per lane: Σc², Σcm, Σm²; per angle, samples.
    let mut sums = vec![[[0.0f64; LANES]; 3]; deltas.len().div_ceil(LANES)];
    let mut counts = vec![0usize; deltas.len()];
    for y in (row_stride / 2..h).step_by(row_stride) {
        let (frame_row, skip_row) = (
            &frame[3 * y * w..3 * (y + 1) * w],
            &skip[y * w..(y + 1) * w],
        );
        for (i, &x) in columns.iter().enumerate() {
            let p = &frame_row[3 * x..3 * x + 3];
            let c = (p[0] as f32 + p[1] as f32 + p[2] as f32) as f64;
            (taken[i], grey[i], grey_squared[i]) = (skip_row[x] == 0, c, c * c);
        }
        for (group, sum) in sums.iter_mut().enumerate() {
            for lane in 0..LANES {
                let a = group * LANES + lane;
                let Some(to_model) = maps.get(a) else {
                    // No angle in this lane: it adds nothing.
                    for (t, m) in cc_terms.iter_mut().zip(m_terms.iter_mut()) {
                        (t[lane], m[lane]) = (0.0, 0.0);
                    }
                    continue;
                };
                let row = to_model.row(y);
                let mut n = 0;
                for c in (0..columns.len()).step_by(CHUNK) {
                    let (taps, got) = to_model.taps(c, row, (w, h));
                    for k in 0..got {
                        let i = c + k;
                        let (t, m) = if taken[i] && taps.inside[k] {
                            n += 1;
                            let m = taps.blend(model, k);
                            (grey_squared[i], (m[0] + m[1] + m[2]) as f64)
                        } else {
                            (0.0, 0.0)
                        };
                        (cc_terms[i][lane], m_terms[i][lane]) = (t, m);
                    }
                }
                counts[a] += n;
            }
            let [mut cc, mut cm, mut mm] = *sum;
            for ((t, m), &c) in cc_terms.iter().zip(&m_terms).zip(&grey) {
                for l in 0..LANES {
                    cc[l] += t[l];
                    cm[l] += c * m[l];
                    mm[l] += m[l] * m[l];
                }
            }
            *sum = [cc, cm, mm];
        }
    }
    counts
        .iter()
        .enumerate()
        .map(|(a, &n)| {
            let [cc, cm, mm] = sums[a / LANES].map(|s| s[a % LANES]);
            (n >= 64 && mm > 0.0).then(|| (cc - cm * cm / mm) / n as f64)
        })
        .collect()
}

/// The angle of `frame` relative to `model` (radians, the pan convention of
/// [`PanMap`]), coarse to fine: a one-pixel grid over
/// ±[`REGISTRATION_RANGE_DEG`] on an eighth of the samples (every other
/// sample column of every fourth sample row), then on all of them downhill
/// from the best
/// grid point to the nearest minimum of the grid, then a parabola through
/// the best three of a half-pixel step around it. The grid point the
/// coarse samples pick is the fine samples' best or next to it (one pixel
/// is well inside a scene texture's basin); the walk settles which.
/// `None` when the frame and the model do not overlap.
pub fn register(
    frame: &[u8],
    model: &[f32],
    skip: &[u8],
    size: (usize, usize),
    focal_px: f64,
) -> Option<f64> {
    let step = 1.0 / focal_px;
    let half = (REGISTRATION_RANGE_DEG.to_radians() / step).ceil() as i32;
    let fine = Samples {
        frame,
        model,
        skip,
        size,
        stride: REGISTRATION_STRIDE,
        row_stride: REGISTRATION_ROW_STRIDE,
    };
    let coarse = Samples {
        stride: 2 * REGISTRATION_STRIDE,
        row_stride: 4 * REGISTRATION_ROW_STRIDE,
        ..fine
    };
    let angle = |k: i32| k as f64 * step;
    let grid_best = |samples: &Samples<'_>| {
        let grid: Vec<f64> = (-half..=half).map(angle).collect();
        let mut best: Option<(i32, f64)> = None;
        for (k, s) in (-half..=half).zip(samples.scores(focal_px, &grid)) {
            if let Some(s) = s
                && best.is_none_or(|(_, b)| s < b)
            {
                best = Some((k, s));
            }
        }
        best
    };
    let mut scores = FineScores {
        fine,
        focal_px,
        step,
        half,
        known: Vec::new(),
    };
    let (k0, s0) = match grid_best(&coarse) {
        // Too few coarse samples (a small frame, much of it skipped): the
        // whole grid on the fine ones.
        None => grid_best(&fine)?,
        Some((k, _)) => {
            // The walk's first three (the point and its neighbours) and the
            // parabola's two around the point in one pass: the point is
            // nearly always the walk's end.
            scores.take(&[Grid(k - 1), Grid(k), Grid(k + 1), Left(k), Right(k)]);
            let (mut k, mut s) = (k, scores.of(Grid(k)));
            loop {
                let better = |t: Option<f64>| t.is_some_and(|t| s.is_none_or(|s| t < s));
                let (left, right) = (scores.of(Grid(k - 1)), scores.of(Grid(k + 1)));
                let go = match (better(left), better(right)) {
                    (true, true) if right < left => 1,
                    (true, _) => -1,
                    (false, true) => 1,
                    (false, false) => break,
                };
                k += go;
                s = if go < 0 { left } else { right };
                scores.take(&[Grid(k - 1), Grid(k + 1), Left(k), Right(k)]);
            }
            (k, s?)
        }
    };
    scores.take(&[Left(k0), Right(k0)]);
    let (Some(sl), Some(sr)) = (scores.of(Left(k0)), scores.of(Right(k0))) else {
        return Some(k0 as f64 * step);
    };
    Some(k0 as f64 * step + parabola_vertex(sl, s0, sr) * (step / 2.0))
}

/// An angle [`register`] scores on the fine samples: grid point k (k steps
/// of a pixel), or half a step left or right of it.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Probe {
    Grid(i32),
    Left(i32),
    Right(i32),
}
use Probe::{Grid, Left, Right};

/// The fine scores [`register`] took so far, each angle once, those
/// wanted together in one pass over the samples.
struct FineScores<'a> {
    fine: Samples<'a>,
    focal_px: f64,
    /// One pixel's angle, and the grid's half-width in steps (grid points
    /// beyond it have no score).
    step: f64,
    half: i32,
    known: Vec<(Probe, Option<f64>)>,
}

impl FineScores<'_> {
    fn angle(&self, probe: Probe) -> f64 {
        match probe {
            Grid(k) => k as f64 * self.step,
            Left(k) => k as f64 * self.step - self.step / 2.0,
            Right(k) => k as f64 * self.step + self.step / 2.0,
        }
    }

    /// Scores the probes not yet known, all in one pass.
    fn take(&mut self, probes: &[Probe]) {
        let missing: Vec<Probe> = probes
            .iter()
            .copied()
            .filter(|&p| !matches!(p, Grid(k) if k.abs() > self.half))
            .filter(|p| self.known.iter().all(|(q, _)| q != p))
            .collect();
        if missing.is_empty() {
            return;
        }
        let angles: Vec<f64> = missing.iter().map(|&p| self.angle(p)).collect();
        let scores = self.fine.scores(self.focal_px, &angles);
        self.known.extend(missing.into_iter().zip(scores));
    }

    /// The score of a probe taken before (`None` for grid points beyond
    /// the grid, or where too few samples overlap).
    fn of(&self, probe: Probe) -> Option<f64> {
        self.known
            .iter()
            .find(|(q, _)| *q == probe)
            .and_then(|&(_, s)| s)
    }
}

/// The vertex of the parabola through (−1, a), (0, b), (1, c), clamped to
/// [−1, 1]; 0 when it is not a minimum.
pub fn parabola_vertex(a: f64, b: f64, c: f64) -> f64 {
    let curvature = a - 2.0 * b + c;
    if curvature <= 0.0 {
        return 0.0;
    }
    (0.5 * (a - c) / curvature).clamp(-1.0, 1.0)
}

/// The exposure of `frame` relative to `model_here` (the model resampled
/// into the frame's pixels): the median ratio of their sums of RGB over
/// samples that are inside the model and not skipped. `None` if too few.
pub fn exposure_gain(
    frame: &[u8],
    model_here: &[f32],
    valid: &[u8],
    skip: &[u8],
    w: usize,
) -> Option<f32> {
    let mut ratios = Vec::with_capacity(valid.len() / 16 + 1);
    let h = valid.len() / w;
    for y in (1..h).step_by(4) {
        for x in (1..w).step_by(4) {
            let i = y * w + x;
            if valid[i] == 0 || skip[i] != 0 {
                continue;
            }
            let m = model_here[3 * i] + model_here[3 * i + 1] + model_here[3 * i + 2];
            if m > 30.0 {
                ratios.push(grey(frame, i) / m);
            }
        }
    }
    if ratios.len() < 64 {
        return None;
    }
    super::buffers::median(&mut ratios)
}

/// Per pixel, how far `frame / gain` falls outside the model's range over
/// the 3×3 neighbourhood (per channel, summed): tolerant of the
/// registration's sub-pixel error at edges, blind to nothing else. 0 where
/// the model has no data.
///
/// The range is separable (a row's minimum and maximum over three
/// columns, then over three rows), kept for three rows at a time; the
/// minimum of a set is the same whatever the grouping, so the result is
/// the per-pixel definition's bit for bit.
#[multiversion(targets("x86_64+avx2+fma"))]
pub fn disagreement<T: Copy + Into<f32>>(
    frame: &[u8],
    model_here: &[T],
    valid: Option<&[u8]>,
    gain: f32,
    (w, h): (usize, usize),
    out: &mut [f32],
) {
    assert!(frame.len() == 3 * w * h && model_here.len() == 3 * w * h && out.len() == w * h);
    assert!(valid.is_none_or(|v| v.len() == w * h));
    let mut rows = HeldRows {
        model_here,
        valid,
        w,
    };
    disagreement_of(
        frame,
        &mut rows,
        gain,
        (w, h),
        None,
        out,
        selected_target!().supports_feature_str("avx2"),
    );
}

/// [`disagreement`] (no data mask) of the rows `wanted` marks only, the
/// same bits there; the other rows of `out` are left as they were.
#[multiversion(targets("x86_64+avx2+fma"))]
pub fn disagreement_on_rows(
    frame: &[u8],
    reference: &[u8],
    gain: f32,
    (w, h): (usize, usize),
    wanted: &[bool],
    out: &mut [f32],
) {
    assert!(frame.len() == 3 * w * h && reference.len() == 3 * w * h && out.len() == w * h);
    assert_eq!(wanted.len(), h);
    let mut rows = HeldRows {
        model_here: reference,
        valid: None,
        w,
    };
    disagreement_of(
        frame,
        &mut rows,
        gain,
        (w, h),
        Some(wanted),
        out,
        selected_target!().supports_feature_str("avx2"),
    );
}

/// An interleaved RGB image resampled through a map (output pixel →
/// source pixel), times a scale, as [`super::buffers::warp_rgb`] does.
#[derive(Debug, Clone, Copy)]
pub struct Resampled<'a, T> {
    pub src: &'a [T],
    pub to_src: &'a PanMap,
    pub scale: f32,
}

/// [`disagreement`] of `frame` with a [`Resampled`] source, resampled a
/// row at a time, so that no resampled plane is kept: the same bits as
/// `warp_rgb` into `(here, valid)`, then
/// `disagreement(frame, here, Some(valid), gain, ..)`. `valid` receives
/// where the resampled source has data.
#[multiversion(targets("x86_64+avx2+fma"))]
pub fn warped_disagreement<T: Channel>(
    frame: &[u8],
    source: Resampled<'_, T>,
    gain: f32,
    (w, h): (usize, usize),
    valid: &mut [u8],
    out: &mut [f32],
) {
    let Resampled { src, to_src, scale } = source;
    assert!(frame.len() == 3 * w * h && src.len() == 3 * w * h && out.len() == w * h);
    assert_eq!(valid.len(), w * h);
    let mut rows = WarpedRows {
        src,
        map: MapRows::new(to_src, w),
        scale,
        size: (w, h),
        row: vec![0.0; 3 * w],
        valid,
    };
    disagreement_of(
        frame,
        &mut rows,
        gain,
        (w, h),
        None,
        out,
        selected_target!().supports_feature_str("avx2"),
    );
}

/// The registered difference seen from the other side: per pixel of
/// `frame`, how far the source's sample at the same scene point (bilinear,
/// times its scale) falls outside `frame`'s own 3×3 range (per channel,
/// summed); 0 where the point leaves the source. The forward test
/// ([`warped_disagreement`]: the frame's pixel against the source's range)
/// is blind to a drop or mud whose colour lies within the range of a
/// contrasted texture behind it; the drop's own neighbourhood is smooth, so
/// the texture's pixel falls outside it. Like the forward test it tolerates
/// a sub-pixel shift of the scene's edges. The frame's ranges roll over
/// three rows and the source is resampled a row at a time, as there.
#[multiversion(targets("x86_64+avx2+fma"))]
pub fn reverse_warped_disagreement<'a>(
    frame: &[u8],
    source: Resampled<'a, u8>,
    (w, h): (usize, usize),
    out: &mut [f32],
) {
    let Resampled { src, to_src, scale } = source;
    assert!(frame.len() == 3 * w * h && src.len() == 3 * w * h && out.len() == w * h);
    if w == 0 || h == 0 {
        return;
    }
    let n = 3 * w;
    let map = MapRows::new(to_src, w);
    let mut frame_rows = HeldRows {
        model_here: frame,
        valid: None,
        w,
    };
    let mut ranges = RowRanges::new(n);
    let (mut lo, mut hi) = (vec![0.0f32; n], vec![0.0f32; n]);
    let (mut sample, mut inside) = (vec![0.0f32; n], vec![0u8; w]);
    let mut excess = vec![0.0f32; n];
    for y in 0..h.min(2) {
        frame_rows.ranges_of(y, y % 3, &mut ranges);
    }
    for y in 0..h {
        if y >= 1 && y + 1 < h {
            frame_rows.ranges_of(y + 1, (y + 1) % 3, &mut ranges);
        }
        let (y0, y1) = (y.saturating_sub(1), (y + 1).min(h - 1));
        ranges.fold(y0, y1, &mut lo, &mut hi);
        warp_row_into(src, &map, y, scale, (w, h), &mut sample, &mut inside);
        for (((e, &v), &l), &u) in excess.iter_mut().zip(&sample).zip(&lo).zip(&hi) {
            *e = excess_over(v, l, u);
        }
        let out_row = &mut out[y * w..(y + 1) * w];
        for ((o, e), &i) in out_row.iter_mut().zip(excess.chunks_exact(3)).zip(&inside) {
            *o = if i != 0 {
                0.0 + e[0] + e[1] + e[2]
            } else {
                0.0
            };
        }
    }
}

/// [`warped_disagreement`] (gain 1) and [`reverse_warped_disagreement`] of
/// the same source at once, their per-pixel maximum into `out` (the glass
/// votes' registered difference, both ways), `valid` where the resampled
/// source has data: each resampled row serves both tests, so the source
/// is resampled once, not twice. The same bits as the two apart, then
/// `a.max(b)` (the border rows' two-row ranges are taken as three with a
/// row twice, which changes no minimum or maximum). The frame's ranges
/// are taken on its bytes ([`frame_ranges`]): the minimum of bytes
/// converted is the converted minimum, so the same values.
#[multiversion(targets("x86_64+avx2+fma"))]
pub fn registered_disagreement<'a>(
    frame: &[u8],
    source: Resampled<'a, u8>,
    (w, h): (usize, usize),
    valid: &mut [u8],
    out: &mut [f32],
) {
    let Resampled { src, to_src, scale } = source;
    assert!(frame.len() == 3 * w * h && src.len() == 3 * w * h && out.len() == w * h);
    assert_eq!(valid.len(), w * h);
    if w == 0 || h == 0 {
        return;
    }
    let n = 3 * w;
    let avx2 = selected_target!().supports_feature_str("avx2");
    let map = MapRows::new(to_src, w);
    // Rows r of the resampled source (kept for the reverse test) and their
    // ranges, row r in slot r % 3.
    let mut resampled = vec![0.0f32; 3 * n];
    let mut source_ranges = RowRanges::new(n);
    let mut frame_range = FrameRanges::new(n);
    let (mut forward, mut reverse) = (vec![0.0f32; n], vec![0.0f32; n]);
    // A function, not a closure: a closure is compiled apart, without the
    // target features of the version it is called from.
    #[inline(always)]
    fn take_row(
        (r, src, map, scale): (usize, &[u8], &MapRows, f32),
        (w, h): (usize, usize),
        resampled: &mut [f32],
        valid: &mut [u8],
        source_ranges: &mut RowRanges,
    ) {
        let n = 3 * w;
        let (row, valid_row) = (
            &mut resampled[(r % 3) * n..(r % 3 + 1) * n],
            &mut valid[r * w..(r + 1) * w],
        );
        warp_row_into(src, map, r, scale, (w, h), row, valid_row);
        source_ranges.compute(r % 3, row, Some(valid_row));
    }
    for r in 0..h.min(2) {
        take_row(
            (r, src, &map, scale),
            (w, h),
            &mut resampled,
            valid,
            &mut source_ranges,
        );
    }
    // The forward test's gain is 1: its `v · (1/1)` and `d · 1` are `v`
    // and `d` exactly, left out.
    for y in 0..h {
        if y >= 1 && y + 1 < h {
            take_row(
                (y + 1, src, &map, scale),
                (w, h),
                &mut resampled,
                valid,
                &mut source_ranges,
            );
        }
        let (y0, y1) = (y.saturating_sub(1), (y + 1).min(h - 1));
        let (sl, su) = (
            [y0, y, y1].map(|r| source_ranges.lo_of(r)),
            [y0, y, y1].map(|r| source_ranges.hi_of(r)),
        );
        frame_range.compute(frame, (w, h), y);
        let (fl, fu) = (&frame_range.lo[..n], &frame_range.hi[..n]);
        let frame_row = &frame[y * n..(y + 1) * n];
        let sample = &resampled[(y % 3) * n..(y % 3 + 1) * n];
        for (i, ((e, r), (&f, &s))) in forward
            .iter_mut()
            .zip(reverse.iter_mut())
            .zip(frame_row.iter().zip(sample))
            .enumerate()
        {
            let (l, u) = (
                min_of(min_of(sl[0][i], sl[1][i]), sl[2][i]),
                max_of(max_of(su[0][i], su[1][i]), su[2][i]),
            );
            let v = f as f32;
            *e = excess_over(v, l, u);
            let (l, u) = (fl[i] as f32, fu[i] as f32);
            *r = excess_over(s, l, u);
        }
        let out_row = &mut out[y * w..(y + 1) * w];
        let holds = &valid[y * w..(y + 1) * w];
        larger_pixel_sums(&forward, &reverse, holds, out_row, avx2);
    }
}

/// `a.min(b)` for values that are never NaN (but for the sign of a zero
/// result, which no sum of [`pixel_sum`] keeps): one instruction, where
/// `f32::min`'s handling of NaN costs two more a vector.
#[inline(always)]
fn min_of(a: f32, b: f32) -> f32 {
    if a < b { a } else { b }
}

/// `a.max(b)` for values that are never NaN, as [`min_of`].
#[inline(always)]
fn max_of(a: f32, b: f32) -> f32 {
    if a > b { a } else { b }
}

/// How far `v` lies outside `lo..=hi`, `(v − hi).max(lo − v).max(0)`
/// ([`max_of`]).
#[inline(always)]
fn excess_over(v: f32, lo: f32, hi: f32) -> f32 {
    max_of(max_of(v - hi, lo - v), 0.0)
}

/// Eight pixels' worth of interleaved RGB samples: the unit
/// [`larger_pixel_sums`] and [`pixel_sums`] work in (as fixed arrays, the
/// loops vectorise).
const SUM_PX: usize = 8;

/// Per pixel `x`, the sum of its channels in channel order,
/// `0.0 + a[3x] + a[3x + 1] + a[3x + 2]`.
#[inline(always)]
fn pixel_sum(a: &[f32]) -> f32 {
    0.0 + a[0] + a[1] + a[2]
}

/// Per pixel, the larger of [`pixel_sum`] of `a` and of `b` where `holds`
/// is set, 0 elsewhere; `avx2`: AVX2 is present (the caller's version has
/// it).
#[inline(always)]
fn larger_pixel_sums(a: &[f32], b: &[f32], holds: &[u8], out: &mut [f32], avx2: bool) {
    let px = out.len();
    assert!(a.len() == 3 * px && b.len() == 3 * px && holds.len() == px);
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        // SAFETY: AVX2 is present (`avx2`).
        done = unsafe { larger_pixel_sums_avx2(a, b, holds, out) };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = avx2;
    for x in done..px {
        let (s, t) = (pixel_sum(&a[3 * x..]), pixel_sum(&b[3 * x..]));
        out[x] = if holds[x] != 0 { max_of(s, t) } else { 0.0 };
    }
}

/// Per pixel, [`pixel_sum`] of `a` times `gain`, where `holds` is set
/// (everywhere without it), 0 elsewhere; `avx2` as [`larger_pixel_sums`].
#[inline(always)]
fn pixel_sums(a: &[f32], gain: f32, holds: Option<&[u8]>, out: &mut [f32], avx2: bool) {
    let px = out.len();
    assert!(a.len() == 3 * px && holds.is_none_or(|v| v.len() == px));
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        // SAFETY: AVX2 is present (`avx2`).
        done = unsafe { pixel_sums_avx2(a, gain, holds, out) };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = avx2;
    for x in done..px {
        let d = pixel_sum(&a[3 * x..]) * gain;
        out[x] = if holds.is_none_or(|v| v[x] != 0) {
            d
        } else {
            0.0
        };
    }
}

/// [`pixel_sum`] of eight pixels' interleaved samples, bit for bit: the
/// channels split by blends and lane permutes (the compiler gathered them
/// a sample at a time, which cost more than the sums' test itself).
///
/// # Safety
/// AVX2 must be present.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn pixel_sums8(a: &[f32; 3 * SUM_PX]) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    // SAFETY: the three loads read `a`'s 24 samples.
    let (v0, v1, v2) = unsafe {
        (
            _mm256_loadu_ps(a.as_ptr()),
            _mm256_loadu_ps(a.as_ptr().add(8)),
            _mm256_loadu_ps(a.as_ptr().add(16)),
        )
    };
    // Sample 3x + c lies in lane (3x + c) % 8 of register (3x + c) / 8:
    // each channel takes lanes {0, 3, 6} (0x49), {1, 4, 7} (0x92) and
    // {2, 5} (0x24) from the three registers in turn, then its pixels'
    // order back.
    let r = _mm256_blend_ps::<0x24>(_mm256_blend_ps::<0x92>(v0, v1), v2);
    let g = _mm256_blend_ps::<0x49>(_mm256_blend_ps::<0x24>(v0, v1), v2);
    let b = _mm256_blend_ps::<0x92>(_mm256_blend_ps::<0x49>(v0, v1), v2);
    let r = _mm256_permutevar8x32_ps(r, _mm256_setr_epi32(0, 3, 6, 1, 4, 7, 2, 5));
    let g = _mm256_permutevar8x32_ps(g, _mm256_setr_epi32(1, 4, 7, 2, 5, 0, 3, 6));
    let b = _mm256_permutevar8x32_ps(b, _mm256_setr_epi32(2, 5, 0, 3, 6, 1, 4, 7));
    _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(_mm256_setzero_ps(), r), g), b)
}

/// All ones in the lanes of eight pixels whose `holds` byte is 0.
///
/// # Safety
/// AVX2 must be present.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn held_nowhere8(holds: &[u8; SUM_PX]) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    let bytes = _mm_cvtsi64_si128(i64::from_ne_bytes(*holds));
    let none = _mm_cmpeq_epi8(bytes, _mm_setzero_si128());
    _mm256_castsi256_ps(_mm256_cvtepi8_epi32(none))
}

/// [`larger_pixel_sums`] of the whole chunks of [`SUM_PX`] pixels, bit for
/// bit (the sums are never NaN, so the vector maximum is `f32::max`);
/// returns how many pixels it did.
///
/// # Safety
/// AVX2 must be present.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn larger_pixel_sums_avx2(a: &[f32], b: &[f32], holds: &[u8], out: &mut [f32]) -> usize {
    use std::arch::x86_64::*;
    let chunks = out.len() / SUM_PX;
    for (((o, a), b), v) in out
        .chunks_exact_mut(SUM_PX)
        .zip(a.chunks_exact(3 * SUM_PX))
        .zip(b.chunks_exact(3 * SUM_PX))
        .zip(holds.chunks_exact(SUM_PX))
    {
        // SAFETY: AVX2 is present; the store writes `o`'s eight values.
        unsafe {
            let larger = _mm256_max_ps(
                pixel_sums8(a.try_into().unwrap()),
                pixel_sums8(b.try_into().unwrap()),
            );
            let kept = _mm256_andnot_ps(held_nowhere8(v.try_into().unwrap()), larger);
            _mm256_storeu_ps(o.as_mut_ptr(), kept);
        }
    }
    chunks * SUM_PX
}

/// [`pixel_sums`] of the whole chunks of [`SUM_PX`] pixels, bit for bit;
/// returns how many pixels it did.
///
/// # Safety
/// AVX2 must be present.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn pixel_sums_avx2(a: &[f32], gain: f32, holds: Option<&[u8]>, out: &mut [f32]) -> usize {
    use std::arch::x86_64::*;
    let chunks = out.len() / SUM_PX;
    let gain = _mm256_set1_ps(gain);
    for (c, (o, a)) in out
        .chunks_exact_mut(SUM_PX)
        .zip(a.chunks_exact(3 * SUM_PX))
        .enumerate()
    {
        // SAFETY: AVX2 is present; the store writes `o`'s eight values.
        unsafe {
            let d = _mm256_mul_ps(pixel_sums8(a.try_into().unwrap()), gain);
            let d = match holds {
                Some(holds) => {
                    let v = &holds[c * SUM_PX..(c + 1) * SUM_PX];
                    _mm256_andnot_ps(held_nowhere8(v.try_into().unwrap()), d)
                }
                None => d,
            };
            _mm256_storeu_ps(o.as_mut_ptr(), d);
        }
    }
    chunks * SUM_PX
}

/// A row's per-channel minimum and maximum of an RGB8 frame over each
/// pixel's 3×3 neighbourhood inside the frame, on bytes (a vector holds
/// 32): the three rows' range per sample, then over three columns.
struct FrameRanges {
    lo: Vec<u8>,
    hi: Vec<u8>,
    /// The three rows' range per sample.
    rows_lo: Vec<u8>,
    rows_hi: Vec<u8>,
}

impl FrameRanges {
    /// Scratch for rows of `n` samples.
    fn new(n: usize) -> Self {
        FrameRanges {
            lo: vec![0; n],
            hi: vec![0; n],
            rows_lo: vec![0; n],
            rows_hi: vec![0; n],
        }
    }

    /// Row `y`'s ranges into `lo` and `hi`.
    #[inline(always)]
    fn compute(&mut self, frame: &[u8], (w, h): (usize, usize), y: usize) {
        let n = 3 * w;
        let (y0, y1) = (y.saturating_sub(1), (y + 1).min(h - 1));
        let row = |r: usize| &frame[r * n..(r + 1) * n];
        let (a, b, c) = (row(y0), row(y), row(y1));
        for (((l, u), (&a, &b)), &c) in self
            .rows_lo
            .iter_mut()
            .zip(self.rows_hi.iter_mut())
            .zip(a.iter().zip(b))
            .zip(c)
        {
            (*l, *u) = (a.min(b).min(c), a.max(b).max(c));
        }
        columns3(&self.rows_lo, &mut self.lo, u8::min);
        columns3(&self.rows_hi, &mut self.hi, u8::max);
    }
}

/// `out[3x + c]` = `op` over `row[3x' + c]` for x' in x−1 ..= x+1 inside
/// the row (interleaved RGB), for an `op` whose grouping does not matter
/// (a minimum or maximum of integers).
#[inline(always)]
fn columns3<T: Copy>(row: &[T], out: &mut [T], op: impl Fn(T, T) -> T) {
    let n = row.len();
    assert_eq!(out.len(), n);
    if n <= 3 {
        out.copy_from_slice(row);
        return;
    }
    for i in 0..3 {
        out[i] = op(row[i], row[i + 3]);
        out[n - 3 + i] = op(row[n - 3 + i], row[n - 6 + i]);
    }
    for (((o, &v), &l), &r) in out[3..n - 3]
        .iter_mut()
        .zip(&row[3..n - 3])
        .zip(&row[..n - 6])
        .zip(&row[6..])
    {
        *o = op(op(v, l), r);
    }
}

/// Where [`disagreement_of`] takes the model's rows from.
trait ModelRows {
    /// Row `r`'s ranges into `slot` of `ranges`.
    fn ranges_of(&mut self, r: usize, slot: usize, ranges: &mut RowRanges);
    /// Row `y`'s data mask (`None`: data everywhere); called only once row
    /// `y` went through [`Self::ranges_of`].
    fn holds(&self, y: usize) -> Option<&[u8]>;
}

/// A model resampled into the frame beforehand.
struct HeldRows<'a, T> {
    model_here: &'a [T],
    valid: Option<&'a [u8]>,
    w: usize,
}

impl<T: Copy + Into<f32>> ModelRows for HeldRows<'_, T> {
    #[inline(always)]
    fn ranges_of(&mut self, r: usize, slot: usize, ranges: &mut RowRanges) {
        let n = 3 * self.w;
        let holds = self.valid.map(|v| &v[r * self.w..(r + 1) * self.w]);
        ranges.compute(slot, &self.model_here[r * n..(r + 1) * n], holds);
    }

    #[inline(always)]
    fn holds(&self, y: usize) -> Option<&[u8]> {
        self.valid.map(|v| &v[y * self.w..(y + 1) * self.w])
    }
}

/// A source resampled a row at a time ([`warped_disagreement`]).
struct WarpedRows<'a, T> {
    src: &'a [T],
    map: MapRows,
    scale: f32,
    size: (usize, usize),
    /// The row being resampled.
    row: Vec<f32>,
    valid: &'a mut [u8],
}

impl<T: Channel> ModelRows for WarpedRows<'_, T> {
    #[inline(always)]
    fn ranges_of(&mut self, r: usize, slot: usize, ranges: &mut RowRanges) {
        let w = self.size.0;
        let valid_row = &mut self.valid[r * w..(r + 1) * w];
        warp_row_into(
            self.src,
            &self.map,
            r,
            self.scale,
            self.size,
            &mut self.row,
            valid_row,
        );
        ranges.compute(slot, &self.row, Some(&self.valid[r * w..(r + 1) * w]));
    }

    #[inline(always)]
    fn holds(&self, y: usize) -> Option<&[u8]> {
        let w = self.size.0;
        Some(&self.valid[y * w..(y + 1) * w])
    }
}

/// The body of [`disagreement`] over any [`ModelRows`]; with `wanted`,
/// only the rows it marks are computed (and the model's rows they need).
#[inline(always)]
fn disagreement_of<S: ModelRows>(
    frame: &[u8],
    rows: &mut S,
    gain: f32,
    (w, h): (usize, usize),
    wanted: Option<&[bool]>,
    out: &mut [f32],
    avx2: bool,
) {
    if w == 0 || h == 0 {
        return;
    }
    let wanted_row = |y: usize| wanted.is_none_or(|r| r[y]);
    // Row r's ranges serve rows r − 1 ..= r + 1.
    let needed = |r: usize| (r.saturating_sub(1)..(r + 2).min(h)).any(wanted_row);
    let inv = 1.0 / gain;
    let n = 3 * w;
    // Rows y−1, y, y+1's ranges over columns, row r in slot r % 3.
    let mut ranges = RowRanges::new(n);
    let (mut lo, mut hi, mut excess) = (vec![0.0f32; n], vec![0.0f32; n], vec![0.0f32; n]);
    for y in 0..h.min(2) {
        if needed(y) {
            rows.ranges_of(y, y % 3, &mut ranges);
        }
    }
    for y in 0..h {
        if y >= 1 && y + 1 < h && needed(y + 1) {
            let r = y + 1;
            rows.ranges_of(r, r % 3, &mut ranges);
        }
        if !wanted_row(y) {
            continue;
        }
        let (y0, y1) = (y.saturating_sub(1), (y + 1).min(h - 1));
        let frame_row = &frame[y * n..(y + 1) * n];
        if y1 - y0 == 2 {
            // Inside: the three rows' ranges and the excess in one pass,
            // folded in the same order as at the border below.
            let (l0, l1, l2) = (ranges.lo_of(y0), ranges.lo_of(y0 + 1), ranges.lo_of(y1));
            let (u0, u1, u2) = (ranges.hi_of(y0), ranges.hi_of(y0 + 1), ranges.hi_of(y1));
            for (i, (e, &f)) in excess.iter_mut().zip(frame_row).enumerate() {
                let l = min_of(min_of(l0[i], l1[i]), l2[i]);
                let u = max_of(max_of(u0[i], u1[i]), u2[i]);
                let v = f as f32 * inv;
                *e = excess_over(v, l, u);
            }
        } else {
            ranges.fold(y0, y1, &mut lo, &mut hi);
            for (((e, &f), &l), &u) in excess.iter_mut().zip(frame_row).zip(&lo).zip(&hi) {
                let v = f as f32 * inv;
                *e = excess_over(v, l, u);
            }
        }
        let out_row = &mut out[y * w..(y + 1) * w];
        pixel_sums(&excess, gain, rows.holds(y), out_row, avx2);
    }
}

/// Scratch of [`disagreement`]: three rows' per-channel minimum and maximum
/// over each pixel's three columns, pixels without data left out.
struct RowRanges {
    lo: Vec<f32>,
    hi: Vec<f32>,
    /// The row's values, `f32::MAX` (for `lo`) or `f32::MIN` (for `hi`)
    /// where the model has no data.
    held_lo: Vec<f32>,
    held_hi: Vec<f32>,
}

impl RowRanges {
    /// Scratch for rows of `n` samples.
    fn new(n: usize) -> Self {
        RowRanges {
            lo: vec![0.0; 3 * n],
            hi: vec![0.0; 3 * n],
            held_lo: vec![0.0; n],
            held_hi: vec![0.0; n],
        }
    }

    /// The ranges of rows `y0..=y1` folded into `lo` and `hi`.
    fn fold(&self, y0: usize, y1: usize, lo: &mut [f32], hi: &mut [f32]) {
        lo.copy_from_slice(self.lo_of(y0));
        hi.copy_from_slice(self.hi_of(y0));
        for r in y0 + 1..=y1 {
            for (l, &v) in lo.iter_mut().zip(self.lo_of(r)) {
                *l = min_of(*l, v);
            }
            for (u, &v) in hi.iter_mut().zip(self.hi_of(r)) {
                *u = max_of(*u, v);
            }
        }
    }

    fn lo_of(&self, y: usize) -> &[f32] {
        let n = self.held_lo.len();
        &self.lo[(y % 3) * n..(y % 3 + 1) * n]
    }

    fn hi_of(&self, y: usize) -> &[f32] {
        let n = self.held_hi.len();
        &self.hi[(y % 3) * n..(y % 3 + 1) * n]
    }

    #[inline(always)]
    fn compute<T: Copy + Into<f32>>(&mut self, slot: usize, row: &[T], valid: Option<&[u8]>) {
        let n = row.len();
        let lo = &mut self.lo[slot * n..(slot + 1) * n];
        let hi = &mut self.hi[slot * n..(slot + 1) * n];
        let Some(valid) = valid.filter(|v| v.contains(&0)) else {
            // Data everywhere (most rows): both ranges from the row itself.
            range3(row, hi, max_of);
            range3(row, lo, min_of);
            return;
        };
        // Every value, then the pixels without data patched: flat loops.
        for (l, &px) in self.held_lo.iter_mut().zip(row) {
            *l = px.into();
        }
        self.held_hi.copy_from_slice(&self.held_lo);
        // Eight pixels a word: words of pixels all with data (nearly all)
        // are skipped whole, not tested a byte at a time.
        for (c, word) in valid.chunks(8).enumerate() {
            if word.len() == 8 && !has_zero_byte(u64::from_ne_bytes(word.try_into().unwrap())) {
                continue;
            }
            for (k, _) in word.iter().enumerate().filter(|&(_, &v)| v == 0) {
                let x = 8 * c + k;
                self.held_lo[3 * x..3 * x + 3].fill(f32::MAX);
                self.held_hi[3 * x..3 * x + 3].fill(f32::MIN);
            }
        }
        range3(&self.held_lo, lo, min_of);
        range3(&self.held_hi, hi, max_of);
    }
}

/// Whether any of the eight bytes of `word` is zero: the top bit of a
/// byte of `word − 0x0101…` outside `word`'s own top bits is set first at
/// its lowest zero byte (a borrow starts only there).
#[inline(always)]
fn has_zero_byte(word: u64) -> bool {
    const ONES: u64 = u64::from_ne_bytes([0x01; 8]);
    const TOPS: u64 = u64::from_ne_bytes([0x80; 8]);
    word.wrapping_sub(ONES) & !word & TOPS != 0
}

/// `out[3x + c]` = `op` over `row[3x' + c]` for x' in x−1 ..= x+1 inside
/// the row (interleaved RGB).
/// Each value is `op(op(v, left), right)`, the order of the definition
/// (the value itself, then the left neighbour's, then the right one's),
/// in one pass that reads the row as it is (no converted copy).
#[inline(always)]
fn range3<T: Copy + Into<f32>>(row: &[T], out: &mut [f32], op: impl Fn(f32, f32) -> f32) {
    let n = row.len();
    assert_eq!(out.len(), n);
    if n <= 3 {
        for (o, &v) in out.iter_mut().zip(row) {
            *o = v.into();
        }
        return;
    }
    let f = |i: usize| -> f32 { row[i].into() };
    for i in 0..3 {
        out[i] = op(f(i), f(i + 3));
        out[n - 3 + i] = op(f(n - 3 + i), f(n - 6 + i));
    }
    for (((o, &v), &l), &r) in out[3..n - 3]
        .iter_mut()
        .zip(&row[3..n - 3])
        .zip(&row[..n - 6])
        .zip(&row[6..])
    {
        *o = op(op(v.into(), l.into()), r.into());
    }
}

/// [`learn`]'s class of a pixel that is glass: learned as it is.
pub const LEARN_AS_GLASS: u8 = 2;

/// Learns `frame / gain` into the model resampled into the frame's pixels
/// (`model_here`, updated in place), per pixel by `learn_as`: 0 agrees with
/// the model (fast), 1 disagrees (slowly), [`LEARN_AS_GLASS`] taken as it
/// is; and taken as it is where the model had no data.
pub fn learn(model_here: &mut [f32], valid: &[u8], frame: &[u8], gain: f32, learn_as: &[u8]) {
    assert!(model_here.len() == frame.len() && valid.len() == learn_as.len());
    assert_eq!(3 * valid.len(), frame.len());
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 is present (detected just above); the lengths are
        // checked above as `learn_avx2` requires.
        unsafe { learn_avx2(model_here, valid, frame, gain, learn_as) };
        return;
    }
    learn_plain(model_here, valid, frame, gain, learn_as, 0);
}

/// The rate [`learn`] takes a pixel's samples at.
#[inline(always)]
fn learning_rate(valid: u8, class: u8) -> f32 {
    match (valid, class) {
        (0, _) | (_, LEARN_AS_GLASS) => 1.0,
        (_, 0) => LEARN_RATE,
        _ => LEARN_RATE_FOREGROUND,
    }
}

/// [`learn`] of the pixels from `first` on, one sample at a time.
fn learn_plain(
    model_here: &mut [f32],
    valid: &[u8],
    frame: &[u8],
    gain: f32,
    learn_as: &[u8],
    first: usize,
) {
    let inv = 1.0 / gain;
    let samples = 3 * first..;
    for (i, (m, &f)) in model_here[samples.clone()]
        .iter_mut()
        .zip(&frame[samples])
        .enumerate()
    {
        let px = first + i / 3;
        *m += learning_rate(valid[px], learn_as[px]) * (f as f32 * inv - *m);
    }
}

/// [`learn`] eight pixels (24 samples, three AVX registers) at a time, bit
/// for bit: the rates are picked per pixel in one register and spread to
/// the samples by lane permutes, so they never go through memory (eight
/// scalar stores read back as wide loads stalled the loop); the sum and
/// products are the plain ones, unfused.
///
/// # Safety
/// AVX2 must be present; `model_here` and `frame` must hold three samples
/// per pixel of `valid`, and `learn_as` one per pixel.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn learn_avx2(
    model_here: &mut [f32],
    valid: &[u8],
    frame: &[u8],
    gain: f32,
    learn_as: &[u8],
) {
    use std::arch::x86_64::*;
    const PX: usize = 8;
    let inv = _mm256_set1_ps(1.0 / gain);
    let (one, fast, slow) = (
        _mm256_set1_ps(1.0),
        _mm256_set1_ps(LEARN_RATE),
        _mm256_set1_ps(LEARN_RATE_FOREGROUND),
    );
    let glass = _mm_set1_epi8(LEARN_AS_GLASS as i8);
    // Which pixel's rate each of a chunk's 24 samples takes.
    let spread = [
        _mm256_setr_epi32(0, 0, 0, 1, 1, 1, 2, 2),
        _mm256_setr_epi32(2, 3, 3, 3, 4, 4, 4, 5),
        _mm256_setr_epi32(5, 5, 6, 6, 6, 7, 7, 7),
    ];
    let chunks = valid.len() / PX;
    let (m, f) = (model_here.as_mut_ptr(), frame.as_ptr());
    for c in 0..chunks {
        // SAFETY (all the loads and stores): pixels c·8..c·8 + 8 and their
        // samples lie inside the slices (c < len / 8; lengths as required).
        let (v, class) = unsafe {
            (
                _mm_loadl_epi64(valid.as_ptr().add(c * PX).cast()),
                _mm_loadl_epi64(learn_as.as_ptr().add(c * PX).cast()),
            )
        };
        let as_is = _mm_or_si128(
            _mm_cmpeq_epi8(v, _mm_setzero_si128()),
            _mm_cmpeq_epi8(class, glass),
        );
        let agrees = _mm_cmpeq_epi8(class, _mm_setzero_si128());
        // The byte masks widened to the lanes of the pixels' rates.
        let (agrees, as_is) = (
            _mm256_castsi256_ps(_mm256_cvtepi8_epi32(agrees)),
            _mm256_castsi256_ps(_mm256_cvtepi8_epi32(as_is)),
        );
        let rates = _mm256_blendv_ps(slow, fast, agrees);
        let rates = _mm256_blendv_ps(rates, one, as_is);
        for (k, spread) in spread.iter().enumerate() {
            let at = 3 * PX * c + 8 * k;
            unsafe {
                let bytes = _mm_loadl_epi64(f.add(at).cast());
                let seen = _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(bytes));
                let old = _mm256_loadu_ps(m.add(at));
                let rate = _mm256_permutevar8x32_ps(rates, *spread);
                let step = _mm256_mul_ps(rate, _mm256_sub_ps(_mm256_mul_ps(seen, inv), old));
                _mm256_storeu_ps(m.add(at), _mm256_add_ps(old, step));
            }
        }
    }
    learn_plain(model_here, valid, frame, gain, learn_as, PX * chunks);
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A textured frame seen at pan `theta` (radians): a smooth pattern of
    /// the ray's azimuth and elevation.
    fn textured(w: usize, h: usize, f: f64, theta: f64) -> Vec<u8> {
        let (cx, cy) = crate::pipeline::geometry::principal_point(w as u32, h as u32);
        let mut out = vec![0u8; 3 * w * h];
        for y in 0..h {
            for x in 0..w {
                let az = ((x as f64 - cx) / f).atan() - theta;
                let el = (y as f64 - cy) / f;
                let v =
                    128.0 + 60.0 * (az * 40.0).sin() * (el * 23.0).cos() + 30.0 * (az * 97.0).cos();
                let i = 3 * (y * w + x);
                out[i] = v as u8;
                out[i + 1] = (v * 0.8) as u8;
                out[i + 2] = (255.0 - v) as u8;
            }
        }
        out
    }

    #[test]
    fn registration_finds_a_small_pan_to_a_tenth_of_a_pixel() {
        let (w, h, f) = (160, 120, 400.0);
        let model: Vec<f32> = textured(w, h, f, 0.0).iter().map(|&v| v as f32).collect();
        let skip = vec![0; w * h];
        // ±0.4° is ±2.8 px at this focal length.
        for px in [-2.6f64, 0.0, 0.7, 2.3] {
            let theta = (px / f).atan();
            let frame = textured(w, h, f, theta);
            let got = register(&frame, &model, &skip, (w, h), f).unwrap();
            assert!(
                ((got - theta) * f).abs() < 0.1,
                "{px} px: got {} px",
                got * f
            );
        }
    }

    /// The registration before coarse to fine: the whole one-pixel grid on
    /// all the samples, then the half-pixel parabola.
    fn register_on_the_whole_grid(
        frame: &[u8],
        model: &[f32],
        size: (usize, usize),
        f: f64,
    ) -> f64 {
        let skip = vec![0; size.0 * size.1];
        let fine = Samples {
            frame,
            model,
            skip: &skip,
            size,
            stride: REGISTRATION_STRIDE,
            row_stride: REGISTRATION_ROW_STRIDE,
        };
        let (step, half) = (
            1.0 / f,
            (REGISTRATION_RANGE_DEG.to_radians() * f).ceil() as i32,
        );
        let (k0, s0) = (-half..=half)
            .filter_map(|k| Some((k, fine.score(f, k as f64 * step)?)))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap();
        let d0 = k0 as f64 * step;
        let (sl, sr) = (
            fine.score(f, d0 - step / 2.0).unwrap(),
            fine.score(f, d0 + step / 2.0).unwrap(),
        );
        d0 + parabola_vertex(sl, s0, sr) * step / 2.0
    }

    /// The definition [`Samples::score`] is held to: one angle, its sums
    /// over the samples in order, each model sample [`bilinear_at`] of the
    /// point [`PanMap::apply`] gives.
    ///
    /// [`bilinear_at`]: super::super::buffers::bilinear_at
    fn score_reference(samples: &Samples<'_>, f: f64, delta: f64) -> Option<f64> {
        let (w, h) = samples.size;
        let (cx, cy) = crate::pipeline::geometry::principal_point(w as u32, h as u32);
        let map = PanMap::new(-delta, f, cx, cy);
        let (mut cc, mut cm, mut mm, mut n) = (0.0f64, 0.0f64, 0.0f64, 0usize);
        for y in (samples.row_stride / 2..h).step_by(samples.row_stride) {
            for x in (samples.stride / 2..w).step_by(samples.stride) {
                let i = y * w + x;
                let Some((sx, sy)) = map
                    .apply(x as f64, y as f64)
                    .and_then(|(sx, sy)| super::super::buffers::inside(sx, sy, (w, h)))
                else {
                    continue;
                };
                if samples.skip[i] != 0 {
                    continue;
                }
                let c = grey(samples.frame, i) as f64;
                let m = super::super::buffers::bilinear_at(samples.model, (w, h), sx, sy);
                let m = (m[0] + m[1] + m[2]) as f64;
                cc += c * c;
                cm += c * m;
                mm += m * m;
                n += 1;
            }
        }
        (n >= 64 && mm > 0.0).then(|| (cc - cm * cm / mm) / n as f64)
    }

    proptest! {
        #[test]
        fn the_scores_of_many_angles_are_each_ones_definition_bit_for_bit(
            seed in any::<u64>(),
            shift in -3.0f64..3.0,
            angles in 1usize..11,
            strides in (1usize..5, 1usize..5),
            skipped in 0u64..4,
        ) {
            let (w, h, f) = (61, 37, 150.0);
            let model: Vec<f32> = textured(w, h, f, 0.0).iter().map(|&v| v as f32 * 0.9).collect();
            let frame = textured(w, h, f, (shift / f).atan());
            let mut rng = seed;
            let skip: Vec<u8> = (0..w * h)
                .map(|_| {
                    rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    u8::from((rng >> 33) % 4 < skipped)
                })
                .collect();
            let samples = Samples {
                frame: &frame,
                model: &model,
                skip: &skip,
                size: (w, h),
                stride: strides.0,
                row_stride: strides.1,
            };
            // Some angles far enough for the samples to leave the model.
            let deltas: Vec<f64> = (0..angles).map(|k| (k as f64 * 7.3 - 20.0) / f).collect();
            let got = samples.scores(f, &deltas);
            for (&d, got) in deltas.iter().zip(got) {
                let want = score_reference(&samples, f, d);
                prop_assert_eq!(got.map(f64::to_bits), want.map(f64::to_bits), "delta {}", d * f);
            }
        }
    }

    #[test]
    fn coarse_to_fine_registration_finds_what_the_whole_grid_finds() {
        // A finer texture and a longer focal length than above: ±0.4° is
        // ±5.6 px, so the coarse grid has 13 points and the walk matters.
        let (w, h, f) = (320, 180, 800.0);
        let model: Vec<f32> = textured(w, h, f, 0.0).iter().map(|&v| v as f32).collect();
        let skip = vec![0; w * h];
        for px in [-5.4f64, -3.5, -1.2, 0.0, 0.45, 2.5, 4.9] {
            let theta = (px / f).atan();
            let frame = textured(w, h, f, theta);
            let got = register(&frame, &model, &skip, (w, h), f).unwrap();
            let whole = register_on_the_whole_grid(&frame, &model, (w, h), f);
            assert!(
                ((got - theta) * f).abs() < 0.1,
                "{px} px: got {} px",
                got * f
            );
            assert!(
                ((got - whole) * f).abs() < 1e-9,
                "{px} px: {} px, whole grid {} px",
                got * f,
                whole * f
            );
        }
    }

    #[test]
    fn too_few_coarse_samples_fall_back_to_the_whole_grid() {
        // 48×80 at stride 8 (48 rows) has 12 samples (fewer than 64); at
        // stride 4 (12 rows), 84.
        let (w, h, f) = (48, 80, 200.0);
        let model: Vec<f32> = textured(w, h, f, 0.0).iter().map(|&v| v as f32).collect();
        let theta = (0.8f64 / f).atan();
        let frame = textured(w, h, f, theta);
        let skip = vec![0; w * h];
        let got = register(&frame, &model, &skip, (w, h), f);
        assert!(
            got.is_some_and(|g| ((g - theta) * f).abs() < 0.3),
            "{got:?}"
        );
    }

    #[test]
    fn the_model_agrees_with_itself_and_disagrees_with_an_object() {
        let (w, h, f) = (64, 48, 60.0);
        let mut frame = textured(w, h, f, 0.0);
        let model: Vec<f32> = frame.iter().map(|&v| v as f32 * 0.5).collect();
        let valid = vec![1; w * h];
        let mut out = vec![0.0; w * h];
        disagreement(&frame, &model, Some(&valid), 2.0, (w, h), &mut out);
        assert!(
            out.iter().all(|&d| d < 1.0),
            "an exposure of 2 is not motion"
        );
        for y in 20..30 {
            for x in 20..30 {
                frame[3 * (y * w + x)..3 * (y * w + x) + 3].copy_from_slice(&[255, 0, 255]);
            }
        }
        disagreement(&frame, &model, Some(&valid), 2.0, (w, h), &mut out);
        assert!(out[25 * w + 25] > MOVING_L1);
        assert_eq!(out[5 * w + 5], 0.0);
    }

    proptest! {
        #[test]
        fn the_parabola_vertex_is_found(v in -0.9f64..0.9, k in 0.1f64..10.0, c in -5.0f64..5.0) {
            let p = |x: f64| k * (x - v) * (x - v) + c;
            prop_assert!((parabola_vertex(p(-1.0), p(0.0), p(1.0)) - v).abs() < 1e-9);
        }

        #[test]
        fn learning_moves_toward_the_frame_and_never_past_it(m in 0.0f32..255.0, f in 0u8..=255, fg in 0u8..2) {
            let mut model = [m; 3];
            learn(&mut model, &[1], &[f; 3], 1.0, &[fg]);
            let (lo, hi) = (m.min(f as f32), m.max(f as f32));
            prop_assert!(model[0] >= lo - 1e-3 && model[0] <= hi + 1e-3);
        }
    }

    proptest! {
        #[test]
        fn learning_is_its_definition_bit_for_bit(
            px in proptest::collection::vec((0.0f32..300.0, any::<u8>(), 0u8..2, 0u8..3), 1..60),
            gain in 0.5f32..2.0,
        ) {
            let model: Vec<f32> = px.iter().flat_map(|p| [p.0, p.0 * 0.5, p.0 + 1.0]).collect();
            let frame: Vec<u8> = px.iter().flat_map(|p| [p.1, p.1 / 2, 255 - p.1]).collect();
            let valid: Vec<u8> = px.iter().map(|p| p.2).collect();
            let class: Vec<u8> = px.iter().map(|p| p.3).collect();
            let mut got = model.clone();
            learn(&mut got, &valid, &frame, gain, &class);
            let mut plain = model.clone();
            learn_plain(&mut plain, &valid, &frame, gain, &class, 0);
            let inv = 1.0 / gain;
            for (i, &m) in model.iter().enumerate() {
                let rate = match (valid[i / 3], class[i / 3]) {
                    (0, _) | (_, LEARN_AS_GLASS) => 1.0,
                    (_, 0) => LEARN_RATE,
                    _ => LEARN_RATE_FOREGROUND,
                };
                let want = m + rate * (frame[i] as f32 * inv - m);
                prop_assert_eq!(got[i].to_bits(), want.to_bits(), "sample {}", i);
                prop_assert_eq!(plain[i].to_bits(), want.to_bits(), "plain, sample {}", i);
            }
        }
    }

    /// The definition [`disagreement`] is held to: per pixel, the range
    /// over the 3×3 neighbours that hold data.
    fn disagreement_reference(
        frame: &[u8],
        model_here: &[f32],
        valid: Option<&[u8]>,
        gain: f32,
        (w, h): (usize, usize),
        out: &mut [f32],
    ) {
        let inv = 1.0 / gain;
        let holds = |j: usize| valid.is_none_or(|v| v[j] != 0);
        for y in 0..h {
            let (y0, y1) = (y.saturating_sub(1), (y + 1).min(h - 1));
            for x in 0..w {
                let i = y * w + x;
                if !holds(i) {
                    out[i] = 0.0;
                    continue;
                }
                let (x0, x1) = (x.saturating_sub(1), (x + 1).min(w - 1));
                let mut lo = [f32::MAX; 3];
                let mut hi = [f32::MIN; 3];
                for j in (y0..=y1).flat_map(|yy| (x0..=x1).map(move |xx| yy * w + xx)) {
                    if holds(j) {
                        for c in 0..3 {
                            lo[c] = lo[c].min(model_here[3 * j + c]);
                            hi[c] = hi[c].max(model_here[3 * j + c]);
                        }
                    }
                }
                let mut d = 0.0;
                for c in 0..3 {
                    let v = frame[3 * i + c] as f32 * inv;
                    d += (v - hi[c]).max(lo[c] - v).max(0.0);
                }
                out[i] = d * gain;
            }
        }
    }

    proptest! {
        #[test]
        fn the_pixel_sums_are_their_definition_bit_for_bit(
            px in 0usize..40,
            seed in any::<u64>(),
            gain in 0.5f32..2.0,
            with_holds in any::<bool>(),
        ) {
            let mut rng = seed;
            let mut next = move || {
                rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (rng >> 33) as u32
            };
            let mut value = || (next() % 8000) as f32 / 10.0;
            let a: Vec<f32> = (0..3 * px).map(|_| value()).collect();
            let b: Vec<f32> = (0..3 * px).map(|_| value()).collect();
            let holds: Vec<u8> = (0..px).map(|x| u8::from((a[3 * x] as u32) % 3 != 0)).collect();
            let sum = |v: &[f32], x: usize| {
                let mut d = 0.0;
                for c in 0..3 {
                    d += v[3 * x + c];
                }
                d
            };
            #[cfg(target_arch = "x86_64")]
            let avx2 = is_x86_feature_detected!("avx2");
            #[cfg(not(target_arch = "x86_64"))]
            let avx2 = false;
            let mut got = vec![7.0; px];
            larger_pixel_sums(&a, &b, &holds, &mut got, avx2);
            for x in 0..px {
                let want = if holds[x] != 0 { sum(&a, x).max(sum(&b, x)) } else { 0.0 };
                prop_assert_eq!(got[x].to_bits(), want.to_bits(), "larger, pixel {}", x);
            }
            let holds = with_holds.then_some(&holds[..]);
            pixel_sums(&a, gain, holds, &mut got, avx2);
            for x in 0..px {
                let kept = holds.is_none_or(|v| v[x] != 0);
                let want = if kept { sum(&a, x) * gain } else { 0.0 };
                prop_assert_eq!(got[x].to_bits(), want.to_bits(), "gain, pixel {}", x);
            }
        }

        #[test]
        fn a_zero_byte_is_found_in_any_word(
            bytes in proptest::array::uniform8(prop_oneof![Just(0u8), Just(1), Just(0x80), Just(0x81), Just(0xff), any::<u8>()]),
        ) {
            prop_assert_eq!(has_zero_byte(u64::from_ne_bytes(bytes)), bytes.contains(&0));
        }
    }

    proptest! {
        #[test]
        fn disagreement_is_its_definition_bit_for_bit(
            w in 1usize..20,
            h in 1usize..7,
            seed in any::<u64>(),
            gain in 0.5f32..2.0,
            with_valid in any::<bool>(),
        ) {
            let mut rng = seed;
            let mut next = move || {
                rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (rng >> 33) as u32
            };
            let frame: Vec<u8> = (0..3 * w * h).map(|_| next() as u8).collect();
            let model: Vec<f32> = (0..3 * w * h).map(|_| (next() % 2600) as f32 / 10.0).collect();
            let valid: Vec<u8> = (0..w * h).map(|_| u8::from(next() % 4 != 0)).collect();
            let valid = with_valid.then_some(&valid[..]);
            let (mut got, mut want) = (vec![7.0; w * h], vec![9.0; w * h]);
            disagreement(&frame, &model, valid, gain, (w, h), &mut got);
            disagreement_reference(&frame, &model, valid, gain, (w, h), &mut want);
            let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
            prop_assert_eq!(bits(&got), bits(&want));
        }
    }

    proptest! {
        #[test]
        fn the_disagreement_of_some_rows_is_the_whole_ones_there(
            w in 1usize..9,
            h in 1usize..9,
            seed in any::<u64>(),
            rows in proptest::collection::vec(any::<bool>(), 9),
            gain in 0.5f32..2.0,
        ) {
            let (frame, reference) = two_random_frames(seed, w * h);
            let mut want = vec![7.0; w * h];
            disagreement(&frame, &reference, None, gain, (w, h), &mut want);
            let mut got = vec![9.0; w * h];
            disagreement_on_rows(&frame, &reference, gain, (w, h), &rows[..h], &mut got);
            for y in 0..h {
                for x in 0..w {
                    let want = if rows[y] { want[y * w + x] } else { 9.0 };
                    prop_assert_eq!(got[y * w + x].to_bits(), want.to_bits(), "pixel {} {}", x, y);
                }
            }
        }
    }

    proptest! {
        #[test]
        fn the_warped_disagreement_is_warp_then_disagreement_bit_for_bit(
            seed in any::<u64>(),
            theta in -0.3f64..0.3,
            scale in 0.5f32..2.0,
            gain in 0.5f32..2.0,
        ) {
            let (w, h) = (23, 9);
            let (frame, src) = two_random_frames(seed, w * h);
            let map = PanMap::new(theta, 25.0, 11.0, 4.0);
            let (mut here, mut want_valid) = (vec![0.0; 3 * w * h], vec![7; w * h]);
            super::super::buffers::warp_rgb(&src, &map, scale, (w, h), &mut here, &mut want_valid);
            let mut want = vec![1.0; w * h];
            disagreement(&frame, &here, Some(&want_valid), gain, (w, h), &mut want);
            let (mut got, mut got_valid) = (vec![2.0; w * h], vec![9; w * h]);
            let source = Resampled { src: &src[..], to_src: &map, scale };
            warped_disagreement(&frame, source, gain, (w, h), &mut got_valid, &mut got);
            let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
            prop_assert_eq!(bits(&got), bits(&want));
            prop_assert_eq!(got_valid, want_valid);
        }
    }

    /// Two RGB8 frames of `pixels` pixels of noise from `seed`.
    fn two_random_frames(seed: u64, pixels: usize) -> (Vec<u8>, Vec<u8>) {
        let mut rng = seed;
        let mut next = move || {
            rng = rng
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (rng >> 33) as u8
        };
        let frame = (0..3 * pixels).map(|_| next()).collect();
        let src = (0..3 * pixels).map(|_| next()).collect();
        (frame, src)
    }

    /// The definition [`reverse_warped_disagreement`] is held to: per
    /// pixel, the source's bilinear sample against the frame's 3×3 range.
    fn reverse_reference(
        frame: &[u8],
        src: &[u8],
        map: &PanMap,
        scale: f32,
        (w, h): (usize, usize),
    ) -> Vec<f32> {
        let rows = MapRows::new(map, w);
        let mut out = vec![0.0; w * h];
        for y in 0..h {
            let row = rows.row(y);
            let (y0, y1) = (y.saturating_sub(1), (y + 1).min(h - 1));
            for x in 0..w {
                let Some((sx, sy)) = rows.inside(x, row, (w, h)) else {
                    continue;
                };
                let v = super::super::buffers::bilinear_at(src, (w, h), sx, sy);
                let (x0, x1) = (x.saturating_sub(1), (x + 1).min(w - 1));
                let mut excess = 0.0;
                for (c, &vc) in v.iter().enumerate() {
                    let (mut lo, mut hi) = (u8::MAX, u8::MIN);
                    for yy in y0..=y1 {
                        for xx in x0..=x1 {
                            let p = frame[3 * (yy * w + xx) + c];
                            (lo, hi) = (lo.min(p), hi.max(p));
                        }
                    }
                    let vc = vc * scale;
                    excess += (vc - hi as f32).max(lo as f32 - vc).max(0.0);
                }
                out[y * w + x] = excess;
            }
        }
        out
    }

    proptest! {
        #[test]
        fn the_reverse_disagreement_is_its_definition_bit_for_bit(
            seed in any::<u64>(),
            theta in -0.3f64..0.3,
            scale in 0.5f32..2.0,
            w in 1usize..30,
            h in 1usize..9,
        ) {
            let (frame, src) = two_random_frames(seed, w * h);
            let map = PanMap::new(theta, 25.0, w as f64 / 2.0, h as f64 / 2.0);
            let mut got = vec![3.0; w * h];
            let source = Resampled { src: &src[..], to_src: &map, scale };
            reverse_warped_disagreement(&frame, source, (w, h), &mut got);
            let want = reverse_reference(&frame, &src, &map, scale, (w, h));
            let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
            prop_assert_eq!(bits(&got), bits(&want));
        }
    }

    proptest! {
        #[test]
        fn both_registered_tests_at_once_are_the_two_apart_bit_for_bit(
            seed in any::<u64>(),
            theta in -0.3f64..0.3,
            scale in 0.5f32..2.0,
            w in 1usize..30,
            h in 1usize..9,
        ) {
            let (frame, src) = two_random_frames(seed, w * h);
            let map = PanMap::new(theta, 25.0, w as f64 / 2.0, h as f64 / 2.0);
            let source = Resampled { src: &src[..], to_src: &map, scale };
            let (mut forward, mut want_valid) = (vec![2.0; w * h], vec![9; w * h]);
            warped_disagreement(&frame, source, 1.0, (w, h), &mut want_valid, &mut forward);
            let mut reverse = vec![3.0; w * h];
            reverse_warped_disagreement(&frame, source, (w, h), &mut reverse);
            let want: Vec<f32> = forward.iter().zip(&reverse).map(|(a, &b)| a.max(b)).collect();
            let (mut got, mut got_valid) = (vec![5.0; w * h], vec![7; w * h]);
            registered_disagreement(&frame, source, (w, h), &mut got_valid, &mut got);
            let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
            prop_assert_eq!(bits(&got), bits(&want));
            prop_assert_eq!(got_valid, want_valid);
        }
    }

    #[test]
    fn the_exposure_gain_is_the_ratio() {
        let (w, h) = (40, 40);
        let frame = vec![120u8; 3 * w * h];
        let model = vec![100.0f32; 3 * w * h];
        let g = exposure_gain(&frame, &model, &vec![1; w * h], &vec![0; w * h], w).unwrap();
        assert!((g - 1.2).abs() < 1e-5);
    }
}
