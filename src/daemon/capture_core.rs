//! The capture loop's decisions, with no I/O: a state machine fed what
//! happened ([`Event`]) that answers what to do next ([`Action`]).
//!
//! It decides: where to pan (home, then the two positions in turn); that a
//! camera error means the camera is lost, to break the chain, to back off and
//! reopen it, and that it is back only once it delivers a frame again; that
//! a failed move means the pan unit is lost (frames keep coming, with an
//! unknown position, paced by the retry back-off), to reopen its port when it
//! was disconnected, and that it is back once a move succeeds; the pacing of
//! `pan.interval_ms`; which frames go on to restoration and which pairs they
//! form; the cycle limit; and stopping.
//!
//! The async capture stage ([`super::stages::capture`]) carries the actions
//! out and feeds back their results; it holds no decision of its own. Time is
//! given with every event, as a [`Duration`] since an origin the caller
//! picks, so the machine is tested without clocks or sleeps.
//!
//! # Protocol
//! [`CaptureCore::start`] and every [`CaptureCore::handle`] return a list of
//! actions: any number of immediate ones ([`Action::Dispatch`],
//! [`Action::Log`], [`Action::DiscardStale`]), carried out in order, then at
//! most one that waits for a result ([`Action::Capture`], [`Action::PanTo`],
//! [`Action::SleepUntil`], [`Action::ReopenCamera`]), whose result is the next
//! event, or [`Action::Finish`]. [`Event::StopRequested`] may come instead of
//! any result.

use super::cycle::{Alternation, Backoff, Captured, ChainBreak, StreamItem, forms_pair};
use std::time::Duration;

/// What the machine is told when it starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoreSettings {
    pub home_deg: f64,
    pub angle_deg: f64,
    /// Shortest time from one capture to the next.
    pub interval: Duration,
    /// Stop after this many pairs.
    pub cycles: Option<u64>,
    /// First and longest wait between retries (camera reopen, pan move).
    pub backoff: (Duration, Duration),
}

/// What happened: the result of the last waiting action, or a stop.
#[derive(Debug, Clone, PartialEq)]
pub enum Event<F, E> {
    /// [`Action::Capture`] gave a frame.
    FrameCaptured(F),
    /// [`Action::Capture`] failed (the camera is gone or timed out).
    CameraFailed(E),
    /// [`Action::ReopenCamera`] finished.
    CameraReopened(Result<(), E>),
    /// [`Action::PanTo`] finished: the move was confirmed; the position the
    /// device reported, where it has one.
    PanDone { reported_deg: Option<f64> },
    /// [`Action::PanTo`] failed; `disconnected`: the port is gone, so the
    /// next attempt reopens it.
    PanFailed { error: E, disconnected: bool },
    /// [`Action::SleepUntil`] is over.
    TimerFired,
    /// Shutdown (SIGTERM, SIGINT, or the caller's own reason).
    StopRequested,
}

/// What to do.
#[derive(Debug, Clone, PartialEq)]
pub enum Action<F, E> {
    /// Take the next frame; answer with [`Event::FrameCaptured`] or
    /// [`Event::CameraFailed`].
    Capture,
    /// Move to `deg` and wait for the move to finish, reopening the port
    /// first when `reopen`; answer with [`Event::PanDone`] or
    /// [`Event::PanFailed`].
    PanTo { deg: f64, reopen: bool },
    /// Drop the frames the camera exposed before now (taken while moving).
    DiscardStale,
    /// Wait until this time; answer with [`Event::TimerFired`].
    SleepUntil(Duration),
    /// Open the camera again; answer with [`Event::CameraReopened`].
    ReopenCamera,
    /// Hand this on to restoration. `completes_pair`: the frame forms a pair
    /// with the one before it (counted towards the cycle limit).
    Dispatch {
        item: StreamItem<F>,
        completes_pair: bool,
    },
    /// Say this in the log (and count it).
    Log(LogEvent<E>),
    /// The run is over: no more events are expected.
    Finish,
}

