//! The cycle's pure logic: which frames pair up, which restored images each
//! pair writes, calibration tracking, reconnect backoff. No I/O.
//!
//! The camera alternates between two positions, P0 and P0 + θ. Each new frame
//! pairs with the previous frame when that one was taken at the other
//! position: frames A (P0), B (P0+θ), C (P0), … give the pairs (A, B) with
//! commanded +θ, (B, C) with −θ, and so on. A pair restores both its frames;
//! to write every frame exactly once, a pair writes its newer (rotated) frame,
//! and also its reference frame when that one has not been written yet (the
//! first pair after a start or a break). A frame that ends up with no partner
//! (the pan unit did not answer, the camera was lost, shutdown) is written as
//! unrestored, with the reason.

use std::collections::VecDeque;
use std::time::Duration;

/// A captured frame and where the camera was.
#[derive(Debug, Clone, PartialEq)]
pub struct Captured<F> {
    pub frame: F,
    /// The commanded position the frame was taken at; `None` when the pan
    /// unit did not confirm the move, so the position is unknown.
    pub position_deg: Option<f64>,
    /// The position the device reported after its move, where it has one.
    pub reported_deg: Option<f64>,
    /// The cycle the frame was captured in.
    pub cycle: u64,
}

/// Why a frame was written without restoration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Unpaired {
    /// The pan unit did not answer, so there is no rotated partner.
    PanSilent,
    /// The camera was lost before the partner frame was taken.
    CameraLost,
    /// The daemon stopped before the partner frame was taken.
    Shutdown,
    /// The restoration of its pair failed.
    RestoreFailed,
    /// Its partner frame was dropped because restoration was behind.
    PartnerDropped,
}

impl Unpaired {
    pub fn reason(self) -> &'static str {
        match self {
            Unpaired::PanSilent => "pan unit not answering",
            Unpaired::CameraLost => "camera lost before the paired frame was taken",
            Unpaired::Shutdown => "stopped before the paired frame was taken",
            Unpaired::RestoreFailed => "restoration failed",
            Unpaired::PartnerDropped => "restoration was behind: the paired frame was dropped",
        }
    }
}

/// Why the stream of frames has a gap: the frame before the break and the
/// one after it must not be paired.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChainBreak {
    /// The camera was lost (it may come back).
    CameraLost,
    /// The daemon is stopping (or the cycle limit was reached): no frame
    /// follows.
    Shutdown,
    /// This many frames were captured but dropped before restoration
    /// because it was behind.
    Dropped(u64),
}

impl ChainBreak {
    /// The reason a frame left without a partner by this break is written
    /// unrestored.
    pub fn unpaired(self) -> Unpaired {
        match self {
            ChainBreak::CameraLost => Unpaired::CameraLost,
            ChainBreak::Shutdown => Unpaired::Shutdown,
            ChainBreak::Dropped(_) => Unpaired::PartnerDropped,
        }
    }
}

/// What the capture stage hands the restore stage, in capture order.
#[derive(Debug, Clone, PartialEq)]
pub enum StreamItem<F> {
    Frame(Captured<F>),
    Break(ChainBreak),
}

/// Work the pairing hands on.
#[derive(Debug, Clone)]
pub enum Job<F> {
    /// Restore this pair.
    Pair(PairJob<F>),
    /// Write this frame as it was captured, marked unrestored.
    Unrestored { frame: Captured<F>, why: Unpaired },
}

/// A pair to restore.
#[derive(Debug, Clone)]
pub struct PairJob<F> {
    pub reference: Captured<F>,
    pub rotated: Captured<F>,
    /// Rotated position minus reference position, as commanded.
    pub commanded_deg: f64,
    /// Where the angle search starts: the difference of the device's
    /// reported positions where it has them, else the commanded angle.
    pub seed_deg: f64,
    /// Write the reference frame's restoration too (it has not been
    /// written by an earlier pair).
    pub write_reference: bool,
}

impl<F> Job<F> {
    /// The frames this job writes, in order, and whether restored.
    pub fn written(&self) -> Vec<(&Captured<F>, bool)> {
        match self {
            Job::Pair(pair) => {
                let reference = pair.write_reference.then_some((&pair.reference, true));
                reference
                    .into_iter()
                    .chain([(&pair.rotated, true)])
                    .collect()
            }
            Job::Unrestored { frame, .. } => vec![(frame, false)],
        }
    }
}

