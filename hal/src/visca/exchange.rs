//! VISCA exchanges, sans I/O: the wait for a move's Completion, the settle
//! time, and the position read after it; a move that overruns its time is
//! stopped. [`ReplyWatch`] keeps what the driver's other waits report when
//! nothing useful came.

use super::codec::{self, Decoder, ErrorCode, PacketError, Reply};
use crate::error::{Error, ErrorKind};
use crate::exchange::{Action, Event, Exchange, Unanswered, Wording};
use crate::pan::{MoveDone, MoveEvidence};
use crate::ptz::normalize_deg;
use std::time::Duration;

/// A position read after Completion farther than this from the target is
/// worth a warning: VISCA counts are a few hundredths of a degree, so this
/// is a camera that did not go where it said it went.
pub const POSITION_TOLERANCE_DEG: f64 = 1.0;

/// The camera that sent a reply, where the reply names one.
pub fn reply_sender(reply: &Reply) -> Option<u8> {
    match *reply {
        Reply::Ack { from, .. }
        | Reply::Completion { from, .. }
        | Reply::Position { from, .. }
        | Reply::InquiryReply { from, .. }
        | Reply::Error { from, .. } => Some(from),
        Reply::AddressSet { .. } | Reply::IfClear => None,
    }
}

/// Counts what came instead of the awaited reply, to say why it never came.
#[derive(Debug, Default, Clone)]
pub struct ReplyWatch(Unanswered<PacketError>);

impl ReplyWatch {
    /// The next reply from camera `address` in `decoder`; invalid packets
    /// and replies from other cameras are counted and skipped.
    pub fn next(&mut self, decoder: &mut Decoder, address: u8) -> Option<Reply> {
        while let Some(item) = decoder.next_reply() {
            match item {
                Err(e) => {
                    self.0.invalid += 1;
                    self.0.last_invalid = Some(e);
                }
                Ok(reply) => match reply_sender(&reply) {
                    Some(from) if from != address => self.0.foreign = Some(from),
                    _ => return Some(reply),
                },
            }
        }
        None
    }

    /// Why `who` sent no reply to `what` in `waited`.
    pub fn silence_error(&self, who: &str, what: &str, waited: Duration) -> Error {
        let reply = format!("reply to {what}");
        let silent = format!(
            "did not reply to {what} in {{waited}} ms; check wiring, baud rate and address"
        );
        let wording = Wording {
            who,
            unit: "packet",
            reply: &reply,
            other: "camera",
            silent: &silent,
        };
        self.0.error(wording, waited)
    }
}

/// The error of a command the camera refused.
pub fn rejected(who: &str, what: &str, code: ErrorCode) -> Error {
    Error::new(
        ErrorKind::Rejected,
        format!("{who} refused {what}: {}", code.describe()),
    )
}

/// What a [`MoveWait`] needs to know.
#[derive(Debug, Clone)]
pub struct MovePlan {
    /// "VISCA camera N on PATH", for messages.
    pub who: String,
    /// The camera's VISCA address, 1..=7.
    pub address: u8,
    /// The socket the move's ACK named.
    pub socket: u8,
    /// What arrived for the socket before this wait: its Completion
    /// (`Ok`), or its error reply.
    pub early: Option<Result<(), ErrorCode>>,
    /// Where the move should end, paper convention, where known.
    pub target_deg: Option<f64>,
    /// The configured direction sign, as a multiplier.
    pub sign: f64,
    /// Position counts per degree.
    pub units_per_degree: f64,
    /// Give up at this time (since the exchange began).
    pub deadline: Duration,
    /// True when the deadline is the move's own bound: giving up then sends
    /// a stop. False for a caller's shorter wait, after which the move may
    /// still complete.
    pub stop_on_timeout: bool,
    /// The stop command's bytes.
    pub stop: Vec<u8>,
    /// Longest wait for the position reply.
    pub reply_timeout: Duration,
    /// Extra mechanical settle time after Completion.
    pub settle: Duration,
}

#[derive(Debug)]
enum State {
    Start,
    AwaitCompletion,
    Settling,
    Inquiring {
        until: Duration,
        sent: Duration,
    },
    /// The stop is written, then its ACK and Completion awaited (briefly);
    /// then the wait fails with the error.
    Stopping {
        error: Option<Error>,
        until: Option<Duration>,
    },
}

/// What a finished [`MoveWait`] yields: the move's end and the pan tilt
/// counts read after it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Arrived {
    /// The end of the move.
    pub done: MoveDone,
    /// The tilt counts read with the pan position.
    pub tilt: i16,
}

