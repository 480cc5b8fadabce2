//! The VISCA pan driver: the codec over a [`Link`] (serial or network).

use super::codec::{self, Decoder, ErrorCode, Reply};
use super::exchange::{self, MovePlan, MoveWait, ReplyWatch};
use crate::error::{Error, ErrorKind, Result};
use crate::exchange::drive;
use crate::pan::{MoveDone, MoveEvidence, PanAxis};
use crate::ptz::{MAX_WAIT, PtzSettings, check_angle, move_wait, normalize_deg, not_open};
use crate::transport::{self, Link};
use std::time::{Duration, Instant};

/// Fastest pan of the EVI-D70 at speed code 0x18, degrees per second (its
/// manual); speed codes are mapped linearly against it. The speed only
/// shapes the move: Completion says when it is over.
const FASTEST_PAN_DEG_S: f64 = 100.0;
/// Tilt speed code for absolute moves; tilt is held where it is.
const TILT_SPEED: u8 = 0x10;
const SOCKETS: usize = 16;

/// A VISCA camera's pan axis.
#[derive(Debug)]
pub struct Visca {
    /// The open port; `None` after a reopen failed.
    link: Option<Box<dyn Link>>,
    path: String,
    settings: PtzSettings,
    decoder: Decoder,
    address: u8,
    sign: f64,
    units_per_degree: f64,
    pan_speed: u8,
    reply_timeout: Duration,
    settle: Duration,
    /// Tilt counts to hold during absolute pan moves.
    tilt: i16,
    commanded_deg: Option<f64>,
    /// How far the move last started goes, where known.
    move_distance_deg: Option<f64>,
    /// When the pending move was accepted.
    move_sent_at: Option<Instant>,
    /// The socket of the move `wait_done` waits for.
    pending: Option<u8>,
    /// Completions and errors that arrived while waiting for something else.
    completed: [bool; SOCKETS],
    failed: [Option<ErrorCode>; SOCKETS],
}

impl Visca {
    /// Opens the port, assigns addresses (Address Set), clears the
    /// interface (IF_Clear) and reads the position, so a silent or miswired
    /// camera fails here. Over VISCA over IP, which has no daisy chain, it
    /// clears the camera's interface and reads the position.
    pub fn open(path: &str, settings: &PtzSettings) -> Result<Visca> {
        settings.check()?;
        Visca::open_checked(path, settings)
    }

    /// [`Visca::open`] with settings already validated.
    pub(crate) fn open_checked(path: &str, settings: &PtzSettings) -> Result<Visca> {
        let link = transport::open(path, settings.baud, settings.reply_timeout())?;
        let over_network = transport::Endpoint::parse(path).is_ok_and(|e| e.is_network());
        let speed_code =
            (settings.speed_deg_s / FASTEST_PAN_DEG_S * f64::from(codec::MAX_PAN_SPEED)).ceil();
        let mut cam = Visca {
            link: Some(link),
            path: path.to_string(),
            settings: settings.clone(),
            decoder: Decoder::new(),
            address: settings.address,
            sign: settings.sign(),
            units_per_degree: settings.visca_units_per_degree(over_network),
            pan_speed: (speed_code as u8).clamp(1, codec::MAX_PAN_SPEED),
            reply_timeout: settings.reply_timeout(),
            settle: settings.settle(),
            tilt: 0,
            commanded_deg: None,
            move_distance_deg: None,
            move_sent_at: None,
            pending: None,
            completed: [false; SOCKETS],
            failed: [None; SOCKETS],
        };
        let chained = cam.link.as_ref().is_some_and(|link| link.chained());
        if !chained {
            // VISCA over IP: one camera an address, nothing to number and
            // no chain to broadcast to; clear the camera's own interface.
            let address = cam.address;
            cam.write(&[0x80 | address, 0x01, 0x00, 0x01, codec::TERMINATOR])?;
            let deadline = Instant::now() + cam.reply_timeout;
            cam.wait_for(deadline, "IF_Clear", |r| {
                matches!(r, Reply::Completion { socket: 0, .. }).then_some(Ok(()))
            })?;
            let deg = cam.position_deg()?;
            cam.commanded_deg = Some(deg);
            return Ok(cam);
        }
        cam.write(&codec::address_set_broadcast())?;
        let deadline = Instant::now() + cam.reply_timeout;
        let next = cam.wait_for(deadline, "Address Set", |r| match r {
            Reply::AddressSet { next } => Some(Ok(next)),
            _ => None,
        })?;
        let cameras = next.saturating_sub(1);
        if cameras == 0 {
            // Our own broadcast came back unchanged: no camera numbered it.
            return Err(Error::new(
                ErrorKind::Protocol,
                format!(
                    "VISCA Address Set on {path} came back unchanged, so no camera answered and the line echoes what is sent; check that the camera is on and that TX and RX are not looped"
                ),
            ));
        }
        if cam.address > cameras {
            return Err(Error::new(
                ErrorKind::InvalidInput,
                format!(
                    "VISCA Address Set on {path} found {cameras} camera(s), so address {} is not on the chain; set address to 1..={cameras}",
                    cam.address
                ),
            ));
        }
        cam.write(&codec::if_clear_broadcast())?;
        let deadline = Instant::now() + cam.reply_timeout;
        cam.wait_for(deadline, "IF_Clear", |r| {
            matches!(r, Reply::IfClear).then_some(Ok(()))
        })?;
        let deg = cam.position_deg()?;
        cam.commanded_deg = Some(deg);
        Ok(cam)
    }