/// The log events of the capture stage.
#[derive(Debug, Clone, PartialEq)]
pub enum LogEvent<E> {
    CameraLost(E),
    /// The reopen worked; the camera counts as found at its next frame.
    CameraReopened,
    CameraStillGone(E),
    CameraFound,
    PanLost(E),
    PanStillSilent(E),
    PanFound,
}

/// What the machine waits for.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Waiting {
    /// A move; `home`: the first one, to the home position.
    Pan {
        home: bool,
    },
    Capture,
    /// The pause before the next capture (`pan.interval_ms`).
    Interval,
    /// The pause before the next move of a silent pan unit.
    PanRetry,
    /// The pause before reopening a lost camera.
    CameraBackoff,
    CameraReopen,
    /// Before [`CaptureCore::start`].
    NotStarted,
    Done,
}

/// The pan unit as the machine sees it.
#[derive(Debug, Clone)]
struct PanState {
    /// The last move was confirmed (the position is known).
    ok: bool,
    /// The port is gone: reopen it before the next move.
    gone: bool,
    retry_at: Duration,
    backoff: Backoff,
    /// The position the device reported after the last confirmed move.
    reported_deg: Option<f64>,
}

/// The capture loop's state; see the module docs.
#[derive(Debug, Clone)]
pub struct CaptureCore {
    alternation: Alternation,
    interval: Duration,
    cycles: Option<u64>,
    pan: PanState,
    camera_down: bool,
    camera_backoff: Backoff,
    waiting: Waiting,
    last_capture: Option<Duration>,
    /// The next frame's cycle number.
    cycle: u64,
    pairs: u64,
    /// The commanded position of the last frame of the current chain;
    /// `None`: no frame since the chain began.
    chain_last: Option<Option<f64>>,
}

impl CaptureCore {
    pub fn new(settings: CoreSettings) -> Self {
        let (first, max) = settings.backoff;
        CaptureCore {
            alternation: Alternation::new(settings.home_deg, settings.angle_deg),
            interval: settings.interval,
            cycles: settings.cycles,
            pan: PanState {
                ok: true,
                gone: false,
                retry_at: Duration::ZERO,
                backoff: Backoff::new(first, max),
                reported_deg: None,
            },
            camera_down: false,
            camera_backoff: Backoff::new(first, max),
            waiting: Waiting::NotStarted,
            last_capture: None,
            cycle: 0,
            pairs: 0,
            chain_last: None,
        }
    }

    /// Pairs formed so far.
    pub fn pairs(&self) -> u64 {
        self.pairs
    }

    /// True once [`Action::Finish`] was returned.
    pub fn finished(&self) -> bool {
        self.waiting == Waiting::Done
    }

    /// New pan angle and interval (config reload); the angle applies from
    /// the next move.
    pub fn set_live(&mut self, angle_deg: f64, interval: Duration) {
        self.alternation.set_angle(angle_deg);
        self.interval = interval;
    }

    /// The first actions: go home, so that the first frame's position is
    /// known.
    pub fn start<F, E>(&mut self) -> Vec<Action<F, E>> {
        self.waiting = Waiting::Pan { home: true };
        vec![Action::PanTo {
            deg: self.alternation.current(),
            reopen: false,
        }]
    }