/// The wait for a VISCA move to finish.
#[derive(Debug)]
pub struct MoveWait {
    plan: MovePlan,
    decoder: Decoder,
    watch: ReplyWatch,
    state: State,
    /// What a timeout says: how long the Completion was awaited.
    waited_from: Duration,
    /// Set when the position read after Completion is far from the target.
    off_target_deg: Option<f64>,
    /// A refused move is over; a timed-out one is over only if stopped.
    over: bool,
}

impl MoveWait {
    /// A wait reading from `decoder` (the driver's, with what it already
    /// holds); take it back with [`MoveWait::into_decoder`].
    pub fn new(plan: MovePlan, decoder: Decoder) -> Self {
        MoveWait {
            plan,
            decoder,
            watch: ReplyWatch::default(),
            state: State::Start,
            waited_from: Duration::ZERO,
            off_target_deg: None,
            over: false,
        }
    }

    /// The decoder, with whatever it still holds, for the driver's next wait.
    pub fn into_decoder(self) -> Decoder {
        self.decoder
    }

    /// Whether the move is over (finished, refused or stopped), so nothing
    /// is pending any more.
    pub fn is_over(&self) -> bool {
        self.over
    }

    /// Whether the wait gave up and sent a stop.
    pub fn stopped(&self) -> bool {
        matches!(self.state, State::Stopping { .. })
    }

    /// How far the position read after Completion is from the target, when
    /// more than [`POSITION_TOLERANCE_DEG`].
    pub fn off_target_deg(&self) -> Option<f64> {
        self.off_target_deg
    }

    fn settle(&mut self, now: Duration) -> Action<Arrived> {
        self.state = State::Settling;
        Action::SleepUntil((now + self.plan.settle).min(self.plan.deadline.max(now)))
    }

    fn refused(&mut self, code: ErrorCode) -> Action<Arrived> {
        self.over = true;
        Action::Failed(rejected(&self.plan.who, "the pan move", code))
    }

    fn timed_out(&mut self, now: Duration) -> Action<Arrived> {
        let error = Error::new(
            ErrorKind::Timeout,
            format!(
                "{} acknowledged the pan move but sent no Completion in {} ms; raise move_timeout_ms or check the camera",
                self.plan.who,
                now.saturating_sub(self.waited_from).as_millis()
            ),
        );
        if self.plan.stop_on_timeout {
            self.over = true;
            self.state = State::Stopping {
                error: Some(error),
                until: None,
            };
            Action::Write(self.plan.stop.clone())
        } else {
            Action::Failed(error)
        }
    }

    fn fail_stopping(&mut self) -> Action<Arrived> {
        match &mut self.state {
            State::Stopping { error, .. } => Action::Failed(
                error
                    .take()
                    .unwrap_or_else(|| Error::new(ErrorKind::Other, "stop already reported")),
            ),
            _ => Action::Failed(Error::new(ErrorKind::Other, "not stopping")),
        }
    }

    fn on_replies(&mut self, now: Duration) -> Action<Arrived> {
        let address = self.plan.address;
        while let Some(reply) = self.watch.next(&mut self.decoder, address) {
            match (&self.state, reply) {
                (State::AwaitCompletion, Reply::Completion { socket, .. })
                    if socket == self.plan.socket =>
                {
                    self.over = true;
                    return self.settle(now);
                }
                (State::AwaitCompletion, Reply::Error { socket, code, .. })
                    if socket == self.plan.socket =>
                {
                    return self.refused(code);
                }
                (State::Inquiring { .. }, Reply::Position { pan, tilt, .. }) => {
                    let deg = self.plan.sign * f64::from(pan) / self.plan.units_per_degree;
                    if let Some(target) = self.plan.target_deg {
                        let off = normalize_deg(deg - target);
                        if off.abs() > POSITION_TOLERANCE_DEG {
                            self.off_target_deg = Some(off);
                        }
                    }
                    return Action::Done(Arrived {
                        done: MoveDone {
                            evidence: MoveEvidence::Completion,
                            position_deg: Some(deg),
                        },
                        tilt,
                    });
                }
                (State::Inquiring { .. }, Reply::Error { socket, code, .. })
                    if socket != self.plan.socket =>
                {
                    return Action::Failed(rejected(&self.plan.who, "the position inquiry", code));
                }
                // A Completion after the stop: the camera stands still.
                (State::Stopping { .. }, Reply::Completion { .. }) => {
                    return self.fail_stopping();
                }
                _ => {}
            }
        }
        self.keep_reading(now)
    }