    /// The last commanded absolute angle (paper convention), where known.
    pub fn commanded_deg(&self) -> Option<f64> {
        self.commanded_deg
    }

    /// Position counts per degree in use.
    pub fn units_per_degree(&self) -> f64 {
        self.units_per_degree
    }

    fn who(&self) -> String {
        format!("VISCA camera {} on {}", self.address, self.path)
    }

    fn write(&mut self, bytes: &[u8]) -> Result<()> {
        let timeout = self.reply_timeout;
        match &mut self.link {
            Some(link) => link.write_all(bytes, timeout),
            None => Err(not_open("VISCA camera", &self.path)),
        }
    }

    fn rejected(&self, what: &str, code: ErrorCode) -> Error {
        exchange::rejected(&self.who(), what, code)
    }

    /// Records a reply nobody is waiting for right now.
    fn note(&mut self, reply: Reply) {
        match reply {
            Reply::Completion { socket, .. } => self.completed[usize::from(socket)] = true,
            Reply::Error { socket, code, .. } => self.failed[usize::from(socket)] = Some(code),
            _ => {}
        }
    }

    /// Reads replies until `pick` returns a result or `deadline` passes.
    /// Replies from other cameras and invalid packets are skipped, and
    /// named in the error if nothing useful came.
    fn wait_for<T>(
        &mut self,
        deadline: Instant,
        what: &str,
        mut pick: impl FnMut(Reply) -> Option<Result<T>>,
    ) -> Result<T> {
        let started = Instant::now();
        let mut watch = ReplyWatch::default();
        let mut buf = [0u8; 64];
        loop {
            while let Some(reply) = watch.next(&mut self.decoder, self.address) {
                if let Some(result) = pick(reply) {
                    return result;
                }
                self.note(reply);
            }
            let link = self
                .link
                .as_mut()
                .ok_or_else(|| not_open("VISCA camera", &self.path))?;
            let n = link.read_until(&mut buf, deadline)?;
            if n == 0 {
                break;
            }
            self.decoder.push(&buf[..n]);
        }
        Err(watch.silence_error(&self.who(), what, started.elapsed()))
    }

    /// Sends a command and waits for its ACK; returns the socket.
    fn send_command(&mut self, bytes: &[u8], what: &str) -> Result<u8> {
        self.write(bytes)?;
        let deadline = Instant::now() + self.reply_timeout;
        let pending = self.pending;
        let socket = self.wait_for(deadline, what, |r| match r {
            Reply::Ack { socket, .. } => Some(Ok(Ok(socket))),
            // An error for the move in progress is not about this command.
            Reply::Error { socket, .. } if Some(socket) == pending => None,
            Reply::Error { code, .. } => Some(Ok(Err(code))),
            _ => None,
        });
        match socket {
            Ok(Ok(socket)) => {
                self.completed[usize::from(socket)] = false;
                self.failed[usize::from(socket)] = None;
                Ok(socket)
            }
            Ok(Err(code)) => Err(self.rejected(what, code)),
            Err(e) => Err(e),
        }
    }