    /// One event at time `now`; returns what to do next. An event that does
    /// not answer the pending action is ignored (returns nothing), except
    /// [`Event::StopRequested`].
    pub fn handle<F, E>(&mut self, event: Event<F, E>, now: Duration) -> Vec<Action<F, E>> {
        let mut actions = Vec::new();
        match (self.waiting, event) {
            (Waiting::Done, _) => {}
            (_, Event::StopRequested) => self.finish(&mut actions),
            (Waiting::Pan { home }, Event::PanDone { reported_deg }) => {
                if !self.pan.ok {
                    actions.push(Action::Log(LogEvent::PanFound));
                    self.pan.backoff.reset();
                }
                self.pan.ok = true;
                self.pan.gone = false;
                if !home {
                    self.alternation.advance();
                }
                self.pan.reported_deg = reported_deg;
                // Frames exposed while the camera turned are useless.
                actions.push(Action::DiscardStale);
                self.next_capture(now, &mut actions);
            }
            (
                Waiting::Pan { home },
                Event::PanFailed {
                    error,
                    disconnected,
                },
            ) => {
                actions.push(Action::Log(if self.pan.ok {
                    LogEvent::PanLost(error)
                } else {
                    LogEvent::PanStillSilent(error)
                }));
                self.pan.ok = false;
                self.pan.gone = disconnected;
                self.pan.retry_at = now + self.pan.backoff.next_delay();
                if home {
                    actions.push(Action::DiscardStale);
                }
                self.next_capture(now, &mut actions);
            }
            (Waiting::Interval, Event::TimerFired) => self.capture(now, &mut actions),
            (Waiting::Capture, Event::FrameCaptured(frame)) => {
                self.captured(frame, now, &mut actions)
            }
            (Waiting::Capture, Event::CameraFailed(error)) => {
                if !self.camera_down {
                    self.camera_down = true;
                    actions.push(Action::Log(LogEvent::CameraLost(error)));
                    self.break_chain(ChainBreak::CameraLost, &mut actions);
                }
                self.waiting = Waiting::CameraBackoff;
                actions.push(Action::SleepUntil(now + self.camera_backoff.next_delay()));
            }
            (Waiting::CameraBackoff, Event::TimerFired) => {
                self.waiting = Waiting::CameraReopen;
                actions.push(Action::ReopenCamera);
            }
            (Waiting::CameraReopen, Event::CameraReopened(result)) => {
                actions.push(Action::Log(match result {
                    Ok(()) => LogEvent::CameraReopened,
                    Err(e) => LogEvent::CameraStillGone(e),
                }));
                self.next_capture(now, &mut actions);
            }
            (Waiting::PanRetry, Event::TimerFired) => self.pan_to_other(&mut actions),
            _ => {}
        }
        actions
    }

    fn finish<F, E>(&mut self, actions: &mut Vec<Action<F, E>>) {
        self.break_chain(ChainBreak::Shutdown, actions);
        self.waiting = Waiting::Done;
        actions.push(Action::Finish);
    }

    fn break_chain<F, E>(&mut self, why: ChainBreak, actions: &mut Vec<Action<F, E>>) {
        self.chain_last = None;
        actions.push(Action::Dispatch {
            item: StreamItem::Break(why),
            completes_pair: false,
        });
    }

    /// Captures now, or once the interval since the last capture is over.
    fn next_capture<F, E>(&mut self, now: Duration, actions: &mut Vec<Action<F, E>>) {
        match self.last_capture.map(|last| last + self.interval) {
            Some(due) if due > now => {
                self.waiting = Waiting::Interval;
                actions.push(Action::SleepUntil(due));
            }
            _ => self.capture(now, actions),
        }
    }

    fn capture<F, E>(&mut self, now: Duration, actions: &mut Vec<Action<F, E>>) {
        self.last_capture = Some(now);
        self.waiting = Waiting::Capture;
        actions.push(Action::Capture);
    }

    fn captured<F, E>(&mut self, frame: F, now: Duration, actions: &mut Vec<Action<F, E>>) {
        if self.camera_down {
            // Back only once it delivers a frame again: a camera that
            // reopens but still times out stays lost, without a log flood.
            self.camera_down = false;
            self.camera_backoff.reset();
            actions.push(Action::Log(LogEvent::CameraFound));
        }
        let position_deg = self.pan.ok.then(|| self.alternation.current());
        let completes_pair = self
            .chain_last
            .is_some_and(|previous| forms_pair(previous, position_deg));
        self.chain_last = Some(position_deg);
        let captured = Captured {
            frame,
            position_deg,
            reported_deg: self.pan.reported_deg.filter(|_| self.pan.ok),
            cycle: self.cycle,
        };
        self.cycle += 1;
        if completes_pair {
            self.pairs += 1;
        }
        actions.push(Action::Dispatch {
            item: StreamItem::Frame(captured),
            completes_pair,
        });
        if self.cycles.is_some_and(|n| self.pairs >= n) {
            self.finish(actions);
            return;
        }
        // Pan to the other position, or, with the pan unit silent, wait for
        // the next retry (which also paces the unrestored frames).
        if !self.pan.ok && self.pan.retry_at > now {
            self.waiting = Waiting::PanRetry;
            actions.push(Action::SleepUntil(self.pan.retry_at));
        } else {
            self.pan_to_other(actions);
        }
    }