/// Smallest position difference that counts as a pan, degrees.
const MIN_PAN_DEG: f64 = 0.1;

/// Pairs each new frame with the previous one.
#[derive(Debug)]
pub struct Pairing<F> {
    held: Option<(Captured<F>, bool)>,
}

impl<F> Default for Pairing<F> {
    fn default() -> Self {
        Pairing { held: None }
    }
}

impl<F: Clone> Pairing<F> {
    pub fn new() -> Self {
        Self::default()
    }

    /// A new frame. Returns the jobs it causes, in order: at most an
    /// unrestored write of the previous frame, then a pair.
    pub fn push(&mut self, captured: Captured<F>) -> Vec<Job<F>> {
        let mut jobs = Vec::new();
        if let Some((previous, previous_written)) = self.held.take() {
            match pan_between(&previous, &captured) {
                Some(commanded_deg) => {
                    let seed_deg = match (previous.reported_deg, captured.reported_deg) {
                        (Some(a), Some(b))
                            if ((b - a) - commanded_deg).abs() < commanded_deg.abs() =>
                        {
                            b - a
                        }
                        _ => commanded_deg,
                    };
                    jobs.push(Job::Pair(PairJob {
                        reference: previous,
                        rotated: captured.clone(),
                        commanded_deg,
                        seed_deg,
                        write_reference: !previous_written,
                    }));
                    self.held = Some((captured, true));
                    return jobs;
                }
                None if !previous_written => jobs.push(Job::Unrestored {
                    frame: previous,
                    why: Unpaired::PanSilent,
                }),
                None => {}
            }
        }
        self.held = Some((captured, false));
        jobs
    }

    /// Ends the chain (camera lost, shutdown): the held frame, if not yet
    /// written, is written unrestored.
    pub fn break_chain(&mut self, why: Unpaired) -> Option<Job<F>> {
        match self.held.take() {
            Some((frame, false)) => Some(Job::Unrestored { frame, why }),
            _ => None,
        }
    }

    /// True when a frame is held waiting for its partner.
    pub fn holding(&self) -> bool {
        self.held.is_some()
    }
}

/// The commanded pan from `a` to `b`, if both positions are known and differ.
fn pan_between<F>(a: &Captured<F>, b: &Captured<F>) -> Option<f64> {
    commanded_pan(a.position_deg, b.position_deg)
}

fn commanded_pan(a: Option<f64>, b: Option<f64>) -> Option<f64> {
    let delta = b? - a?;
    (delta.abs() >= MIN_PAN_DEG).then_some(delta)
}

/// True when a frame at commanded position `b` pairs with the frame before
/// it, at `a` (both known, and apart by a pan).
pub fn forms_pair(a: Option<f64>, b: Option<f64>) -> bool {
    commanded_pan(a, b).is_some()
}

/// The two positions the camera alternates between.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Alternation {
    pub home_deg: f64,
    pub angle_deg: f64,
    at_home: bool,
}

impl Alternation {
    pub fn new(home_deg: f64, angle_deg: f64) -> Self {
        Alternation {
            home_deg,
            angle_deg,
            at_home: true,
        }
    }

    /// The position the camera is (or should be) at now.
    pub fn current(&self) -> f64 {
        if self.at_home {
            self.home_deg
        } else {
            self.home_deg + self.angle_deg
        }
    }

    /// The position the next move goes to.
    pub fn other(&self) -> f64 {
        if self.at_home {
            self.home_deg + self.angle_deg
        } else {
            self.home_deg
        }
    }

    /// Switches to the other position and returns it.
    pub fn advance(&mut self) -> f64 {
        self.at_home = !self.at_home;
        self.current()
    }

    /// Changes the pan angle (config reload); takes effect at the next move.
    pub fn set_angle(&mut self, angle_deg: f64) {
        self.angle_deg = angle_deg;
    }
}

/// A calibration problem that persists over the last several pairs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CalibrationIssue {
    /// The camera turns the other way than commanded.
    OppositeSign,
    /// The camera turns a persistently different amount than commanded:
    /// estimated / commanded.
    Scale { ratio: f64 },
    /// The estimate keeps landing on the edge of the angle search range.
    SearchEdge,
    /// The frames' own lens estimate puts f this far from camera.focal_px.
    Focal { configured: f64, measured: f64 },
}