    /// Waits for the Completion of the command in `socket`.
    fn wait_completion(&mut self, socket: u8, deadline: Instant, what: &str) -> Result<()> {
        let slot = usize::from(socket);
        if std::mem::take(&mut self.completed[slot]) {
            return Ok(());
        }
        if let Some(code) = self.failed[slot].take() {
            return Err(self.rejected(what, code));
        }
        let started = Instant::now();
        let result = self.wait_for(deadline, what, |r| match r {
            Reply::Completion { socket: s, .. } if s == socket => Some(Ok(None)),
            Reply::Error {
                socket: s, code, ..
            } if s == socket => Some(Ok(Some(code))),
            _ => None,
        });
        match result {
            Ok(None) => Ok(()),
            Ok(Some(code)) => Err(self.rejected(what, code)),
            Err(e) if e.kind() == ErrorKind::Timeout => Err(Error::new(
                ErrorKind::Timeout,
                format!(
                    "{} acknowledged {what} but sent no Completion in {} ms; raise move_timeout_ms or check the camera",
                    self.who(),
                    started.elapsed().as_millis()
                ),
            )),
            Err(e) => Err(e),
        }
    }

    /// Reads pan and tilt counts.
    fn position_counts(&mut self, deadline: Instant) -> Result<(i16, i16)> {
        self.write(&codec::pan_tilt_position_inquiry(self.address))?;
        let pending = self.pending;
        let result = self.wait_for(deadline, "the position inquiry", |r| match r {
            Reply::Position { pan, tilt, .. } => Some(Ok(Ok((pan, tilt)))),
            Reply::Error { socket, .. } if Some(socket) == pending => None,
            Reply::Error { code, .. } => Some(Ok(Err(code))),
            _ => None,
        })?;
        result.map_err(|code| self.rejected("the position inquiry", code))
    }

    fn position_deg(&mut self) -> Result<f64> {
        let (pan, tilt) = self.position_counts(Instant::now() + self.reply_timeout)?;
        self.tilt = tilt;
        Ok(self.sign * f64::from(pan) / self.units_per_degree)
    }

    fn counts(&self, what: &str, deg: f64) -> Result<i16> {
        let counts = (self.sign * deg * self.units_per_degree).round();
        if counts < f64::from(i16::MIN) || counts > f64::from(i16::MAX) {
            return Err(Error::new(
                ErrorKind::InvalidInput,
                format!(
                    "{what} {deg:.2}° is {counts} position counts at {:.3} counts per degree, outside VISCA's 16-bit range",
                    self.units_per_degree
                ),
            ));
        }
        Ok(counts as i16)
    }
}

impl PanAxis for Visca {
    fn move_to(&mut self, deg: f64) -> Result<()> {
        check_angle("pan target", deg)?;
        let target = normalize_deg(deg);
        let pan = self.counts("pan target", target)?;
        let packet =
            codec::pan_tilt_absolute(self.address, self.pan_speed, TILT_SPEED, pan, self.tilt);
        let socket = self.send_command(&packet, "the absolute pan move")?;
        self.pending = Some(socket);
        self.move_sent_at = Some(Instant::now());
        self.move_distance_deg = self
            .commanded_deg
            .map(|from| normalize_deg(target - from).abs());
        self.commanded_deg = Some(target);
        Ok(())
    }

    fn move_by(&mut self, delta_deg: f64) -> Result<()> {
        check_angle("pan step", delta_deg)?;
        let pan = self.counts("pan step", delta_deg)?;
        let packet = codec::pan_tilt_relative(self.address, self.pan_speed, TILT_SPEED, pan, 0);
        let socket = self.send_command(&packet, "the relative pan move")?;
        self.pending = Some(socket);
        self.move_sent_at = Some(Instant::now());
        self.move_distance_deg = Some(delta_deg.abs());
        self.commanded_deg = self.commanded_deg.map(|c| normalize_deg(c + delta_deg));
        Ok(())
    }

    fn stop(&mut self) -> Result<()> {
        let packet = codec::pan_tilt_stop(self.address, self.pan_speed, TILT_SPEED);
        let socket = self.send_command(&packet, "stop")?;
        self.pending = None;
        self.wait_completion(socket, Instant::now() + self.reply_timeout, "stop")?;
        self.commanded_deg = Some(self.position_deg()?);
        Ok(())
    }

