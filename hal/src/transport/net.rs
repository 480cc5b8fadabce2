//! The network links: thin socket wrappers around the sans-I/O cores.
//!
//! The host is resolved when the link opens (so a camera's new address is
//! found at the next reopen). A dropped TCP connection, or an ICMP "port
//! unreachable" on UDP (the camera rebooting), reads as `Disconnected`, which
//! makes the daemon reopen the unit, handshake included.

use super::raw_udp::{RawDatagrams, Received};
use super::visca_ip::{Note, Outcome, Session};
use super::{Link, Scheme};
use crate::error::{Error, ErrorKind, Result, io_error_kind};
use std::collections::VecDeque;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs, UdpSocket};
use std::time::{Duration, Instant};

/// How many times a datagram goes out at most, the first send included.
pub const MAX_SENDS: u32 = 4;

/// The wait before a datagram is resent: a quarter of the reply timeout,
/// so that [`MAX_SENDS`] sends fit in it.
pub fn retransmit_after(reply_timeout: Duration) -> Duration {
    (reply_timeout / MAX_SENDS).max(Duration::from_millis(5))
}

/// Whether a socket error only means that nothing came (or went) in time.
pub(crate) fn is_no_data(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::WouldBlock
            | std::io::ErrorKind::TimedOut
            | std::io::ErrorKind::Interrupted
    )
}

/// A shortest socket timeout: zero would mean "block forever".
const MIN_WAIT: Duration = Duration::from_millis(1);

/// Opens a link of `scheme` to `host:port`.
pub fn open(
    scheme: Scheme,
    host: &str,
    port: u16,
    reply_timeout: Duration,
) -> Result<Box<dyn Link>> {
    let name = super::Endpoint::Net {
        scheme,
        host: host.to_string(),
        port,
    }
    .to_string();
    let addrs = resolve(&name, host, port)?;
    match scheme {
        Scheme::ViscaTcp | Scheme::PelcoDTcp => {
            Ok(Box::new(TcpLink::connect(name, &addrs, reply_timeout)?))
        }
        Scheme::ViscaUdp => {
            let socket = udp_to(&name, &addrs)?;
            let core = RawDatagrams::new(retransmit_after(reply_timeout), MAX_SENDS);
            Ok(Box::new(DatagramLink::new(socket, name, core)))
        }
        Scheme::ViscaIp => {
            let socket = udp_to(&name, &addrs)?;
            let mut session = Session::new(retransmit_after(reply_timeout), MAX_SENDS);
            let reset = session.start(Duration::ZERO);
            let link = DatagramLink::new(socket, name, session);
            link.send_datagram(&reset)?;
            Ok(Box::new(link))
        }
    }
}

fn resolve(name: &str, host: &str, port: u16) -> Result<Vec<SocketAddr>> {
    let addrs: Vec<SocketAddr> = (host, port)
        .to_socket_addrs()
        .map_err(|e| {
            Error::with_source(
                ErrorKind::Disconnected,
                format!("cannot resolve the host of {name}"),
                e,
            )
            .with_hint("check the host name and DNS")
        })?
        .collect();
    if addrs.is_empty() {
        return Err(Error::new(
            ErrorKind::Disconnected,
            format!("{name}: the host has no address; check the host name"),
        ));
    }
    Ok(addrs)
}

/// Maps a socket error; a refused connection or port is a camera that is
/// off, rebooting or on another port.
fn net_error(name: &str, doing: &str, e: std::io::Error) -> Error {
    let kind = match e.kind() {
        std::io::ErrorKind::ConnectionRefused | std::io::ErrorKind::ConnectionAborted => {
            ErrorKind::Disconnected
        }
        _ => io_error_kind(&e),
    };
    let error = Error::with_source(kind, format!("{doing} {name} failed"), e);
    match kind {
        ErrorKind::Disconnected => error.with_hint(
            "the camera is off, rebooting or on another port, or the link dropped; it is reconnected at the next reopen",
        ),
        _ => error,
    }
}

fn timed_out(name: &str, doing: &str, timeout: Duration) -> Error {
    Error::new(
        ErrorKind::Timeout,
        format!("{doing} {name} timed out after {} ms", timeout.as_millis()),
    )
}

