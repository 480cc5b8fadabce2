//! The daemon's check of camera.focal_px against the frames: once per run,
//! after the first few frames at two positions, the lens is estimated from
//! them ([`crate::calibrate`]) on a thread of its own (it takes a second or
//! two of one core), and a configured f a few percent off is reported.

use super::cycle::{CalibrationIssue, focal_issue};
use crate::calibrate::{self, CalibFrame, Estimate};
use std::sync::Arc;
use std::thread::JoinHandle;
use tracing::debug;
use wiperd_hal::Frame;

/// Frames collected for the check (two positions alternate: three each).
const FRAMES: usize = 6;

/// Collects frames, estimates once, judges once.
#[derive(Debug)]
pub struct LensCheck {
    configured_focal_px: f64,
    frames: Vec<(Arc<Frame>, f64)>,
    running: Option<JoinHandle<Result<Estimate, calibrate::CalibError>>>,
    finished: bool,
}

impl LensCheck {
    pub fn new(configured_focal_px: f64) -> LensCheck {
        LensCheck {
            configured_focal_px,
            frames: Vec::with_capacity(FRAMES),
            running: None,
            finished: false,
        }
    }

    /// A captured frame and its commanded position. Returns the issue once
    /// the estimate has finished and disagrees with the configured f.
    pub fn offer(
        &mut self,
        frame: &Arc<Frame>,
        position_deg: Option<f64>,
    ) -> Option<CalibrationIssue> {
        if self.finished {
            return None;
        }
        if let Some(handle) = &self.running {
            if !handle.is_finished() {
                return None;
            }
            self.finished = true;
            let result = self.running.take()?.join().ok()?;
            return match result {
                Ok(e) => focal_issue(
                    self.configured_focal_px,
                    e.lens.focal_px,
                    e.lens.focal_px_sigma,
                ),
                Err(e) => {
                    debug!(error = %e, "lens check: no estimate from the frames");
                    None
                }
            };
        }
        self.frames.push((frame.clone(), position_deg?));
        if self.frames.len() == FRAMES {
            let frames = std::mem::take(&mut self.frames);
            let spawned = std::thread::Builder::new()
                .name("wiperd-lens-check".into())
                .spawn(move || {
                    let calib: Vec<CalibFrame> = frames
                        .iter()
                        .map(|(f, p)| CalibFrame {
                            image: &f.image,
                            position_deg: *p,
                        })
                        .collect();
                    calibrate::estimate(&calib, &mut |_| {})
                });
            match spawned {
                Ok(handle) => self.running = Some(handle),
                Err(_) => self.finished = true,
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, SystemTime};
    use wiperd_hal::Timestamp;
    use wiperd_hal::sim::scene::{Scene, SceneConfig};

    fn frames() -> Vec<(Arc<Frame>, f64)> {
        let scene = Scene::new(SceneConfig::default()).unwrap();
        (0..8)
            .map(|k| {
                let pos = if k % 2 == 0 { 0.0 } else { 5.0 };
                let image = scene.render_image(pos, k as f64 * 0.5, 1.0, k);
                let frame = Frame {
                    image,
                    timestamp: Timestamp(Duration::from_millis(k)),
                    wall_time: SystemTime::UNIX_EPOCH,
                    sequence: k,
                };
                (Arc::new(frame), pos)
            })
            .collect()
    }

    fn run(check: &mut LensCheck, frames: &[(Arc<Frame>, f64)]) -> Vec<CalibrationIssue> {
        let mut issues = Vec::new();
        for (f, p) in frames.iter().take(FRAMES) {
            issues.extend(check.offer(f, Some(*p)));
        }
        // The estimate runs on its own thread: later frames collect it.
        while !check.finished {
            std::thread::sleep(Duration::from_millis(20));
            issues.extend(check.offer(&frames[FRAMES].0, Some(0.0)));
        }
        issues.extend(check.offer(&frames[FRAMES + 1].0, Some(5.0)));
        issues
    }

    #[test]
    fn a_wrong_focal_length_is_reported_once_and_a_right_one_not_at_all() {
        let frames = frames();
        let truth = SceneConfig::default().focal_px;
        let issues = run(&mut LensCheck::new(1.1 * truth), &frames);
        assert_eq!(issues.len(), 1, "{issues:?}");
        match issues[0] {
            CalibrationIssue::Focal { measured, .. } => {
                assert!((measured - truth).abs() < 0.01 * truth, "{measured}")
            }
            other => panic!("{other:?}"),
        }
        assert!(run(&mut LensCheck::new(truth), &frames).is_empty());
    }
}