    fn home(&mut self) -> Result<()> {
        let socket = self.send_command(&codec::pan_tilt_home(self.address), "home")?;
        self.pending = Some(socket);
        self.move_sent_at = Some(Instant::now());
        self.move_distance_deg = self.commanded_deg.map(|from| normalize_deg(from).abs());
        self.commanded_deg = Some(0.0);
        self.tilt = 0;
        Ok(())
    }

    fn position(&mut self) -> Result<Option<f64>> {
        self.position_deg().map(Some)
    }

    fn move_wait(&self) -> Duration {
        move_wait(&self.settings, self.move_distance_deg)
    }

    fn reopen(&mut self) -> Result<()> {
        // Close first: the port is opened exclusively.
        self.link = None;
        *self = Visca::open_checked(&self.path, &self.settings)?;
        Ok(())
    }

    fn wait_done(&mut self, timeout: Duration) -> Result<MoveDone> {
        let Some(socket) = self.pending else {
            let deg = self.position_deg()?;
            return Ok(MoveDone {
                evidence: MoveEvidence::Completion,
                position_deg: Some(deg),
            });
        };
        let slot = usize::from(socket);
        let early = if std::mem::take(&mut self.completed[slot]) {
            Some(Ok(()))
        } else {
            self.failed[slot].take().map(Err)
        };
        let elapsed = self.move_sent_at.map_or(Duration::ZERO, |t| t.elapsed());
        let plan = MovePlan {
            who: self.who(),
            address: self.address,
            socket,
            early,
            target_deg: self.commanded_deg,
            sign: self.sign,
            units_per_degree: self.units_per_degree,
            deadline: timeout.min(MAX_WAIT),
            // A caller waiting as long as the move may take gives up for
            // good: stop the camera rather than leave it turning.
            stop_on_timeout: elapsed + timeout >= self.move_wait(),
            stop: codec::pan_tilt_stop(self.address, self.pan_speed, TILT_SPEED).to_vec(),
            reply_timeout: self.reply_timeout,
            settle: self.settle,
        };
        let mut wait = MoveWait::new(plan, std::mem::take(&mut self.decoder));
        let write_timeout = self.reply_timeout;
        let result = match self.link.as_mut() {
            Some(link) => drive(link.as_mut(), write_timeout, &mut wait),
            None => Err(not_open("VISCA camera", &self.path)),
        };
        if wait.is_over() {
            self.pending = None;
        }
        if wait.stopped() {
            // Stopped part-way: where is unknown until the camera says.
            self.commanded_deg = None;
        }
        if let (Some(off), Ok(arrived)) = (wait.off_target_deg(), &result) {
            tracing::warn!(
                camera = %self.who(),
                reported_deg = arrived.done.position_deg,
                off_deg = off,
                "the camera reported Completion but stands {off:.2}° from the target; check units_per_degree and the camera"
            );
        }
        self.decoder = wait.into_decoder();
        let arrived = result?;
        self.tilt = arrived.tilt;
        Ok(arrived.done)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serialport::SerialPort;
    use std::io::{Read, Write};

    #[test]
    fn an_echoing_line_is_named_not_given_an_impossible_address_range() {
        // A looped-back line returns Address Set unchanged (`88 30 01 FF`):
        // it used to say "set address to 1..=0".
        let (mut master, slave) = serialport::TTYPort::pair().unwrap();
        let path = slave.name().unwrap();
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let echo = {
            let stop = stop.clone();
            std::thread::spawn(move || {
                master.set_timeout(Duration::from_millis(20)).unwrap();
                let mut buf = [0u8; 64];
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    if let Ok(n) = master.read(&mut buf) {
                        let _ = master.write_all(&buf[..n]);
                    }
                }
            })
        };
        let settings = PtzSettings {
            protocol: crate::ptz::Protocol::Visca,
            ..PtzSettings::default()
        };
        let e = Visca::open(&path, &settings).unwrap_err();
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        echo.join().unwrap();
        assert_eq!(e.kind(), ErrorKind::Protocol, "{e}");
        let text = e.to_string();
        assert!(text.contains("came back unchanged"), "{text}");
        assert!(!text.contains("1..=0"), "{text}");
        drop(slave);
    }
}