impl CalibrationIssue {
    /// The warning, naming the config key to fix.
    pub fn message(&self) -> String {
        match self {
            CalibrationIssue::OppositeSign => {
                "the camera turns opposite to the commanded direction: flip ptz.direction_sign".to_string()
            }
            CalibrationIssue::Scale { ratio } => format!(
                "the camera turns {ratio:.3} times the commanded angle: multiply ptz.units_per_degree by {:.3}",
                1.0 / ratio
            ),
            CalibrationIssue::SearchEdge => "the estimated pan angle keeps hitting the edge of the search range: \
                 check ptz.direction_sign and ptz.units_per_degree, or widen pipeline.search_range_deg"
                .to_string(),
            CalibrationIssue::Focal { configured, measured } => format!(
                "camera.focal_px is {configured} but the frames say {measured:.1} ({:+.1} %): run wiperd --calibrate, or set camera.focal_px = {measured:.1}",
                100.0 * (measured / configured - 1.0)
            ),
        }
    }

    fn same_kind(&self, other: &CalibrationIssue) -> bool {
        std::mem::discriminant(self) == std::mem::discriminant(other)
    }
}

/// Watches commanded against estimated angles.
#[derive(Debug)]
pub struct Calibration {
    window: VecDeque<(f64, f64, f64)>,
    size: usize,
    search_range_deg: f64,
    reported: Option<CalibrationIssue>,
}

/// Relative gap between estimate and command that counts as miscalibrated.
const SCALE_TOLERANCE: f64 = 0.1;

impl Calibration {
    /// Judges over the last `window` pairs.
    pub fn new(window: usize, search_range_deg: f64) -> Self {
        Calibration {
            window: VecDeque::new(),
            size: window.max(1),
            search_range_deg,
            reported: None,
        }
    }

    pub fn set_search_range(&mut self, search_range_deg: f64) {
        self.search_range_deg = search_range_deg;
    }

    /// One pair's seed and commanded angle and its estimate. Returns an issue
    /// when it has persisted over the whole window and was not reported yet.
    pub fn observe(
        &mut self,
        commanded_deg: f64,
        seed_deg: f64,
        estimated_deg: f64,
    ) -> Option<CalibrationIssue> {
        if self.window.len() == self.size {
            self.window.pop_front();
        }
        self.window
            .push_back((commanded_deg, seed_deg, estimated_deg));
        let issue = self.judge();
        match (issue, self.reported) {
            (None, _) => {
                // Only forget an issue once the window is clear of it, so a
                // noisy estimate does not make the warning flap.
                if self.window.len() == self.size {
                    self.reported = None;
                }
                None
            }
            (Some(new), Some(old)) if new.same_kind(&old) => None,
            (Some(new), _) => {
                self.reported = Some(new);
                Some(new)
            }
        }
    }

    fn judge(&self) -> Option<CalibrationIssue> {
        if self.window.len() < self.size {
            return None;
        }
        let edge = 0.95 * self.search_range_deg;
        if self.search_range_deg > 0.0
            && self
                .window
                .iter()
                .all(|&(_, seed, est)| (est - seed).abs() >= edge)
        {
            return Some(CalibrationIssue::SearchEdge);
        }
        if self
            .window
            .iter()
            .all(|&(cmd, _, est)| cmd * est < 0.0 && est.abs() > MIN_PAN_DEG)
        {
            return Some(CalibrationIssue::OppositeSign);
        }
        let ratios: Vec<f64> = self.window.iter().map(|&(cmd, _, est)| est / cmd).collect();
        let all_high = ratios.iter().all(|r| *r > 1.0 + SCALE_TOLERANCE);
        let all_low = ratios
            .iter()
            .all(|r| *r < 1.0 - SCALE_TOLERANCE && *r > 0.0);
        if all_high || all_low {
            let mean = ratios.iter().sum::<f64>() / ratios.len() as f64;
            return Some(CalibrationIssue::Scale { ratio: mean });
        }
        None
    }
}

/// Relative gap between the configured f and the frames' own estimate that
/// counts as a wrong focal length.
pub const FOCAL_TOLERANCE: f64 = 0.03;

/// The issue when the frames' estimate of f (with its sigma) lies more than
/// [`FOCAL_TOLERANCE`] from the configured f, beyond its own uncertainty.
pub fn focal_issue(configured: f64, measured: f64, sigma: f64) -> Option<CalibrationIssue> {
    let gap = (measured - configured).abs();
    (gap > FOCAL_TOLERANCE * configured && gap > 3.0 * sigma).then_some(CalibrationIssue::Focal {
        configured,
        measured,
    })
}