/// A UDP socket that takes datagrams from the first address only.
fn udp_to(name: &str, addrs: &[SocketAddr]) -> Result<UdpSocket> {
    let mut last = None;
    for addr in addrs {
        let local: SocketAddr = if addr.is_ipv4() {
            (std::net::Ipv4Addr::UNSPECIFIED, 0).into()
        } else {
            (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
        };
        match UdpSocket::bind(local).and_then(|s| s.connect(addr).map(|()| s)) {
            Ok(socket) => return Ok(socket),
            Err(e) => last = Some(e),
        }
    }
    Err(net_error(
        name,
        "opening a socket to",
        last.unwrap_or_else(|| std::io::Error::other("no address")),
    ))
}

/// Copies out what is pending, as a read does.
fn take_pending(pending: &mut VecDeque<u8>, buf: &mut [u8]) -> usize {
    let n = pending.len().min(buf.len());
    for (slot, byte) in buf.iter_mut().zip(pending.drain(..n)) {
        *slot = byte;
    }
    n
}

/// Waits for one datagram until `until`; `Ok(None)` when none came.
fn recv_until(
    socket: &UdpSocket,
    name: &str,
    buf: &mut [u8],
    until: Instant,
) -> Result<Option<usize>> {
    let left = until
        .saturating_duration_since(Instant::now())
        .max(MIN_WAIT);
    socket
        .set_read_timeout(Some(left))
        .map_err(|e| net_error(name, "setting a timeout on", e))?;
    match socket.recv(buf) {
        Ok(n) => Ok(Some(n)),
        Err(e) if is_no_data(&e) => Ok(None),
        Err(e) => Err(net_error(name, "reading from", e)),
    }
}

/// A TCP stream: raw VISCA or Pelco-D bytes, as a serial line carries them.
#[derive(Debug)]
pub struct TcpLink {
    stream: TcpStream,
    name: String,
}

impl TcpLink {
    /// Connects to the first address that answers within `timeout`.
    pub fn connect(name: String, addrs: &[SocketAddr], timeout: Duration) -> Result<TcpLink> {
        let timeout = timeout.max(Duration::from_millis(100));
        let mut last = None;
        for addr in addrs {
            match TcpStream::connect_timeout(addr, timeout) {
                Ok(stream) => {
                    // Commands are a few bytes each: send them at once.
                    let _ = stream.set_nodelay(true);
                    return Ok(TcpLink { stream, name });
                }
                Err(e) => last = Some(e),
            }
        }
        let e = last.unwrap_or_else(|| std::io::Error::other("no address"));
        if e.kind() == std::io::ErrorKind::TimedOut {
            return Err(timed_out(&name, "connecting to", timeout)
                .with_hint("check the address, the network and the camera"));
        }
        Err(net_error(&name, "connecting to", e))
    }

    fn closed(&self) -> Error {
        Error::new(
            ErrorKind::Disconnected,
            format!("{} closed the connection", self.name),
        )
        .with_hint("the camera or serial server rebooted or the link dropped; it is reconnected at the next reopen")
    }
}

impl Link for TcpLink {
    fn write_all(&mut self, bytes: &[u8], timeout: Duration) -> Result<()> {
        let deadline = Instant::now() + timeout;
        let mut rest = bytes;
        while !rest.is_empty() {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(timed_out(&self.name, "writing to", timeout));
            }
            self.stream
                .set_write_timeout(Some(left.max(MIN_WAIT)))
                .map_err(|e| net_error(&self.name, "setting a timeout on", e))?;
            match self.stream.write(rest) {
                Ok(0) => return Err(self.closed()),
                Ok(n) => rest = &rest[n..],
                Err(e) if is_no_data(&e) => {}
                Err(e) => return Err(net_error(&self.name, "writing to", e)),
            }
        }
        Ok(())
    }

    fn read_until(&mut self, buf: &mut [u8], deadline: Instant) -> Result<usize> {
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(0);
            }
            self.stream
                .set_read_timeout(Some(left.max(MIN_WAIT)))
                .map_err(|e| net_error(&self.name, "setting a timeout on", e))?;
            match self.stream.read(buf) {
                Ok(0) => return Err(self.closed()),
                Ok(n) => return Ok(n),
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) =>
                {
                    return Ok(0);
                }
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(net_error(&self.name, "reading from", e)),
            }
        }
    }
}

fn send_on(socket: &UdpSocket, name: &str, datagram: &[u8]) -> Result<()> {
    match socket.send(datagram) {
        Ok(_) => Ok(()),
        Err(e) => Err(net_error(name, "sending to", e)),
    }
}

/// The sans-I/O side of a datagram link: what to send for a packet, when
/// to resend, what a received datagram means.
pub trait DatagramCore: Send + std::fmt::Debug {
    /// The datagrams that carry `packet`, written at `now`.
    fn write(&mut self, packet: &[u8], now: Duration) -> Vec<Vec<u8>>;
    /// What is due at `now` (a retransmission).
    fn poll(&mut self, now: Duration) -> Outcome;
    /// When [`DatagramCore::poll`] next has something to do.
    fn next_deadline(&self) -> Option<Duration>;
    /// What a received datagram means.
    fn receive(&mut self, datagram: &[u8], now: Duration) -> Outcome;
    /// See [`Link::chained`].
    fn chained(&self) -> bool;
}

impl DatagramCore for Session {
    fn write(&mut self, packet: &[u8], now: Duration) -> Vec<Vec<u8>> {
        self.send(packet, now)
    }
    fn poll(&mut self, now: Duration) -> Outcome {
        Session::poll(self, now)
    }
    fn next_deadline(&self) -> Option<Duration> {
        Session::next_deadline(self)
    }
    fn receive(&mut self, datagram: &[u8], now: Duration) -> Outcome {
        Session::receive(self, datagram, now)
    }
    fn chained(&self) -> bool {
        false
    }
}

