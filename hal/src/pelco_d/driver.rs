//! The Pelco-D pan driver: the codec over a [`Link`] (serial or network).

use super::codec::{self, Decoder, Message};
use super::exchange::{Dome, Evidence, MovePlan, MoveWait, PositionQuery};
use crate::error::{Error, ErrorKind, Result};
use crate::exchange::drive;
use crate::pan::{MoveDone, MoveEvidence, PanAxis};
use crate::ptz::{MAX_WAIT, PtzSettings, check_angle, move_wait, normalize_deg, not_open};
use crate::transport::{self, Link};
use std::time::{Duration, Instant};

/// Distance assumed for the settle time when the start of a move is unknown.
const UNKNOWN_DISTANCE_DEG: f64 = 180.0;

/// A Pelco-D dome's pan axis.
#[derive(Debug)]
pub struct PelcoD {
    /// The open port; `None` after a reopen failed.
    link: Option<Box<dyn Link>>,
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
        settings.check()?;
        PelcoD::open_checked(path, settings)
    }

    /// [`PelcoD::open`] with settings already validated.
    pub(crate) fn open_checked(path: &str, settings: &PtzSettings) -> Result<PelcoD> {
        let link = transport::open(path, settings.baud, settings.reply_timeout())?;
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
            let deg = dome.query_position(dome.reply_timeout)?;
            dome.commanded_deg = Some(deg);
        }
        Ok(dome)
    }

    /// Whether the dome was configured to answer position queries.
    pub fn has_position_feedback(&self) -> bool {
        self.position_feedback
    }

    /// The last commanded absolute angle (paper convention), where known.
    pub fn commanded_deg(&self) -> Option<f64> {
        self.commanded_deg
    }

    fn link(&mut self) -> Result<&mut dyn Link> {
        match &mut self.link {
            Some(link) => Ok(link.as_mut()),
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
    fn query_position(&mut self, timeout: Duration) -> Result<f64> {
        self.drain_input()?;
        let mut query = PositionQuery::new(self.dome(), timeout);
        let write_timeout = self.reply_timeout;
        drive(self.link()?, write_timeout, &mut query)
    }

    fn dome(&self) -> Dome {
        Dome {
            address: self.address,
            sign: self.sign,
            path: self.path.clone(),
        }
    }

    /// Settle time for a move of `distance` degrees.
    fn settle_time(&self, distance_deg: f64) -> Duration {
        Duration::from_secs_f64(distance_deg.abs() / self.speed_deg_s) + self.settle
    }
}

impl PanAxis for PelcoD {
    fn move_to(&mut self, deg: f64) -> Result<()> {
        check_angle("pan target", deg)?;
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
        check_angle("pan step", delta_deg)?;
        let base = if self.position_feedback {
            self.query_position(self.reply_timeout)?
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
            self.commanded_deg = Some(self.query_position(self.reply_timeout)?);
        }
        Ok(())
    }

    fn position(&mut self) -> Result<Option<f64>> {
        if self.position_feedback {
            self.query_position(self.reply_timeout).map(Some)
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
        *self = PelcoD::open_checked(&self.path, &self.settings)?;
        Ok(())
    }

    fn wait_done(&mut self, timeout: Duration) -> Result<MoveDone> {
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
        let elapsed = pending.sent_at.elapsed();
        let distance = pending.from_deg.map_or(UNKNOWN_DISTANCE_DEG, |from| {
            normalize_deg(pending.target_deg - from).abs()
        });
        let evidence = if self.position_feedback {
            Evidence::Feedback
        } else {
            Evidence::SettleAt(self.settle_time(distance).saturating_sub(elapsed))
        };
        let plan = MovePlan {
            dome: self.dome(),
            target_deg: pending.target_deg,
            evidence,
            deadline: timeout.min(MAX_WAIT),
            // A caller waiting as long as the move may take gives up for
            // good: stop the dome rather than leave it turning.
            stop_on_timeout: elapsed + timeout >= self.move_wait(),
            reply_timeout: self.reply_timeout,
            settle: self.settle,
            allowed: timeout,
            distance_deg: distance,
            speed_deg_s: self.speed_deg_s,
        };
        let mut wait = MoveWait::new(plan);
        let write_timeout = self.reply_timeout;
        let result = drive(self.link()?, write_timeout, &mut wait);
        if result.is_ok() || wait.stopped() {
            self.last_move = None;
        }
        if wait.stopped() {
            // Stopped part-way: where is unknown until the dome says.
            self.commanded_deg = None;
        }
        result
    }
}