/// Exponential reconnect backoff.
#[derive(Debug, Clone)]
pub struct Backoff {
    initial: Duration,
    max: Duration,
    next: Duration,
}

impl Backoff {
    pub fn new(initial: Duration, max: Duration) -> Self {
        Backoff {
            initial,
            max,
            next: initial,
        }
    }

    /// The wait before the next attempt; doubles each call up to the maximum.
    pub fn next_delay(&mut self) -> Duration {
        let delay = self.next;
        self.next = (self.next * 2).min(self.max);
        delay
    }

    pub fn reset(&mut self) {
        self.next = self.initial;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn cap(id: u32, pos: Option<f64>) -> Captured<u32> {
        Captured {
            frame: id,
            position_deg: pos,
            reported_deg: None,
            cycle: id as u64,
        }
    }

    /// Frames each job writes: (frame id, restored?).
    fn written(jobs: &[Job<u32>]) -> Vec<(u32, bool)> {
        jobs.iter()
            .flat_map(Job::written)
            .map(|(c, restored)| (c.frame, restored))
            .collect()
    }

    #[test]
    fn alternating_frames_pair_with_their_predecessor() {
        let mut p = Pairing::new();
        assert!(p.push(cap(0, Some(0.0))).is_empty());
        let jobs = p.push(cap(1, Some(5.0)));
        match &jobs[..] {
            [
                Job::Pair(PairJob {
                    reference,
                    rotated,
                    commanded_deg,
                    seed_deg,
                    write_reference,
                }),
            ] => {
                assert_eq!((reference.frame, rotated.frame), (0, 1));
                assert_eq!(*commanded_deg, 5.0);
                assert_eq!(*seed_deg, 5.0);
                assert!(*write_reference);
            }
            other => panic!("unexpected {other:?}"),
        }
        let jobs = p.push(cap(2, Some(0.0)));
        match &jobs[..] {
            [
                Job::Pair(PairJob {
                    reference,
                    rotated,
                    commanded_deg,
                    write_reference,
                    ..
                }),
            ] => {
                assert_eq!((reference.frame, rotated.frame), (1, 2));
                assert_eq!(*commanded_deg, -5.0);
                assert!(!*write_reference);
            }
            other => panic!("unexpected {other:?}"),
        }
    }

    #[test]
    fn reported_positions_seed_the_search() {
        let mut p = Pairing::new();
        p.push(Captured {
            frame: 0u32,
            position_deg: Some(0.0),
            reported_deg: Some(0.02),
            cycle: 0,
        });
        let jobs = p.push(Captured {
            frame: 1,
            position_deg: Some(5.0),
            reported_deg: Some(5.12),
            cycle: 1,
        });
        match &jobs[..] {
            [
                Job::Pair(PairJob {
                    seed_deg,
                    commanded_deg,
                    ..
                }),
            ] => {
                assert!((seed_deg - 5.10).abs() < 1e-9);
                assert_eq!(*commanded_deg, 5.0);
            }
            other => panic!("unexpected {other:?}"),
        }
    }

    #[test]
    fn silent_pan_unit_writes_frames_unrestored_once() {
        let mut p = Pairing::new();
        let mut jobs = p.push(cap(0, Some(0.0)));
        jobs.extend(p.push(cap(1, None)));
        jobs.extend(p.push(cap(2, None)));
        jobs.extend(p.break_chain(Unpaired::Shutdown));
        assert_eq!(written(&jobs), vec![(0, false), (1, false), (2, false)]);
        assert!(matches!(
            jobs[0],
            Job::Unrestored {
                why: Unpaired::PanSilent,
                ..
            }
        ));
        assert!(matches!(
            jobs[2],
            Job::Unrestored {
                why: Unpaired::Shutdown,
                ..
            }
        ));
    }

    #[test]
    fn break_after_pair_writes_nothing_more() {
        let mut p = Pairing::new();
        p.push(cap(0, Some(0.0)));
        p.push(cap(1, Some(5.0)));
        assert!(p.break_chain(Unpaired::CameraLost).is_none());
        assert!(!p.holding());
    }

    proptest! {
        /// Whatever mix of successful and failed moves, every frame is
        /// written exactly once, in capture order.
        #[test]
        fn every_frame_written_exactly_once(moves in proptest::collection::vec(any::<bool>(), 0..60), breaks in proptest::collection::vec(0usize..60, 0..5)) {
            let mut p = Pairing::new();
            let mut alt = Alternation::new(0.0, 5.0);
            let mut jobs = Vec::new();
            for (i, &ok) in moves.iter().enumerate() {
                if breaks.contains(&i) {
                    jobs.extend(p.break_chain(Unpaired::CameraLost));
                }
                let pos = if ok { Some(alt.advance()) } else { None };
                jobs.extend(p.push(cap(i as u32, pos)));
            }
            jobs.extend(p.break_chain(Unpaired::Shutdown));
            let ids: Vec<u32> = written(&jobs).into_iter().map(|(id, _)| id).collect();
            prop_assert_eq!(ids, (0..moves.len() as u32).collect::<Vec<_>>());
        }
    }

    #[test]
    fn alternation_switches_between_home_and_angle() {
        let mut a = Alternation::new(10.0, 5.0);
        assert_eq!(a.current(), 10.0);
        assert_eq!(a.advance(), 15.0);
        assert_eq!(a.advance(), 10.0);
        a.set_angle(-3.0);
        assert_eq!(a.advance(), 7.0);
    }

    #[test]
    fn calibration_accepts_small_errors() {
        let mut c = Calibration::new(5, 1.0);
        for i in 0..20 {
            let cmd = if i % 2 == 0 { 5.0 } else { -5.0 };
            assert_eq!(c.observe(cmd, cmd, cmd * 1.03), None);
        }
    }

    #[test]
    fn calibration_warns_once_on_persistent_scale_error() {
        let mut c = Calibration::new(5, 3.0);
        let mut issues = Vec::new();
        for i in 0..12 {
            let cmd = if i % 2 == 0 { 5.0 } else { -5.0 };
            issues.extend(c.observe(cmd, cmd, cmd * 1.4));
        }
        assert_eq!(issues.len(), 1);
        match issues[0] {
            CalibrationIssue::Scale { ratio } => assert!((ratio - 1.4).abs() < 1e-9),
            other => panic!("unexpected {other:?}"),
        }
        assert!(issues[0].message().contains("ptz.units_per_degree"));
    }

    #[test]
    fn calibration_detects_opposite_sign_and_search_edge() {
        let mut c = Calibration::new(3, 20.0);
        let issues: Vec<_> = (0..3).filter_map(|_| c.observe(5.0, 5.0, -5.0)).collect();
        assert_eq!(issues, vec![CalibrationIssue::OppositeSign]);
        assert!(issues[0].message().contains("ptz.direction_sign"));

        let mut c = Calibration::new(3, 1.0);
        let issues: Vec<_> = (0..3).filter_map(|_| c.observe(5.0, 5.0, 4.0)).collect();
        assert_eq!(issues, vec![CalibrationIssue::SearchEdge]);
        assert!(issues[0].message().contains("pipeline.search_range_deg"));
    }

    #[test]
    fn calibration_one_outlier_does_not_warn() {
        let mut c = Calibration::new(4, 3.0);
        let estimates = [5.0 * 1.5, 5.0 * 1.5, 5.02, 5.0 * 1.5, 5.0 * 1.5, 5.01];
        assert!(estimates.iter().all(|&e| c.observe(5.0, 5.0, e).is_none()));
    }

    #[test]
    fn a_focal_length_a_few_percent_off_is_an_issue() {
        assert_eq!(focal_issue(560.0, 570.0, 0.5), None);
        assert_eq!(
            focal_issue(560.0, 600.0, 20.0),
            None,
            "within its own doubt"
        );
        let issue = focal_issue(560.0, 600.0, 0.5).unwrap();
        assert_eq!(
            issue,
            CalibrationIssue::Focal {
                configured: 560.0,
                measured: 600.0
            }
        );
        let m = issue.message();
        assert!(
            m.contains("camera.focal_px = 600.0") && m.contains("+7.1 %"),
            "{m}"
        );
        assert!(focal_issue(560.0, 520.0, 0.5).is_some());
    }

    #[test]
    fn backoff_doubles_to_its_cap_and_resets() {
        let mut b = Backoff::new(Duration::from_millis(500), Duration::from_secs(4));
        let delays: Vec<_> = (0..6).map(|_| b.next_delay().as_millis()).collect();
        assert_eq!(delays, vec![500, 1000, 2000, 4000, 4000, 4000]);
        b.reset();
        assert_eq!(b.next_delay(), Duration::from_millis(500));
    }
}
