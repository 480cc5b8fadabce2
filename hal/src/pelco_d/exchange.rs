//! Pelco-D exchanges, sans I/O: a position query, and the wait for a move
//! (position feedback polled until the dome stands at the target, or a
//! settle time from speed and distance), which sends a stop when the move
//! overruns its time.

use super::codec::{self, Command, DecodeError, Decoder};
use crate::error::{Error, ErrorKind};
use crate::exchange::{Action, Event, Exchange, Unanswered, Wording};
use crate::pan::{MoveDone, MoveEvidence};
use crate::ptz::normalize_deg;
use std::time::Duration;

/// How close a reported position must be to the target to count as arrived;
/// domes report in hundredths but settle within a few of them.
pub const ARRIVAL_TOLERANCE_DEG: f64 = 0.2;
/// Two polls this close mean the dome stands still (one reporting step).
const STILL_DEG: f64 = 0.011;
/// Pause between position polls while a move runs.
pub const POLL_INTERVAL: Duration = Duration::from_millis(20);

/// Who the messages are about: "Pelco-D dome at address A on PATH".
#[derive(Debug, Clone)]
pub struct Dome {
    /// The dome's Pelco-D address.
    pub address: u8,
    /// The configured direction sign, as a multiplier.
    pub sign: f64,
    /// The serial port, for messages.
    pub path: String,
}

/// One pan-position query: the query frame, then the dome's answer.
/// Frames from other addresses and invalid bytes are skipped and named in
/// the error if no answer comes.
#[derive(Debug)]
pub struct PositionQuery {
    dome: Dome,
    timeout: Duration,
    /// Also give up at this time, if sooner (a move's deadline).
    cap: Option<Duration>,
    decoder: Decoder,
    sent_at: Option<Duration>,
    until: Duration,
    unanswered: Unanswered<DecodeError>,
}

impl PositionQuery {
    /// A query that waits at most `timeout` for the answer.
    pub fn new(dome: Dome, timeout: Duration) -> Self {
        PositionQuery {
            dome,
            timeout,
            cap: None,
            decoder: Decoder::new(),
            sent_at: None,
            until: Duration::ZERO,
            unanswered: Unanswered::default(),
        }
    }

    /// Ready to ask again, giving up at `cap` at the latest.
    fn restart(&mut self, cap: Option<Duration>) {
        *self = PositionQuery {
            cap,
            ..PositionQuery::new(self.dome.clone(), self.timeout)
        };
    }

    fn who(&self) -> String {
        format!(
            "Pelco-D dome at address {} on {}",
            self.dome.address, self.dome.path
        )
    }

    /// The position in the bytes decoded so far, paper convention.
    fn scan(&mut self) -> Option<Result<f64, Error>> {
        while let Some(event) = self.decoder.next_event() {
            match event {
                Ok(m) if m.address != self.dome.address => {
                    self.unanswered.foreign = Some(m.address)
                }
                Ok(m) => {
                    if let Command::PanPositionResponse { hundredths } = m.command() {
                        return Some(match codec::hundredths_to_deg(hundredths) {
                            Some(device_deg) => Ok(normalize_deg(self.dome.sign * device_deg)),
                            None => Err(Error::new(
                                ErrorKind::Protocol,
                                format!(
                                    "Pelco-D dome at address {} reported pan {:.2}°, past a full turn",
                                    self.dome.address,
                                    f64::from(hundredths) / 100.0
                                ),
                            )),
                        });
                    }
                }
                Err(e) => {
                    let seen = &mut self.unanswered;
                    seen.invalid += 1;
                    // A bad checksum says more than the stray bytes around it.
                    if !matches!(seen.last_invalid, Some(DecodeError::BadChecksum { .. })) {
                        seen.last_invalid = Some(e);
                    }
                }
            }
        }
        None
    }

    /// Why no answer came in `waited`.
    fn silence_error(&self, waited: Duration) -> Error {
        let who = self.who();
        let wording = Wording {
            who: &who,
            unit: "frame",
            reply: "position reply",
            other: "address",
            silent: "did not answer a position query in {waited} ms; check wiring, baud rate and address, or turn position_feedback off if the dome does not report",
        };
        self.unanswered.error(wording, waited)
    }
}