    fn pan_to_other<F, E>(&mut self, actions: &mut Vec<Action<F, E>>) {
        self.waiting = Waiting::Pan { home: false };
        actions.push(Action::PanTo {
            deg: self.alternation.other(),
            reopen: self.pan.gone,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::daemon::cycle::{Job, Pairing};
    use proptest::prelude::*;

    const MS: Duration = Duration::from_millis(1);
    const BACKOFF: (Duration, Duration) = (Duration::from_millis(500), Duration::from_secs(4));

    fn settings(cycles: Option<u64>, interval_ms: u64) -> CoreSettings {
        CoreSettings {
            home_deg: 0.0,
            angle_deg: 5.0,
            interval: MS * interval_ms as u32,
            cycles,
            backoff: BACKOFF,
        }
    }

    /// One outcome of a hardware call, drawn by the property tests.
    #[derive(Debug, Clone, Copy)]
    enum Fault {
        /// The camera call fails.
        Camera,
        /// The pan move times out.
        PanTimeout,
        /// The pan port disappears.
        PanUnplugged,
        /// The camera reopen fails.
        Reopen,
        /// No fault.
        None,
    }

    fn fault() -> impl Strategy<Value = Fault> {
        prop_oneof![
            3 => Just(Fault::None),
            1 => Just(Fault::Camera),
            1 => Just(Fault::PanTimeout),
            1 => Just(Fault::PanUnplugged),
            1 => Just(Fault::Reopen),
        ]
    }

    /// What a run did, as the world saw it.
    #[derive(Debug, Default)]
    struct Trace {
        captured: Vec<u32>,
        dispatched: Vec<StreamItem<u32>>,
        pairs_flagged: u64,
        logs: Vec<LogEvent<&'static str>>,
        /// (asked at, until) of every sleep.
        sleeps: Vec<(Duration, Duration)>,
        /// Times of Capture actions.
        capture_times: Vec<Duration>,
        /// (time, deg, reopen) of every move.
        moves: Vec<(Duration, f64, bool)>,
        /// Steps at which a pair completed.
        pair_steps: Vec<usize>,
        finished: bool,
        steps: usize,
        end: Duration,
    }

    /// Runs the machine against a world whose calls fail as `faults` say
    /// (one entry per call, then everything works), for at most `max_steps`
    /// waiting actions; `stop_at`: the step at which a stop is requested.
    fn simulate(
        settings: CoreSettings,
        faults: &[Fault],
        stop_at: Option<usize>,
        max_steps: usize,
    ) -> Trace {
        let mut core = CaptureCore::new(settings);
        let mut trace = Trace::default();
        let mut now = Duration::ZERO;
        let mut faults = faults.iter().copied();
        let mut next_frame = 0u32;
        let mut actions = core.start::<u32, &'static str>();
        loop {
            let mut event = None;
            for action in actions.drain(..) {
                assert!(event.is_none(), "an action after the waiting one");
                match action {
                    Action::Dispatch {
                        item,
                        completes_pair,
                    } => {
                        if completes_pair {
                            trace.pairs_flagged += 1;
                            trace.pair_steps.push(trace.steps);
                        }
                        trace.dispatched.push(item);
                    }
                    Action::Log(e) => trace.logs.push(e),
                    Action::DiscardStale => {}
                    Action::Finish => trace.finished = true,
                    Action::Capture => {
                        trace.capture_times.push(now);
                        now += MS * 33;
                        event = Some(match faults.next().unwrap_or(Fault::None) {
                            Fault::Camera => Event::CameraFailed("camera gone"),
                            _ => {
                                next_frame += 1;
                                trace.captured.push(next_frame);
                                Event::FrameCaptured(next_frame)
                            }
                        });
                    }
                    Action::PanTo { deg, reopen } => {
                        trace.moves.push((now, deg, reopen));
                        now += MS * 100;
                        event = Some(match faults.next().unwrap_or(Fault::None) {
                            Fault::PanTimeout => Event::PanFailed {
                                error: "no reply",
                                disconnected: false,
                            },
                            Fault::PanUnplugged => Event::PanFailed {
                                error: "unplugged",
                                disconnected: true,
                            },
                            _ => Event::PanDone {
                                reported_deg: Some(deg),
                            },
                        });
                    }
                    Action::SleepUntil(until) => {
                        trace.sleeps.push((now, until));
                        now = now.max(until);
                        event = Some(Event::TimerFired);
                    }
                    Action::ReopenCamera => {
                        now += MS * 10;
                        event = Some(Event::CameraReopened(
                            match faults.next().unwrap_or(Fault::None) {
                                Fault::Reopen => Err("still gone"),
                                _ => Ok(()),
                            },
                        ));
                    }
                }
            }
            if trace.finished {
                assert!(event.is_none());
                assert!(core.finished());
                break;
            }
            let event = event.expect("a waiting action or Finish");
            trace.steps += 1;
            let event = if stop_at == Some(trace.steps) || trace.steps >= max_steps {
                // The stop wins the race: a frame in flight is never seen.
                if matches!(event, Event::FrameCaptured(_)) {
                    trace.captured.pop();
                }
                Event::StopRequested
            } else {
                event
            };
            actions = core.handle(event, now);
        }
        assert_eq!(core.pairs(), trace.pairs_flagged);
        trace.end = now;
        trace
    }

    fn frames_of(items: &[StreamItem<u32>]) -> Vec<u32> {
        items
            .iter()
            .filter_map(|i| match i {
                StreamItem::Frame(c) => Some(c.frame),
                StreamItem::Break(_) => None,
            })
            .collect()
    }

    /// The frames the pairing writes, restored or not, from the stream,
    /// and the pairs it formed.
    fn written_by_pairing(items: &[StreamItem<u32>]) -> (Vec<(u32, bool)>, u64) {
        let mut pairing = Pairing::new();
        let mut jobs = Vec::new();
        for item in items {
            match item {
                StreamItem::Frame(c) => jobs.extend(pairing.push(c.clone())),
                StreamItem::Break(why) => jobs.extend(pairing.break_chain(why.unpaired())),
            }
        }
        let pairs = jobs.iter().filter(|j| matches!(j, Job::Pair(_))).count() as u64;
        for job in &jobs {
            if let Job::Unrestored { why, .. } = job {
                assert!(!why.reason().is_empty());
            }
        }
        let written = jobs
            .iter()
            .flat_map(Job::written)
            .map(|(c, restored)| (c.frame, restored))
            .collect();
        (written, pairs)
    }

    /// The commanded positions of the frames in the stream.
    fn positions_of(items: &[StreamItem<u32>]) -> Vec<Option<f64>> {
        items
            .iter()
            .filter_map(|i| match i {
                StreamItem::Frame(c) => Some(c.position_deg),
                StreamItem::Break(_) => None,
            })
            .collect()
    }

    fn count(logs: &[LogEvent<&str>], f: impl Fn(&LogEvent<&str>) -> bool) -> usize {
        logs.iter().filter(|e| f(e)).count()
    }

    #[test]
    fn fault_free_run_alternates_and_honours_the_cycle_limit() {
        let t = simulate(settings(Some(4), 0), &[], None, 1000);
        assert!(t.finished);
        assert_eq!(t.captured, vec![1, 2, 3, 4, 5]);
        let moves: Vec<f64> = t.moves.iter().map(|m| m.1).collect();
        // Home first, then the two positions in turn; no move after the last pair.
        assert_eq!(moves, vec![0.0, 5.0, 0.0, 5.0, 0.0]);
        let positions = positions_of(&t.dispatched);
        assert_eq!(
            positions,
            vec![Some(0.0), Some(5.0), Some(0.0), Some(5.0), Some(0.0)]
        );
        assert_eq!(t.pairs_flagged, 4);
        assert_eq!(
            t.dispatched.last(),
            Some(&StreamItem::Break(ChainBreak::Shutdown))
        );
        assert!(t.logs.is_empty());
    }

    #[test]
    fn lost_camera_is_reopened_with_doubling_backoff_and_found_at_its_next_frame() {
        // Capture fails, two reopens fail, the third works.
        let faults = [
            Fault::None, // home move
            Fault::Camera,
            Fault::Reopen,
            Fault::Camera,
            Fault::Reopen,
            Fault::Camera,
        ];
        let t = simulate(settings(Some(2), 0), &faults, None, 1000);
        let waits: Vec<u128> = t
            .sleeps
            .iter()
            .map(|(a, b)| (*b - *a).as_millis())
            .collect();
        assert_eq!(waits, vec![500, 1000, 2000]);
        assert_eq!(
            count(&t.logs, |e| matches!(e, LogEvent::CameraLost(_))),
            1,
            "{:?}",
            t.logs
        );
        assert_eq!(count(&t.logs, |e| *e == LogEvent::CameraFound), 1);
        assert_eq!(
            t.dispatched.first(),
            Some(&StreamItem::Break(ChainBreak::CameraLost))
        );
        assert_eq!(t.pairs_flagged, 2);
    }

    #[test]
    fn silent_pan_unit_paces_unknown_position_frames_by_the_retry_backoff() {
        // The home move and three more time out; then the unit answers.
        let faults = [
            Fault::PanTimeout,
            Fault::None,
            Fault::PanTimeout,
            Fault::None,
            Fault::PanUnplugged,
            Fault::None,
            Fault::PanTimeout,
        ];
        let t = simulate(settings(Some(1), 0), &faults, None, 1000);
        assert_eq!(count(&t.logs, |e| matches!(e, LogEvent::PanLost(_))), 1);
        assert_eq!(
            count(&t.logs, |e| matches!(e, LogEvent::PanStillSilent(_))),
            3
        );
        assert_eq!(count(&t.logs, |e| *e == LogEvent::PanFound), 1);
        // The move after the unplugged one reopens the port; no other does.
        let reopens: Vec<bool> = t.moves.iter().map(|m| m.2).collect();
        assert_eq!(reopens, vec![false, false, false, true, false, false]);
        // From each failed move's end (a move takes 100 ms) to the next
        // attempt: the back-off, 0.5, 1, 2, 4 s.
        let gaps: Vec<u128> = t
            .moves
            .windows(2)
            .map(|w| (w[1].0 - w[0].0 - MS * 100).as_millis())
            .collect();
        assert_eq!(gaps[..4], [500, 1000, 2000, 4000]);
        let positions = positions_of(&t.dispatched);
        assert_eq!(
            positions,
            vec![None, None, None, None, Some(5.0), Some(0.0)]
        );
        // The first frame at a known position pairs with nothing before it.
        assert_eq!(t.pairs_flagged, 1);
    }

    #[test]
    fn interval_spaces_captures() {
        let t = simulate(settings(Some(5), 400), &[], None, 1000);
        let times: Vec<u128> = t.capture_times.iter().map(|d| d.as_millis()).collect();
        assert!(times.windows(2).all(|w| w[1] - w[0] == 400), "{times:?}");
    }

    #[test]
    fn stop_while_waiting_breaks_the_chain_and_finishes() {
        let t = simulate(settings(None, 0), &[], Some(4), 1000);
        assert!(t.finished);
        assert_eq!(
            t.dispatched.last(),
            Some(&StreamItem::Break(ChainBreak::Shutdown))
        );
        let mut core = CaptureCore::new(settings(None, 0));
        let _ = core.start::<u32, ()>();
        let after = core.handle::<u32, ()>(Event::StopRequested, Duration::ZERO);
        assert_eq!(after.last(), Some(&Action::Finish));
        assert!(core.handle::<u32, ()>(Event::TimerFired, MS).is_empty());
    }

    #[test]
    fn reload_changes_the_angle_from_the_next_move() {
        let mut core = CaptureCore::new(settings(None, 0));
        let _ = core.start::<u32, ()>();
        let a = core.handle::<u32, ()>(Event::PanDone { reported_deg: None }, MS);
        assert_eq!(a.last(), Some(&Action::Capture));
        core.set_live(3.0, Duration::ZERO);
        let a = core.handle::<u32, ()>(Event::FrameCaptured(1), MS * 2);
        assert_eq!(
            a.last(),
            Some(&Action::PanTo {
                deg: 3.0,
                reopen: false
            })
        );
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(512))]

        /// Whatever the faults: every captured frame is dispatched exactly
        /// once, in order; fed through the pairing, every one is written
        /// exactly once (restored, or unrestored with a reason); the pairs
        /// the machine counts are the pairs the pairing forms; back-off
        /// waits stay within the maximum; lost and found alternate.
        #[test]
        fn every_frame_dispatched_and_written_once(
            faults in proptest::collection::vec(fault(), 0..80),
            stop_at in proptest::option::of(1usize..200),
            cycles in proptest::option::of(1u64..12),
            interval_ms in prop_oneof![Just(0u64), 1u64..700],
        ) {
            let t = simulate(settings(cycles, interval_ms), &faults, stop_at, 400);
            prop_assert!(t.finished);
            prop_assert_eq!(frames_of(&t.dispatched), t.captured.clone());
            let cycles_seen: Vec<u64> = t.dispatched.iter().filter_map(|i| match i {
                StreamItem::Frame(c) => Some(c.cycle),
                _ => None,
            }).collect();
            prop_assert_eq!(cycles_seen, (0..t.captured.len() as u64).collect::<Vec<_>>());
            let (written, pairs) = written_by_pairing(&t.dispatched);
            let ids: Vec<u32> = written.iter().map(|w| w.0).collect();
            prop_assert_eq!(ids, t.captured.clone());
            prop_assert_eq!(pairs, t.pairs_flagged);
            if let Some(n) = cycles {
                prop_assert!(t.pairs_flagged <= n);
            }
            // Back-off (and interval) waits never exceed the maximum.
            let longest = BACKOFF.1.max(MS * interval_ms as u32);
            for (asked, until) in &t.sleeps {
                prop_assert!(until.saturating_sub(*asked) <= longest, "{:?}", t.sleeps);
            }
            let lost = count(&t.logs, |e| matches!(e, LogEvent::CameraLost(_)));
            let found = count(&t.logs, |e| *e == LogEvent::CameraFound);
            prop_assert!(lost == found || lost == found + 1);
            let lost = count(&t.logs, |e| matches!(e, LogEvent::PanLost(_)));
            let found = count(&t.logs, |e| *e == LogEvent::PanFound);
            prop_assert!(lost == found || lost == found + 1);
            prop_assert_eq!(
                t.dispatched.last(),
                Some(&StreamItem::Break(ChainBreak::Shutdown))
            );
        }

        /// After any fault sequence the machine recovers: once the faults
        /// end it reaches its cycle limit within a bounded time (back-off
        /// maximum plus the cycles' own time), with the camera and the pan
        /// unit found again.
        #[test]
        fn recovers_after_any_fault_sequence_and_reaches_the_cycle_limit(
            faults in proptest::collection::vec(fault(), 0..60),
            cycles in 1u64..8,
        ) {
            let t = simulate(settings(Some(cycles), 0), &faults, None, 10_000);
            prop_assert!(t.finished);
            prop_assert_eq!(t.pairs_flagged, cycles);
            // Not one move or capture more than the limit needs.
            let after_last_pair = t.dispatched.iter().rev().take_while(|i| matches!(i, StreamItem::Break(_))).count();
            prop_assert_eq!(after_last_pair, 1);
            let lost = count(&t.logs, |e| matches!(e, LogEvent::CameraLost(_)));
            prop_assert_eq!(lost, count(&t.logs, |e| *e == LogEvent::CameraFound));
            let lost = count(&t.logs, |e| matches!(e, LogEvent::PanLost(_)));
            prop_assert_eq!(lost, count(&t.logs, |e| *e == LogEvent::PanFound));
            // Each faulty call costs at most the longest back-off and a call;
            // each cycle a capture and a move.
            let bound = (BACKOFF.1 + MS * 133) * faults.len() as u32 + MS * 133 * (2 * cycles as u32 + 2);
            prop_assert!(t.end <= bound, "{:?} > {:?}", t.end, bound);
        }
    }
}
