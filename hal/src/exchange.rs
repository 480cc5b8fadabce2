//! Sans-I/O exchanges with a pan unit: the protocol's decisions (what to
//! send, how long to wait, when a move is over, when to give up and send a
//! stop) as state machines fed [`Event`]s that return [`Action`]s.
//!
//! A machine never reads a clock or a port: time is given to it as the time
//! since the exchange began, bytes as they arrived. The drivers carry the
//! actions out over a [`Link`] (the crate's `drive` loop); tests feed them
//! scripted events, split at any point, with no pty and no sleep.

use crate::error::Result;
use crate::transport::Link;
use std::time::{Duration, Instant};

/// What happened since the last action.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Event<'a> {
    /// The exchange begins.
    Start,
    /// The bytes of the last [`Action::Write`] are on the wire.
    Wrote,
    /// Bytes arrived (any split of the device's stream).
    Received(&'a [u8]),
    /// The time of the last [`Action::ReadUntil`] or [`Action::SleepUntil`]
    /// came with nothing (more) received.
    Silence,
}

/// What the driver must do next.
#[derive(Debug)]
pub enum Action<T> {
    /// Write these bytes, then report [`Event::Wrote`].
    Write(Vec<u8>),
    /// Read until this time (since the exchange began); report what arrives
    /// as [`Event::Received`], or [`Event::Silence`] at the time.
    ReadUntil(Duration),
    /// Wait until this time without reading, then report [`Event::Silence`].
    SleepUntil(Duration),
    /// The exchange succeeded.
    Done(T),
    /// The exchange failed; anything it had to send first (a stop) is sent.
    Failed(crate::Error),
}

/// A protocol exchange as a state machine.
pub trait Exchange {
    /// What a successful exchange yields.
    type Output;

    /// Feeds `event`, which happened at `now` (time since the exchange
    /// began), and returns the next action.
    fn step(&mut self, now: Duration, event: Event<'_>) -> Action<Self::Output>;
}

/// What came instead of an awaited reply, to say why it never came.
#[derive(Debug, Clone)]
pub struct Unanswered<E> {
    /// Invalid frames or packets seen.
    pub invalid: usize,
    /// The most telling of them.
    pub last_invalid: Option<E>,
    /// A device at another address that did answer.
    pub foreign: Option<u8>,
}

impl<E> Default for Unanswered<E> {
    fn default() -> Self {
        Unanswered {
            invalid: 0,
            last_invalid: None,
            foreign: None,
        }
    }
}

/// How a protocol words [`Unanswered::error`].
#[derive(Debug, Clone, Copy)]
pub struct Wording<'a> {
    /// The device, "VISCA camera 1 on /dev/ttyUSB0".
    pub who: &'a str,
    /// "frame" or "packet".
    pub unit: &'a str,
    /// What was awaited: "position reply", "reply to IF_Clear".
    pub reply: &'a str,
    /// How other devices are named: "address", "camera".
    pub other: &'a str,
    /// The sentence for plain silence, after `who`.
    pub silent: &'a str,
}

impl<E: std::fmt::Display> Unanswered<E> {
    /// Why no reply came in `waited`: invalid bytes (a protocol error),
    /// another device answering, or silence (timeouts).
    pub fn error(&self, wording: Wording<'_>, waited: Duration) -> crate::Error {
        use crate::error::ErrorKind;
        let Wording {
            who,
            unit,
            reply,
            other,
            silent,
        } = wording;
        let waited = waited.as_millis();
        match (&self.last_invalid, self.foreign) {
            (Some(e), _) => crate::Error::new(
                ErrorKind::Protocol,
                format!(
                    "{who} sent {} invalid {unit}(s) (last: {e}) and no {reply} in {waited} ms; check the baud rate and cabling",
                    self.invalid
                ),
            ),
            (None, Some(from)) => crate::Error::new(
                ErrorKind::Timeout,
                format!(
                    "{who}: no {reply} in {waited} ms, only replies from {other} {from}; check the configured address"
                ),
            ),
            (None, None) => crate::Error::new(
                ErrorKind::Timeout,
                format!("{who} {}", silent.replace("{waited}", &waited.to_string())),
            ),
        }
    }
}