impl Exchange for PositionQuery {
    type Output = f64;

    fn step(&mut self, now: Duration, event: Event<'_>) -> Action<f64> {
        match (self.sent_at, event) {
            (None, Event::Start) => Action::Write(
                codec::query_pan_position(self.dome.address)
                    .encode()
                    .to_vec(),
            ),
            (None, Event::Wrote) => {
                self.sent_at = Some(now);
                self.until = now + self.timeout;
                if let Some(cap) = self.cap {
                    self.until = self.until.min(cap);
                }
                Action::ReadUntil(self.until)
            }
            (Some(_), Event::Received(bytes)) => {
                self.decoder.push(bytes);
                match self.scan() {
                    Some(Ok(deg)) => Action::Done(deg),
                    Some(Err(e)) => Action::Failed(e),
                    None => Action::ReadUntil(self.until),
                }
            }
            (Some(sent), Event::Silence) if now >= self.until => {
                Action::Failed(self.silence_error(now.saturating_sub(sent)))
            }
            (Some(_), Event::Silence) => Action::ReadUntil(self.until),
            // Bytes before the query went out are old answers: drop them.
            (None, Event::Received(_) | Event::Silence) => Action::Write(
                codec::query_pan_position(self.dome.address)
                    .encode()
                    .to_vec(),
            ),
            (Some(_), Event::Start | Event::Wrote) => Action::ReadUntil(self.until),
        }
    }
}

/// How a move's end is known.
#[derive(Debug, Clone, Copy)]
pub enum Evidence {
    /// Poll the position until the dome stands at the target.
    Feedback,
    /// The dome says nothing: the move is over at this time (since the
    /// exchange began), from speed, distance and settle time.
    SettleAt(Duration),
}

/// What a [`MoveWait`] needs to know about the move.
#[derive(Debug, Clone)]
pub struct MovePlan {
    /// The dome moved.
    pub dome: Dome,
    /// Target, paper convention, (-180, 180].
    pub target_deg: f64,
    /// How the end of the move is known.
    pub evidence: Evidence,
    /// Give up at this time (since the exchange began).
    pub deadline: Duration,
    /// True when the deadline is the move's own bound (the longest the move
    /// may take): giving up then sends a stop, so the dome does not keep
    /// turning. False for a caller's shorter wait, after which the move may
    /// still finish.
    pub stop_on_timeout: bool,
    /// Longest wait for one position reply.
    pub reply_timeout: Duration,
    /// Extra mechanical settle time after arrival.
    pub settle: Duration,
    /// For the messages: the wait the caller allowed, and the move's
    /// distance and speed.
    pub allowed: Duration,
    /// Degrees the move covers (a half turn where the start is unknown).
    pub distance_deg: f64,
    /// The configured pan speed, degrees per second.
    pub speed_deg_s: f64,
}

#[derive(Debug)]
enum State {
    Start,
    Querying,
    Pausing,
    Settling(Option<f64>),
    /// A stop is being written; then fail with the error.
    Stopping(Option<Error>),
}

/// The wait for a Pelco-D move to finish.
#[derive(Debug)]
pub struct MoveWait {
    plan: MovePlan,
    query: PositionQuery,
    previous: Option<f64>,
    state: State,
}

impl MoveWait {
    /// A wait for the move in `plan`.
    pub fn new(plan: MovePlan) -> Self {
        let query = PositionQuery::new(plan.dome.clone(), plan.reply_timeout);
        MoveWait {
            plan,
            query,
            previous: None,
            state: State::Start,
        }
    }

    /// Whether the wait gave up and sent a stop.
    pub fn stopped(&self) -> bool {
        matches!(self.state, State::Stopping(_))
    }

