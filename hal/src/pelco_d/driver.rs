//! The Pelco-D pan driver: the codec over a [`SerialLink`].

use super::codec::{self, Command, DecodeError, Decoder, Message};
use crate::error::{Error, ErrorKind, Result};
use crate::pan::{MoveDone, MoveEvidence, PanAxis};
use crate::ptz::{PtzSettings, check_finite, deadline_after, move_wait, normalize_deg, not_open};
use crate::serial::SerialLink;
use std::time::{Duration, Instant};

/// How close a reported position must be to the target to count as arrived;
/// domes report in hundredths but settle within a few of them.
const ARRIVAL_TOLERANCE_DEG: f64 = 0.2;
/// Two polls this close mean the dome stands still (one reporting step).
const STILL_DEG: f64 = 0.011;
/// Pause between position polls while a move runs.
const POLL_INTERVAL: Duration = Duration::from_millis(20);
/// Distance assumed for the settle time when the start of a move is unknown.
const UNKNOWN_DISTANCE_DEG: f64 = 180.0;

/// A Pelco-D dome's pan axis.
#[derive(Debug)]
pub struct PelcoD {
    /// The open port; `None` after a reopen failed.
    link: Option<SerialLink>,
    path: String,
    settings: PtzSettings,
    decoder: Decoder,
    address: u8,
    sign: f64,
    speed_deg_s: f64,
    position_feedback: bool,
    reply_timeout: Duration,
    settle: Duration,
    /// Last commanded absolute angle (paper convention), where known.
    commanded_deg: Option<f64>,
    last_move: Option<PendingMove>,
}

#[derive(Debug, Clone, Copy)]
struct PendingMove {
    target_deg: f64,
    from_deg: Option<f64>,
    sent_at: Instant,
}

impl PelcoD {
    /// Opens the port; with position feedback, queries the position once so
    /// a silent dome fails here.
    pub fn open(path: &str, settings: &PtzSettings) -> Result<PelcoD> {
        settings
            .validate()
            .map_err(|m| Error::new(ErrorKind::InvalidInput, m))?;
        let link = SerialLink::open(path, settings.baud)?;
        let mut dome = PelcoD {
            link: Some(link),
            path: path.to_string(),
            settings: settings.clone(),
            decoder: Decoder::new(),
            address: settings.address,
            sign: settings.sign(),
            speed_deg_s: settings.speed_deg_s,
            position_feedback: settings.position_feedback,
            reply_timeout: settings.reply_timeout(),
            settle: settings.settle(),
            commanded_deg: None,
            last_move: None,
        };
        if dome.position_feedback {
            let deg = dome.query_position(Instant::now() + dome.reply_timeout)?;
            dome.commanded_deg = Some(deg);
        }
        Ok(dome)
    }

    pub fn has_position_feedback(&self) -> bool {
        self.position_feedback
    }

    /// The last commanded absolute angle (paper convention), where known.
    pub fn commanded_deg(&self) -> Option<f64> {
        self.commanded_deg
    }

    fn link(&mut self) -> Result<&mut SerialLink> {
        match &mut self.link {
            Some(link) => Ok(link),
            None => Err(not_open("Pelco-D dome", &self.path)),
        }
    }

    fn send(&mut self, message: Message) -> Result<()> {
        let timeout = self.reply_timeout;
        self.link()?.write_all(&message.encode(), timeout)
    }

    /// Drops bytes already waiting, so an old answer is not taken for the
    /// reply to a new query.
    fn drain_input(&mut self) -> Result<()> {
        let mut buf = [0u8; 64];
        for _ in 0..64 {
            if self
                .link()?
                .read_until(&mut buf, Instant::now() + Duration::from_millis(1))?
                == 0
            {
                break;
            }
        }
        self.decoder = Decoder::new();
        Ok(())
    }