/// Carries out `exchange` over `link`: writes wait at most `write_timeout`.
pub(crate) fn drive<X: Exchange>(
    link: &mut dyn Link,
    write_timeout: Duration,
    exchange: &mut X,
) -> Result<X::Output> {
    let start = Instant::now();
    let mut buf = [0u8; 64];
    let mut action = exchange.step(Duration::ZERO, Event::Start);
    loop {
        action = match action {
            Action::Write(bytes) => {
                link.write_all(&bytes, write_timeout)?;
                exchange.step(start.elapsed(), Event::Wrote)
            }
            Action::ReadUntil(at) => {
                let n = link.read_until(&mut buf, start + at)?;
                let event = if n == 0 {
                    Event::Silence
                } else {
                    Event::Received(&buf[..n])
                };
                exchange.step(start.elapsed(), event)
            }
            Action::SleepUntil(at) => {
                let left = at.saturating_sub(start.elapsed());
                if !left.is_zero() {
                    std::thread::sleep(left);
                }
                exchange.step(start.elapsed(), Event::Silence)
            }
            Action::Done(output) => return Ok(output),
            Action::Failed(e) => return Err(e),
        };
    }
}

/// Runs `exchange` against a device that never answers and returns the
/// error it must end with, and what it wrote; for tests.
#[cfg(test)]
pub(crate) fn fail_in_silence<X: Exchange>(exchange: &mut X) -> (crate::Error, Vec<Vec<u8>>)
where
    X::Output: std::fmt::Debug,
{
    let (result, written) = simulate(exchange, |_: &[u8], _| Vec::new(), 1000);
    (result.expect_err("silence must fail the exchange"), written)
}

/// `stream` cut at `cuts` (clamped, any order), for tests that deliver a
/// reply in pieces.
#[cfg(test)]
pub(crate) fn split_at(stream: &[u8], cuts: &[usize]) -> Vec<Vec<u8>> {
    let mut cuts: Vec<usize> = cuts.iter().map(|&c| c.min(stream.len())).collect();
    cuts.sort_unstable();
    let mut chunks = Vec::new();
    let mut from = 0;
    for c in cuts.into_iter().chain([stream.len()]) {
        if c > from {
            chunks.push(stream[from..c].to_vec());
            from = c;
        }
    }
    chunks
}

/// Runs `exchange` against a scripted device, for tests: `device` answers
/// each write with the bytes it sends back (delivered in the chunks it
/// returns, each as one [`Event::Received`]), and time jumps to every
/// deadline the machine asks for. Gives up after `max_steps`.
#[cfg(test)]
pub(crate) fn simulate<X: Exchange>(
    exchange: &mut X,
    device: impl FnMut(&[u8], Duration) -> Vec<Vec<u8>>,
    max_steps: usize,
) -> (std::result::Result<X::Output, crate::Error>, Vec<Vec<u8>>) {
    simulate_from(exchange, Vec::new(), device, max_steps)
}

/// [`simulate`], with `arriving` chunks on the line from the start.
#[cfg(test)]
pub(crate) fn simulate_from<X: Exchange>(
    exchange: &mut X,
    arriving: Vec<Vec<u8>>,
    mut device: impl FnMut(&[u8], Duration) -> Vec<Vec<u8>>,
    max_steps: usize,
) -> (std::result::Result<X::Output, crate::Error>, Vec<Vec<u8>>) {
    let mut now = Duration::ZERO;
    let mut written = Vec::new();
    let mut inbox: std::collections::VecDeque<Vec<u8>> = arriving.into();
    let mut action = exchange.step(now, Event::Start);
    for _ in 0..max_steps {
        action = match action {
            Action::Write(bytes) => {
                inbox.extend(device(&bytes, now));
                written.push(bytes);
                exchange.step(now, Event::Wrote)
            }
            Action::ReadUntil(at) => match inbox.pop_front() {
                Some(chunk) => exchange.step(now, Event::Received(&chunk)),
                None => {
                    now = now.max(at);
                    exchange.step(now, Event::Silence)
                }
            },
            Action::SleepUntil(at) => {
                now = now.max(at);
                exchange.step(now, Event::Silence)
            }
            Action::Done(output) => return (Ok(output), written),
            Action::Failed(e) => return (Err(e), written),
        };
    }
    panic!("exchange did not finish in {max_steps} steps");
}