    fn not_reached(&self, last_deg: Option<f64>) -> Error {
        let reports = last_deg.map_or(String::new(), |d| format!(" (it reports {d:.2}°)"));
        Error::new(
            ErrorKind::Timeout,
            format!(
                "Pelco-D dome at address {} did not reach pan {:.2}° in {} ms{reports}; raise move_timeout_ms or check the dome",
                self.plan.dome.address,
                self.plan.target_deg,
                self.plan.allowed.as_millis()
            ),
        )
    }

    /// Fails with `e`, stopping the dome first if the move overran.
    fn give_up(&mut self, e: Error) -> Action<MoveDone> {
        if self.plan.stop_on_timeout {
            self.state = State::Stopping(Some(e));
            Action::Write(codec::stop(self.plan.dome.address).encode().to_vec())
        } else {
            Action::Failed(e)
        }
    }

    fn ask(&mut self, now: Duration) -> Action<MoveDone> {
        self.state = State::Querying;
        self.query.restart(Some(self.plan.deadline));
        self.forward(now, Event::Start)
    }

    /// Steps the position query and acts on its outcome.
    fn forward(&mut self, now: Duration, event: Event<'_>) -> Action<MoveDone> {
        match self.query.step(now, event) {
            Action::Write(bytes) => Action::Write(bytes),
            Action::ReadUntil(t) => Action::ReadUntil(t),
            Action::SleepUntil(t) => Action::SleepUntil(t),
            Action::Failed(e) if now >= self.plan.deadline && e.kind() == ErrorKind::Timeout => {
                // Out of time mid-query: the move's timeout, not the dome's.
                let e = self.not_reached(self.previous);
                self.give_up(e)
            }
            Action::Failed(e) => self.give_up(e),
            Action::Done(deg) => {
                let target = self.plan.target_deg;
                let arrived = normalize_deg(deg - target).abs() <= ARRIVAL_TOLERANCE_DEG;
                // Near the target and no longer moving: a dome passing
                // through the tolerance band has not arrived.
                let still = self
                    .previous
                    .is_some_and(|p| normalize_deg(deg - p).abs() <= STILL_DEG);
                self.previous = Some(deg);
                if arrived && still {
                    self.state = State::Settling(Some(deg));
                    return Action::SleepUntil((now + self.plan.settle).min(self.plan.deadline));
                }
                if now + POLL_INTERVAL >= self.plan.deadline {
                    let e = self.not_reached(Some(deg));
                    return self.give_up(e);
                }
                self.state = State::Pausing;
                Action::SleepUntil(now + POLL_INTERVAL)
            }
        }
    }
}

impl Exchange for MoveWait {
    type Output = MoveDone;