    /// Asks the dome for its pan angle; paper convention, (-180, 180].
    fn query_position(&mut self, deadline: Instant) -> Result<f64> {
        self.drain_input()?;
        self.send(codec::query_pan_position(self.address))?;
        let started = Instant::now();
        let mut invalid = 0usize;
        let mut last_invalid: Option<DecodeError> = None;
        let mut foreign: Option<u8> = None;
        let mut buf = [0u8; 64];
        loop {
            while let Some(event) = self.decoder.next_event() {
                match event {
                    Ok(m) if m.address != self.address => foreign = Some(m.address),
                    Ok(m) => {
                        if let Command::PanPositionResponse { hundredths } = m.command() {
                            let device_deg = codec::hundredths_to_deg(hundredths).ok_or_else(|| {
                                Error::new(
                                    ErrorKind::Protocol,
                                    format!(
                                        "Pelco-D dome at address {} reported pan {:.2}°, past a full turn",
                                        self.address,
                                        f64::from(hundredths) / 100.0
                                    ),
                                )
                            })?;
                            return Ok(normalize_deg(self.sign * device_deg));
                        }
                    }
                    Err(e) => {
                        invalid += 1;
                        // A bad checksum says more than the stray bytes around it.
                        if !matches!(last_invalid, Some(DecodeError::BadChecksum { .. })) {
                            last_invalid = Some(e);
                        }
                    }
                }
            }
            let n = self.link()?.read_until(&mut buf, deadline)?;
            if n == 0 {
                break;
            }
            self.decoder.push(&buf[..n]);
        }
        let waited = started.elapsed().as_millis();
        let who = format!("Pelco-D dome at address {} on {}", self.address, self.path);
        Err(match (last_invalid, foreign) {
            (Some(e), _) => Error::new(
                ErrorKind::Protocol,
                format!(
                    "{who} sent {invalid} invalid frame(s) (last: {e}) and no position reply in {waited} ms; check the baud rate and cabling"
                ),
            ),
            (None, Some(other)) => Error::new(
                ErrorKind::Timeout,
                format!(
                    "{who}: no position reply in {waited} ms, only replies from address {other}; check the configured address"
                ),
            ),
            (None, None) => Error::new(
                ErrorKind::Timeout,
                format!(
                    "{who} did not answer a position query in {waited} ms; check wiring, baud rate and address, or turn position_feedback off if the dome does not report"
                ),
            ),
        })
    }

    fn not_reached(&self, target_deg: f64, last_deg: Option<f64>, timeout: Duration) -> Error {
        let reports = last_deg.map_or(String::new(), |d| format!(" (it reports {d:.2}°)"));
        Error::new(
            ErrorKind::Timeout,
            format!(
                "Pelco-D dome at address {} did not reach pan {target_deg:.2}° in {} ms{reports}; raise move_timeout_ms or check the dome",
                self.address,
                timeout.as_millis()
            ),
        )
    }

    /// Settle time for a move of `distance` degrees.
    fn settle_time(&self, distance_deg: f64) -> Duration {
        Duration::from_secs_f64(distance_deg.abs() / self.speed_deg_s) + self.settle
    }

    fn sleep_until(deadline: Instant) {
        let left = deadline.saturating_duration_since(Instant::now());
        if !left.is_zero() {
            std::thread::sleep(left);
        }
    }
}

impl PanAxis for PelcoD {
    fn move_to(&mut self, deg: f64) -> Result<()> {
        check_finite("pan target", deg)?;
        let target = normalize_deg(deg);
        let device_deg = self.sign * target;
        self.send(codec::set_pan_position(
            self.address,
            codec::deg_to_hundredths(device_deg),
        ))?;
        self.last_move = Some(PendingMove {
            target_deg: target,
            from_deg: self.commanded_deg,
            sent_at: Instant::now(),
        });
        self.commanded_deg = Some(target);
        Ok(())
    }

    fn move_by(&mut self, delta_deg: f64) -> Result<()> {
        check_finite("pan step", delta_deg)?;
        let base = if self.position_feedback {
            self.query_position(Instant::now() + self.reply_timeout)?
        } else {
            self.commanded_deg.ok_or_else(|| {
                Error::new(
                    ErrorKind::InvalidInput,
                    "Pelco-D dome without position feedback: the start of a relative move is unknown; send goto or home first, or enable position_feedback",
                )
            })?
        };
        self.move_to(base + delta_deg)
    }