impl DatagramCore for RawDatagrams {
    fn write(&mut self, packet: &[u8], now: Duration) -> Vec<Vec<u8>> {
        self.sent(packet, now);
        vec![packet.to_vec()]
    }
    fn poll(&mut self, now: Duration) -> Outcome {
        match RawDatagrams::poll(self, now) {
            Some(again) => Outcome {
                send: vec![again],
                deliver: Vec::new(),
                note: Some(Note::Retransmitted { seq: 0, sends: 0 }),
            },
            None => Outcome::default(),
        }
    }
    fn next_deadline(&self) -> Option<Duration> {
        RawDatagrams::next_deadline(self)
    }
    fn receive(&mut self, datagram: &[u8], _now: Duration) -> Outcome {
        match RawDatagrams::receive(self, datagram) {
            Received::Deliver => Outcome {
                deliver: datagram.to_vec(),
                ..Outcome::default()
            },
            Received::Duplicate => Outcome {
                note: Some(Note::Duplicate { seq: 0 }),
                ..Outcome::default()
            },
        }
    }
    fn chained(&self) -> bool {
        // Raw VISCA may reach a serial server with a chain behind it.
        true
    }
}

/// A UDP link: raw VISCA ([`RawDatagrams`]) or Sony VISCA over IP
/// ([`Session`]).
#[derive(Debug)]
pub struct DatagramLink<C> {
    socket: UdpSocket,
    name: String,
    core: C,
    epoch: Instant,
    pending: VecDeque<u8>,
}

impl<C: DatagramCore> DatagramLink<C> {
    fn new(socket: UdpSocket, name: String, core: C) -> DatagramLink<C> {
        DatagramLink {
            socket,
            name,
            core,
            epoch: Instant::now(),
            pending: VecDeque::new(),
        }
    }

    fn send_datagram(&self, datagram: &[u8]) -> Result<()> {
        send_on(&self.socket, &self.name, datagram)
    }

    /// Sends what `outcome` asks, logs its note, keeps its bytes.
    fn carry_out(&mut self, outcome: Outcome) -> Result<()> {
        if let Some(note) = &outcome.note {
            log_note(&self.name, note);
        }
        for datagram in &outcome.send {
            self.send_datagram(datagram)?;
        }
        self.pending.extend(outcome.deliver);
        Ok(())
    }
}

fn log_note(name: &str, note: &Note) {
    match note {
        Note::Retransmitted { seq, sends } => {
            tracing::debug!(link = %name, seq, sends, "no reply yet: sent again (same sequence number)");
        }
        Note::Duplicate { seq } => {
            tracing::debug!(link = %name, seq, "dropped a reply seen before");
        }
        Note::ResetAcknowledged => {
            tracing::debug!(link = %name, "the camera reset its sequence number")
        }
        Note::ResetUnanswered => tracing::warn!(
            link = %name,
            "the camera did not acknowledge the sequence reset; going on without (it may not implement control messages)"
        ),
        Note::SequenceRefused { seq, command } => tracing::warn!(
            link = %name,
            seq,
            command,
            "the camera refused a sequence number (its reply was lost, or the camera restarted); resetting the sequence"
        ),
        Note::InquiriesAsCommands => tracing::warn!(
            link = %name,
            "the camera refused the inquiry payload type 0110h; sending inquiries as 0100h from now on"
        ),
        Note::AckFromCompletion { seq } => {
            tracing::debug!(link = %name, seq, "the ACK was lost; the Completion stands for it");
        }
        Note::CameraError { payload } => tracing::warn!(
            link = %name,
            "the camera reported a control error {payload:02X?}"
        ),
        Note::Invalid(why) => tracing::warn!(link = %name, "ignored a datagram: {why}"),
    }
}

impl<C: DatagramCore> Link for DatagramLink<C> {
    fn write_all(&mut self, bytes: &[u8], _timeout: Duration) -> Result<()> {
        // A datagram goes whole or not at all; the kernel does not block.
        for datagram in self.core.write(bytes, self.epoch.elapsed()) {
            self.send_datagram(&datagram)?;
        }
        Ok(())
    }

    fn read_until(&mut self, buf: &mut [u8], deadline: Instant) -> Result<usize> {
        let mut datagram = [0u8; 64];
        loop {
            if !self.pending.is_empty() {
                return Ok(take_pending(&mut self.pending, buf));
            }
            let polled = self.core.poll(self.epoch.elapsed());
            self.carry_out(polled)?;
            if !self.pending.is_empty() {
                continue;
            }
            if Instant::now() >= deadline {
                return Ok(0);
            }
            let until = match self.core.next_deadline() {
                Some(at) => deadline.min(self.epoch + at),
                None => deadline,
            };
            if let Some(n) = recv_until(&self.socket, &self.name, &mut datagram, until)? {
                let outcome = self.core.receive(&datagram[..n], self.epoch.elapsed());
                self.carry_out(outcome)?;
            }
        }
    }

    fn chained(&self) -> bool {
        self.core.chained()
    }
}