    fn step(&mut self, now: Duration, event: Event<'_>) -> Action<MoveDone> {
        match (&mut self.state, event) {
            (State::Start, _) => match self.plan.evidence {
                Evidence::Feedback => self.ask(now),
                Evidence::SettleAt(done_at) if done_at > self.plan.deadline => {
                    let settle = done_at.as_secs_f64();
                    // Not a silent unit: a move that cannot fit the wait
                    // allowed, which no retry will change.
                    let e = Error::new(
                        ErrorKind::InvalidInput,
                        format!(
                            "a {:.1}° move at {} °/s needs {settle:.2} s to settle, more than the {} ms allowed; raise move_timeout_ms or speed_deg_s",
                            self.plan.distance_deg,
                            crate::ptz::show(self.plan.speed_deg_s),
                            self.plan.allowed.as_millis()
                        ),
                    );
                    self.give_up(e)
                }
                Evidence::SettleAt(done_at) => {
                    self.state = State::Settling(None);
                    Action::SleepUntil(done_at)
                }
            },
            (State::Querying, event) => self.forward(now, event),
            (State::Pausing, Event::Silence) => self.ask(now),
            (State::Pausing, _) => Action::SleepUntil(now),
            (State::Settling(deg), Event::Silence) => {
                let position_deg = *deg;
                Action::Done(MoveDone {
                    evidence: match self.plan.evidence {
                        Evidence::Feedback => MoveEvidence::PositionFeedback,
                        Evidence::SettleAt(_) => MoveEvidence::SettleTime,
                    },
                    position_deg,
                })
            }
            (State::Settling(_), _) => Action::SleepUntil(now),
            (State::Stopping(e), Event::Wrote) => match e.take() {
                Some(e) => Action::Failed(e),
                None => Action::Failed(Error::new(ErrorKind::Other, "stop sent twice")),
            },
            (State::Stopping(_), _) => {
                Action::Write(codec::stop(self.plan.dome.address).encode().to_vec())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::exchange::{fail_in_silence, simulate, split_at};
    use proptest::prelude::*;

    const ADDRESS: u8 = 3;
    const REPLY: Duration = Duration::from_millis(100);

    fn dome() -> Dome {
        Dome {
            address: ADDRESS,
            sign: 1.0,
            path: "/dev/test".into(),
        }
    }

    fn plan(evidence: Evidence, deadline_ms: u64, stop_on_timeout: bool) -> MovePlan {
        MovePlan {
            dome: dome(),
            target_deg: 10.0,
            evidence,
            deadline: Duration::from_millis(deadline_ms),
            stop_on_timeout,
            reply_timeout: REPLY,
            settle: Duration::from_millis(50),
            allowed: Duration::from_millis(deadline_ms),
            distance_deg: 10.0,
            speed_deg_s: 20.0,
        }
    }

    fn is_query(bytes: &[u8]) -> bool {
        bytes == codec::query_pan_position(ADDRESS).encode()
    }

    fn is_stop(bytes: &[u8]) -> bool {
        bytes == codec::stop(ADDRESS).encode()
    }

    fn answer(deg: f64) -> Vec<u8> {
        codec::pan_position_response(ADDRESS, codec::deg_to_hundredths(deg))
            .encode()
            .to_vec()
    }

    /// A dome turning from 0 to 10° at 20°/s that answers every query.
    fn turning_dome(bytes: &[u8], now: Duration) -> Vec<Vec<u8>> {
        if is_query(bytes) {
            vec![answer((now.as_secs_f64() * 20.0).min(10.0))]
        } else {
            vec![]
        }
    }

    #[test]
    fn feedback_polls_until_the_dome_stands_at_the_target() {
        let mut wait = MoveWait::new(plan(Evidence::Feedback, 2000, true));
        let (done, written) = simulate(&mut wait, turning_dome, 10_000);
        let done = done.unwrap();
        assert_eq!(done.evidence, MoveEvidence::PositionFeedback);
        assert!((done.position_deg.unwrap() - 10.0).abs() < 0.01, "{done:?}");
        // 0.5 s of travel at one poll per 20 ms, then one still reading.
        assert!(written.len() >= 25, "{}", written.len());
        assert!(written.iter().all(|w| is_query(w)));
        assert!(!wait.stopped());
    }

    #[test]
    fn a_move_that_overruns_is_stopped() {
        // Stuck at 2°: never arrives.
        let stuck = |bytes: &[u8], _now: Duration| {
            if is_query(bytes) {
                vec![answer(2.0)]
            } else {
                vec![]
            }
        };
        let mut wait = MoveWait::new(plan(Evidence::Feedback, 300, true));
        let (e, written) = simulate(&mut wait, stuck, 10_000);
        let e = e.unwrap_err();
        assert_eq!(e.kind(), ErrorKind::Timeout);
        assert!(e.to_string().contains("did not reach pan 10.00°"), "{e}");
        assert!(e.to_string().contains("reports 2.00°"), "{e}");
        assert!(is_stop(written.last().unwrap()));
        assert!(wait.stopped());

        // A caller's shorter wait leaves the move running.
        let mut wait = MoveWait::new(plan(Evidence::Feedback, 300, false));
        let (e, written) = simulate(&mut wait, stuck, 10_000);
        assert_eq!(e.unwrap_err().kind(), ErrorKind::Timeout);
        assert!(!written.iter().any(|w| is_stop(w)));
        assert!(!wait.stopped());
    }

    #[test]
    fn a_silent_dome_fails_within_the_reply_timeout_and_is_stopped() {
        let mut wait = MoveWait::new(plan(Evidence::Feedback, 5000, true));
        let (e, written) = simulate(&mut wait, |_: &[u8], _| vec![], 100);
        let e = e.unwrap_err();
        assert_eq!(e.kind(), ErrorKind::Timeout);
        assert!(
            e.to_string()
                .contains("did not answer a position query in 100 ms"),
            "{e}"
        );
        assert_eq!(written.len(), 2);
        assert!(is_query(&written[0]) && is_stop(&written[1]));
    }

    /// A dome without feedback, settled `at_ms` into a 1 s wait.
    fn settling(at_ms: u64) -> MoveWait {
        MoveWait::new(plan(
            Evidence::SettleAt(Duration::from_millis(at_ms)),
            1000,
            true,
        ))
    }

    #[test]
    fn settle_time_ends_the_move_or_is_refused_up_front() {
        let mut wait = settling(600);
        let (done, written) = simulate(&mut wait, |_: &[u8], _| vec![], 10);
        let done = done.unwrap();
        assert_eq!(done.evidence, MoveEvidence::SettleTime);
        assert_eq!(done.position_deg, None);
        assert!(written.is_empty());

        let (e, written) = fail_in_silence(&mut settling(1500));
        assert!(
            e.to_string()
                .contains("needs 1.50 s to settle, more than the 1000 ms allowed"),
            "{e}"
        );
        assert_eq!(e.kind(), ErrorKind::InvalidInput, "a retry cannot help");
        assert_eq!(written.len(), 1);
        assert!(is_stop(&written[0]));
    }

    #[test]
    fn answers_from_other_addresses_are_named() {
        let other = |bytes: &[u8], _| {
            if is_query(bytes) {
                vec![codec::pan_position_response(9, 500).encode().to_vec()]
            } else {
                vec![]
            }
        };
        let mut query = PositionQuery::new(dome(), REPLY);
        let (e, _) = simulate(&mut query, other, 100);
        let e = e.unwrap_err();
        assert!(e.to_string().contains("only replies from address 9"), "{e}");
    }

    proptest! {
        /// The answer split at any points, behind noise without a sync
        /// byte, still reads as the position.
        #[test]
        fn split_and_noisy_answers_still_read(
            deg in -179.0f64..180.0,
            noise in proptest::collection::vec(0u8..0xFF, 0..20),
            cuts in proptest::collection::vec(0usize..30, 0..6),
        ) {
            let mut stream = noise.clone();
            stream.extend(answer(deg));
            let chunks = split_at(&stream, &cuts);
            let mut query = PositionQuery::new(dome(), REPLY);
            let (got, _) = simulate(&mut query, |_: &[u8], _| chunks.clone(), 1000);
            let got = got.unwrap();
            prop_assert!((normalize_deg(got - deg)).abs() < 0.006, "{got} vs {deg}");
        }

        /// Whatever the dome sends, the wait ends, in bounded steps, with a
        /// position or a clear error, and stops the dome when it gives up.
        #[test]
        fn any_reply_bytes_end_the_wait(
            replies in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..24), 0..8),
        ) {
            let mut n = 0usize;
            let device = |bytes: &[u8], _| {
                if is_query(bytes) {
                    n += 1;
                    replies.get(n % (replies.len().max(1))).cloned().into_iter().collect()
                } else {
                    vec![]
                }
            };
            let mut wait = MoveWait::new(plan(Evidence::Feedback, 400, true));
            let (result, written) = simulate(&mut wait, device, 100_000);
            match result {
                Ok(done) => {
                    let p = done.position_deg.unwrap();
                    prop_assert!((normalize_deg(p - 10.0)).abs() <= ARRIVAL_TOLERANCE_DEG);
                }
                Err(e) => {
                    prop_assert!(matches!(e.kind(), ErrorKind::Timeout | ErrorKind::Protocol), "{e}");
                    prop_assert!(!e.to_string().is_empty());
                    prop_assert!(is_stop(written.last().unwrap()));
                }
            }
        }
    }
}
