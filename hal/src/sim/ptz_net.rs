//! The wires a simulated pan unit is served on: its pty, or a socket on a
//! loopback address (TCP, raw UDP, or Sony VISCA over IP), with the
//! network's own faults, lost and doubled datagrams.
//!
//! A raw-VISCA camera cannot tell a doubled command from a new one (no
//! sequence number), so on raw UDP only the replies are doubled; VISCA over
//! IP doubles both ways and the camera refuses the repeated number.

use super::rng::Rng;
use crate::transport::Scheme;
use crate::transport::visca_ip::{self, PayloadType, SequenceCheck};
use serialport::TTYPort;
use std::collections::VecDeque;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicUsize, Ordering};
use std::time::Duration;

/// How long one wait for bytes lasts, so the serving thread sees its stop
/// flag and sends Completions on time.
const POLL: Duration = Duration::from_millis(5);

/// The network's faults and what they did, shared with the [`super::ptz::SimPtz`]
/// handle.
#[derive(Debug, Default)]
pub(crate) struct NetFaults {
    /// Datagrams lost, per million.
    pub loss_ppm: AtomicU32,
    /// Datagrams doubled, per million.
    pub duplicate_ppm: AtomicU32,
    pub lost: AtomicUsize,
    pub doubled: AtomicUsize,
    /// Set by `reboot`: drop the connection and forget the sequence count.
    pub reboot: AtomicBool,
}

impl NetFaults {
    fn draw(rng: &mut Rng, ppm: &AtomicU32) -> bool {
        let p = f64::from(ppm.load(Ordering::Relaxed)) / 1e6;
        p > 0.0 && rng.next_f64() < p
    }

    fn lose(&self, rng: &mut Rng) -> bool {
        let lost = NetFaults::draw(rng, &self.loss_ppm);
        if lost {
            self.lost.fetch_add(1, Ordering::Relaxed);
        }
        lost
    }

    fn double(&self, rng: &mut Rng) -> bool {
        let doubled = NetFaults::draw(rng, &self.duplicate_ppm);
        if doubled {
            self.doubled.fetch_add(1, Ordering::Relaxed);
        }
        doubled
    }
}

/// Where the serving thread reads requests and writes replies. A tag goes
/// with each: the VISCA-over-IP sequence number a reply must carry (0
/// elsewhere).
pub(crate) trait Wire: Send {
    /// Bytes that arrived within a short wait, and their tag; `None`
    /// when nothing did.
    fn recv(&mut self, buf: &mut [u8]) -> Option<(usize, u32)>;

    /// Sends reply bytes; a client that went away is not the simulator's
    /// problem.
    fn send(&mut self, bytes: &[u8], tag: u32);
}

impl Wire for TTYPort {
    fn recv(&mut self, buf: &mut [u8]) -> Option<(usize, u32)> {
        match self.read(buf) {
            Ok(0) => {
                std::thread::sleep(POLL);
                None
            }
            Ok(n) => Some((n, 0)),
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => None,
            // EIO and the like while no client holds the port: wait.
            Err(_) => {
                std::thread::sleep(POLL);
                None
            }
        }
    }

    fn send(&mut self, bytes: &[u8], _tag: u32) {
        let _ = self.write_all(bytes);
    }
}

/// Opens the wire for `scheme` on `listen`; returns it and the address it
/// took (the port, where 0 was asked).
pub(crate) fn listen(
    scheme: Scheme,
    listen: SocketAddr,
    faults: Arc<NetFaults>,
) -> std::io::Result<(Box<dyn Wire>, SocketAddr)> {
    if !listen.ip().is_loopback() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("the simulated unit serves loopback addresses only, not {listen}"),
        ));
    }
    if scheme.is_udp() {
        let socket = bind_udp(listen)?;
        socket.set_read_timeout(Some(POLL))?;
        let local = socket.local_addr()?;
        let framing = match scheme {
            Scheme::ViscaIp => Framing::ViscaIp(SequenceCheck::default()),
            _ => Framing::Raw,
        };
        let wire = UdpWire {
            socket,
            peer: None,
            faults,
            rng: Rng::new(17),
            framing,
            replay: VecDeque::new(),
        };
        Ok((Box::new(wire), local))
    } else {
        let listener = TcpListener::bind(listen)?;
        listener.set_nonblocking(true)?;
        let local = listener.local_addr()?;
        Ok((
            Box::new(TcpWire {
                listener,
                stream: None,
                faults,
            }),
            local,
        ))
    }
}

/// A UDP socket with SO_REUSEADDR: the `visca-over-ip` Python client binds
/// its inquiry socket to the camera's port on every address, which Linux
/// allows only where both sockets set it. A port taken already is refused
/// first, as a plain bind would.
fn bind_udp(listen: SocketAddr) -> std::io::Result<UdpSocket> {
    if listen.port() != 0 {
        drop(UdpSocket::bind(listen).map_err(|e| {
            std::io::Error::new(e.kind(), format!("cannot serve on {listen}: {e}"))
        })?);
    }
    let domain = socket2::Domain::for_address(listen);
    let socket = socket2::Socket::new(domain, socket2::Type::DGRAM, Some(socket2::Protocol::UDP))?;
    socket.set_reuse_address(true)?;
    socket.bind(&listen.into())?;
    Ok(socket.into())
}