    fn stop(&mut self) -> Result<()> {
        self.send(codec::stop(self.address))?;
        if let Some(pending) = self.last_move.take() {
            let distance = pending.from_deg.map_or(UNKNOWN_DISTANCE_DEG, |f| {
                normalize_deg(pending.target_deg - f)
            });
            let finished = pending.sent_at.elapsed() >= self.settle_time(distance);
            if !finished {
                // Stopped part-way: where is unknown until the dome says.
                self.commanded_deg = None;
            }
        }
        if self.position_feedback {
            self.commanded_deg = Some(self.query_position(Instant::now() + self.reply_timeout)?);
        }
        Ok(())
    }

    fn position(&mut self) -> Result<Option<f64>> {
        if self.position_feedback {
            self.query_position(Instant::now() + self.reply_timeout)
                .map(Some)
        } else {
            Ok(None)
        }
    }

    fn move_wait(&self) -> Duration {
        let distance = self.last_move.and_then(|m| {
            m.from_deg
                .map(|from| normalize_deg(m.target_deg - from).abs())
        });
        move_wait(&self.settings, distance)
    }

    fn reopen(&mut self) -> Result<()> {
        // Close first: the port is opened exclusively.
        self.link = None;
        *self = PelcoD::open(&self.path, &self.settings)?;
        Ok(())
    }

    fn wait_done(&mut self, timeout: Duration) -> Result<MoveDone> {
        let deadline = deadline_after(timeout);
        let Some(pending) = self.last_move else {
            let evidence = if self.position_feedback {
                MoveEvidence::PositionFeedback
            } else {
                MoveEvidence::SettleTime
            };
            return Ok(MoveDone {
                evidence,
                position_deg: self.position()?,
            });
        };
        if self.position_feedback {
            let mut previous: Option<f64> = None;
            loop {
                let query_deadline = deadline.min(Instant::now() + self.reply_timeout);
                let deg = match self.query_position(query_deadline) {
                    Ok(deg) => deg,
                    // Out of time mid-query: the move's timeout, not the dome's.
                    Err(e) if e.kind() == ErrorKind::Timeout && Instant::now() >= deadline => {
                        return Err(self.not_reached(pending.target_deg, previous, timeout));
                    }
                    Err(e) => return Err(e),
                };
                let arrived =
                    normalize_deg(deg - pending.target_deg).abs() <= ARRIVAL_TOLERANCE_DEG;
                // Near the target and no longer moving: a dome passing
                // through the tolerance band has not arrived.
                let still = previous.is_some_and(|p| normalize_deg(deg - p).abs() <= STILL_DEG);
                previous = Some(deg);
                if arrived && still {
                    self.last_move = None;
                    Self::sleep_until(deadline.min(Instant::now() + self.settle));
                    return Ok(MoveDone {
                        evidence: MoveEvidence::PositionFeedback,
                        position_deg: Some(deg),
                    });
                }
                if Instant::now() + POLL_INTERVAL >= deadline {
                    return Err(self.not_reached(pending.target_deg, Some(deg), timeout));
                }
                std::thread::sleep(POLL_INTERVAL);
            }
        }
        let distance = pending.from_deg.map_or(UNKNOWN_DISTANCE_DEG, |from| {
            normalize_deg(pending.target_deg - from).abs()
        });
        let done_at = pending.sent_at + self.settle_time(distance);
        if done_at > deadline {
            return Err(Error::new(
                ErrorKind::Timeout,
                format!(
                    "a {distance:.1}° move at {} °/s needs {:.2} s to settle, more than the {} ms allowed; raise move_timeout_ms or speed_deg_s",
                    self.speed_deg_s,
                    self.settle_time(distance).as_secs_f64(),
                    timeout.as_millis()
                ),
            ));
        }
        Self::sleep_until(done_at);
        self.last_move = None;
        Ok(MoveDone {
            evidence: MoveEvidence::SettleTime,
            position_deg: None,
        })
    }
}