    fn keep_reading(&mut self, now: Duration) -> Action<Arrived> {
        match self.state {
            State::AwaitCompletion => Action::ReadUntil(self.plan.deadline),
            State::Inquiring { until, .. } => Action::ReadUntil(until),
            State::Stopping {
                until: Some(until), ..
            } => Action::ReadUntil(until),
            State::Stopping { until: None, .. } => Action::Write(self.plan.stop.clone()),
            State::Start | State::Settling => Action::SleepUntil(now),
        }
    }
}

impl Exchange for MoveWait {
    type Output = Arrived;

    fn step(&mut self, now: Duration, event: Event<'_>) -> Action<Arrived> {
        if let Event::Received(bytes) = event {
            self.decoder.push(bytes);
        }
        match (&self.state, event) {
            (State::Start, _) => {
                self.waited_from = now;
                match self.plan.early {
                    Some(Ok(())) => {
                        self.over = true;
                        self.settle(now)
                    }
                    Some(Err(code)) => self.refused(code),
                    None => {
                        self.state = State::AwaitCompletion;
                        // Replies may already wait in the decoder.
                        self.on_replies(now)
                    }
                }
            }
            (State::AwaitCompletion, Event::Silence) if now >= self.plan.deadline => {
                self.timed_out(now)
            }
            (State::Settling, Event::Silence) => {
                self.state = State::Inquiring {
                    until: Duration::MAX,
                    sent: now,
                };
                Action::Write(codec::pan_tilt_position_inquiry(self.plan.address).to_vec())
            }
            (State::Inquiring { sent, .. }, Event::Wrote) => {
                let sent = *sent;
                let until = now + self.plan.reply_timeout;
                self.state = State::Inquiring { until, sent };
                Action::ReadUntil(until)
            }
            (State::Inquiring { until, sent }, Event::Silence) if now >= *until => {
                let waited = now.saturating_sub(*sent);
                Action::Failed(self.watch.silence_error(
                    &self.plan.who,
                    "the position inquiry",
                    waited,
                ))
            }
            (State::Stopping { until: None, .. }, Event::Wrote) => {
                let until = now + self.plan.reply_timeout;
                if let State::Stopping { until: u, .. } = &mut self.state {
                    *u = Some(until);
                }
                Action::ReadUntil(until)
            }
            (
                State::Stopping {
                    until: Some(until), ..
                },
                Event::Silence,
            ) if now >= *until => self.fail_stopping(),
            _ => self.on_replies(now),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::exchange::{fail_in_silence, simulate, simulate_from, split_at};
    use proptest::prelude::*;

    const ADDRESS: u8 = 1;
    const SOCKET: u8 = 2;
    const UPD: f64 = 10.0;

    fn plan(deadline_ms: u64, stop_on_timeout: bool) -> MovePlan {
        MovePlan {
            who: "VISCA camera 1 on /dev/test".into(),
            address: ADDRESS,
            socket: SOCKET,
            early: None,
            target_deg: Some(5.0),
            sign: 1.0,
            units_per_degree: UPD,
            deadline: Duration::from_millis(deadline_ms),
            stop_on_timeout,
            stop: codec::pan_tilt_stop(ADDRESS, 8, 8).to_vec(),
            reply_timeout: Duration::from_millis(100),
            settle: Duration::from_millis(50),
        }
    }

    fn is_inquiry(bytes: &[u8]) -> bool {
        bytes == codec::pan_tilt_position_inquiry(ADDRESS)
    }

    fn wait(plan: MovePlan, first: Vec<u8>) -> MoveWait {
        let mut decoder = Decoder::new();
        decoder.push(&first);
        MoveWait::new(plan, decoder)
    }

    /// Answers the inquiry with `pan` counts.
    fn camera_at(pan: i16) -> impl FnMut(&[u8], Duration) -> Vec<Vec<u8>> {
        move |bytes, _| {
            if is_inquiry(bytes) {
                vec![codec::position_reply(ADDRESS, pan, 7).to_vec()]
            } else {
                vec![]
            }
        }
    }

    /// A wait whose Completion is already on the line.
    fn completed() -> MoveWait {
        wait(
            plan(1000, true),
            codec::completion(ADDRESS, SOCKET).to_vec(),
        )
    }

    #[test]
    fn completion_then_position() {
        let mut w = completed();
        let (arrived, written) = simulate(&mut w, camera_at(50), 100);
        let arrived = arrived.unwrap();
        assert_eq!(arrived.done.evidence, MoveEvidence::Completion);
        assert_eq!(arrived.done.position_deg, Some(5.0));
        assert_eq!(arrived.tilt, 7);
        assert_eq!(written.len(), 1);
        assert!(w.is_over() && !w.stopped());
        assert_eq!(w.off_target_deg(), None);
    }

    #[test]
    fn completion_far_from_the_target_is_flagged() {
        // Completion, then 172°: the camera did not go to 5°.
        let mut w = completed();
        let (arrived, _) = simulate(&mut w, camera_at(1720), 100);
        assert_eq!(arrived.unwrap().done.position_deg, Some(172.0));
        assert!((w.off_target_deg().unwrap() - 167.0).abs() < 1e-9);
    }

    #[test]
    fn an_error_reply_ends_the_move_without_a_stop() {
        let mut w = wait(
            plan(1000, true),
            codec::error_reply(ADDRESS, SOCKET, 0x41).to_vec(),
        );
        let (e, written) = simulate(&mut w, camera_at(0), 100);
        let e = e.unwrap_err();
        assert_eq!(e.kind(), ErrorKind::Rejected);
        assert!(e.to_string().contains("refused the pan move"), "{e}");
        assert!(written.is_empty());
        assert!(w.is_over() && !w.stopped());
    }

    #[test]
    fn no_completion_sends_a_stop_when_the_move_overran() {
        let stop = plan(300, true).stop;
        let mut w = wait(plan(300, true), vec![]);
        let (e, written) = simulate(&mut w, |_: &[u8], _| vec![], 100);
        let e = e.unwrap_err();
        assert_eq!(e.kind(), ErrorKind::Timeout);
        assert!(e.to_string().contains("no Completion in 300 ms"), "{e}");
        assert_eq!(written, vec![stop.clone()]);
        assert!(w.stopped() && w.is_over());

        // The stop's ACK and Completion end the wait at once.
        let mut w = wait(plan(300, true), vec![]);
        let device = |bytes: &[u8], _| {
            if bytes == stop.as_slice() {
                vec![
                    codec::ack(ADDRESS, 3).to_vec(),
                    codec::completion(ADDRESS, 3).to_vec(),
                ]
            } else {
                vec![]
            }
        };
        let (e, _) = simulate(&mut w, device, 100);
        assert_eq!(e.unwrap_err().kind(), ErrorKind::Timeout);

        // A caller's shorter wait: no stop, the move is still pending.
        let mut w = wait(plan(300, false), vec![]);
        let (e, written) = simulate(&mut w, |_: &[u8], _| vec![], 100);
        assert_eq!(e.unwrap_err().kind(), ErrorKind::Timeout);
        assert!(written.is_empty());
        assert!(!w.is_over() && !w.stopped());
    }

    #[test]
    fn an_early_completion_goes_straight_to_the_position() {
        let mut p = plan(1000, true);
        p.early = Some(Ok(()));
        let mut w = wait(p, vec![]);
        let (arrived, _) = simulate(&mut w, camera_at(-20), 100);
        assert_eq!(arrived.unwrap().done.position_deg, Some(-2.0));
    }

    #[test]
    fn a_silent_inquiry_says_so() {
        let (e, _) = fail_in_silence(&mut completed());
        assert!(
            e.to_string()
                .contains("did not reply to the position inquiry in 100 ms"),
            "{e}"
        );
    }

    proptest! {
        /// Completion and position split at any points, with other
        /// cameras' replies and noise between, still make the move.
        #[test]
        fn split_replies_with_foreign_and_noise(
            pan in -2000i16..2000,
            noise in proptest::collection::vec(0u8..0x80, 0..10),
            cuts in proptest::collection::vec(0usize..40, 0..6),
        ) {
            let mut stream = noise.clone();
            stream.extend(codec::completion(3, SOCKET));
            stream.extend(codec::ack(ADDRESS, 1));
            stream.extend(codec::completion(ADDRESS, SOCKET));
            let chunks = split_at(&stream, &cuts);
            let mut w = wait(plan(1000, true), vec![]);
            let (arrived, _) = simulate_from(&mut w, chunks, camera_at(pan), 1000);
            prop_assert_eq!(arrived.unwrap().done.position_deg, Some(f64::from(pan) / UPD));
        }

        /// Whatever bytes come, the wait ends in bounded steps with a
        /// move or a clear error.
        #[test]
        fn any_bytes_end_the_wait(
            first in proptest::collection::vec(any::<u8>(), 0..40),
            answer in proptest::collection::vec(any::<u8>(), 0..40),
            stop_on_timeout in any::<bool>(),
        ) {
            let mut w = wait(plan(300, stop_on_timeout), first);
            let device = |_: &[u8], _| vec![answer.clone()];
            let (result, written) = simulate(&mut w, device, 10_000);
            match result {
                Ok(arrived) => prop_assert!(arrived.done.position_deg.is_some()),
                Err(e) => {
                    prop_assert!(!e.to_string().is_empty());
                    if w.stopped() {
                        prop_assert_eq!(written.last().unwrap(), &plan(300, true).stop);
                    }
                }
            }
        }
    }
}