/// One TCP client at a time; the next waits in the backlog until it leaves.
struct TcpWire {
    listener: TcpListener,
    stream: Option<TcpStream>,
    faults: Arc<NetFaults>,
}

impl Wire for TcpWire {
    fn recv(&mut self, buf: &mut [u8]) -> Option<(usize, u32)> {
        if self.faults.reboot.swap(false, Ordering::Relaxed) {
            // Closing drops the connection as a power cycle would.
            self.stream = None;
        }
        let Some(stream) = &mut self.stream else {
            match self.listener.accept() {
                Ok((stream, _)) => {
                    let _ = stream.set_nodelay(true);
                    let _ = stream.set_read_timeout(Some(POLL));
                    self.stream = Some(stream);
                }
                Err(_) => std::thread::sleep(POLL),
            }
            return None;
        };
        match stream.read(buf) {
            Ok(0) => {
                self.stream = None;
                None
            }
            Ok(n) => Some((n, 0)),
            Err(e) if crate::transport::net::is_no_data(&e) => None,
            Err(_) => {
                self.stream = None;
                None
            }
        }
    }

    fn send(&mut self, bytes: &[u8], _tag: u32) {
        if let Some(stream) = &mut self.stream
            && stream.write_all(bytes).is_err()
        {
            self.stream = None;
        }
    }
}

enum Framing {
    /// One VISCA packet a datagram.
    Raw,
    /// Sony's header; the camera's sequence count.
    ViscaIp(SequenceCheck),
}

/// Replies go to whoever sent last (the Python client asks from two ports).
struct UdpWire {
    socket: UdpSocket,
    peer: Option<SocketAddr>,
    faults: Arc<NetFaults>,
    rng: Rng,
    framing: Framing,
    /// Doubled requests, seen again before the next one.
    replay: VecDeque<Vec<u8>>,
}

impl UdpWire {
    fn transmit(&mut self, datagram: &[u8]) {
        let Some(peer) = self.peer else { return };
        if self.faults.lose(&mut self.rng) {
            return;
        }
        let copies = if self.faults.double(&mut self.rng) {
            2
        } else {
            1
        };
        for _ in 0..copies {
            let _ = self.socket.send_to(datagram, peer);
        }
    }

    /// A request's VISCA bytes and tag, or `None` for a message the
    /// framing answers itself (RESET, a repeated number) or drops.
    fn unwrap(&mut self, datagram: &[u8], buf: &mut [u8]) -> Option<(usize, u32)> {
        let Framing::ViscaIp(check) = &mut self.framing else {
            let n = datagram.len().min(buf.len());
            buf[..n].copy_from_slice(&datagram[..n]);
            return Some((n, 0));
        };
        let message = visca_ip::decode(datagram).ok()?;
        match message.kind {
            PayloadType::Control if message.payload == visca_ip::RESET => {
                check.reset();
                let ack =
                    visca_ip::encode(PayloadType::ControlReply, message.seq, &visca_ip::RESET);
                self.transmit(&ack);
                None
            }
            PayloadType::Command | PayloadType::Inquiry | PayloadType::DeviceSetting => {
                if !check.accept(message.seq) {
                    let refused = visca_ip::encode(
                        PayloadType::Control,
                        message.seq,
                        &visca_ip::ERROR_SEQUENCE,
                    );
                    self.transmit(&refused);
                    return None;
                }
                let n = message.payload.len().min(buf.len());
                buf[..n].copy_from_slice(&message.payload[..n]);
                Some((n, message.seq))
            }
            _ => {
                let refused = visca_ip::encode(
                    PayloadType::Control,
                    message.seq,
                    &visca_ip::ERROR_MESSAGE_TYPE,
                );
                self.transmit(&refused);
                None
            }
        }
    }
}

impl Wire for UdpWire {
    fn recv(&mut self, buf: &mut [u8]) -> Option<(usize, u32)> {
        if self.faults.reboot.swap(false, Ordering::Relaxed)
            && let Framing::ViscaIp(check) = &mut self.framing
        {
            check.forget();
        }
        if let Some(again) = self.replay.pop_front() {
            return self.unwrap(&again, buf);
        }
        let mut datagram = [0u8; 128];
        let (n, from) = self.socket.recv_from(&mut datagram).ok()?;
        if self.faults.lose(&mut self.rng) {
            return None;
        }
        self.peer = Some(from);
        let datagram = &datagram[..n];
        if matches!(self.framing, Framing::ViscaIp(_)) && self.faults.double(&mut self.rng) {
            self.replay.push_back(datagram.to_vec());
        }
        self.unwrap(datagram, buf)
    }

    fn send(&mut self, bytes: &[u8], tag: u32) {
        match self.framing {
            Framing::Raw => self.transmit(bytes),
            Framing::ViscaIp(_) => {
                // Garbage before a reply can make it longer than a payload
                // may be: it then spans two datagrams.
                for chunk in bytes.chunks(visca_ip::MAX_PAYLOAD_LEN) {
                    let datagram = visca_ip::encode(PayloadType::Reply, tag, chunk);
                    self.transmit(&datagram);
                }
            }
        }
    }
}
