//! Simulated pan units over a pty: a Pelco-D dome or a VISCA camera, served
//! by a thread on the master side of a real pseudo-terminal pair, so the
//! real serial driver code runs against them; or on a loopback socket
//! ([`SimPtz::serve_net`]: VISCA over IP, raw VISCA over TCP or UDP, Pelco-D
//! over TCP), so the network transports do.
//!
//! Motion is modelled in time: the physical angle ramps from where it was to
//! the target at the configured speed, and [`SimPtz::pan_source`] reports it
//! on the `Timestamp::now()` clock, so a simulated camera can render at the
//! angle the unit really had when a frame was exposed.

use crate::pelco_d::codec::{self as pelco, Command as PelcoCommand};
use crate::ptz::{Protocol, normalize_deg};
use crate::sim::PanSource;
use crate::sim::ptz_net::{self, NetFaults, Wire};
use crate::time::Timestamp;
use crate::transport::{Endpoint, Scheme};
use crate::visca::codec::{self as visca, Request};
use serialport::{SerialPort, TTYPort};
use std::fmt;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

/// How a simulated unit behaves.
#[derive(Debug, Clone, PartialEq)]
pub struct SimPtzOptions {
    /// Message set spoken (on a network link, the scheme's protocol wins).
    pub protocol: Protocol,
    /// Pelco-D 1..=255; VISCA 1..=7 (the unit is last on a chain of that
    /// many cameras, so Address Set reports `address` cameras).
    pub address: u8,
    /// Pan speed, degrees per second.
    pub speed_deg_s: f64,
    /// Pelco-D: answer pan position queries (0x51).
    pub position_feedback: bool,
    /// VISCA position counts per degree.
    pub units_per_degree: f64,
    /// +1: the device's positive pan is the paper's positive; -1: mirrored.
    pub direction_sign: i8,
    /// Physical pan angle at start, degrees (paper convention).
    pub start_deg: f64,
    /// [`Fault::SlowCompletion`]: VISCA Completion this much after the end
    /// of the move. (A Pelco-D dome instead moves at a quarter of its speed.)
    pub slow_completion_ms: u64,
    /// [`Fault::ErrorReply`]: the VISCA error code sent (0x41 by default).
    pub error_code: u8,
}

impl Default for SimPtzOptions {
    fn default() -> Self {
        SimPtzOptions {
            protocol: Protocol::PelcoD,
            address: 1,
            speed_deg_s: 90.0,
            position_feedback: true,
            units_per_degree: crate::visca::DEFAULT_UNITS_PER_DEGREE,
            direction_sign: 1,
            start_deg: 0.0,
            slow_completion_ms: 1500,
            error_code: 0x41,
        }
    }
}

/// What a simulated unit speaks, and on what: a serial protocol on a pty,
/// or a network transport on a loopback socket.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SimWire {
    /// Pelco-D or VISCA on a pseudo-terminal.
    Pty(Protocol),
    /// A network transport; its scheme sets the protocol.
    Net(Scheme),
}

/// Where a simulated VISCA-over-IP camera listens by default: not
/// 127.0.0.1, since the `visca-over-ip` Python client binds its inquiry
/// socket to the camera's port on every local address.
pub const DEFAULT_VISCA_IP_LISTEN: &str = "127.0.0.2:52381";

impl SimWire {
    /// The protocol spoken.
    pub fn protocol(self) -> Protocol {
        match self {
            SimWire::Pty(protocol) => protocol,
            SimWire::Net(scheme) => scheme.protocol(),
        }
    }

    /// Whether it serves a network transport (not a tty).
    pub fn is_network(self) -> bool {
        matches!(self, SimWire::Net(_))
    }

    /// VISCA counts per degree unless told: what the driver assumes on the
    /// same link ([`crate::ptz::PtzSettings::visca_units_per_degree`]).
    pub fn default_units_per_degree(self) -> f64 {
        if self.is_network() {
            crate::visca::NETWORK_DEFAULT_UNITS_PER_DEGREE
        } else {
            crate::visca::DEFAULT_UNITS_PER_DEGREE
        }
    }

    /// Where a network unit listens unless told: Sony's port on 127.0.0.2
    /// for VISCA over IP, any free port on 127.0.0.1 for the others.
    pub fn default_listen(self) -> Option<SocketAddr> {
        match self {
            SimWire::Pty(_) => None,
            SimWire::Net(Scheme::ViscaIp) => DEFAULT_VISCA_IP_LISTEN.parse().ok(),
            SimWire::Net(_) => Some(SocketAddr::from(([127, 0, 0, 1], 0))),
        }
    }
}

impl fmt::Display for SimWire {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SimWire::Pty(protocol) => protocol.fmt(f),
            SimWire::Net(scheme) => scheme.fmt(f),
        }
    }
}

impl FromStr for SimWire {
    type Err = String;
    fn from_str(s: &str) -> Result<SimWire, String> {
        s.parse::<Scheme>()
            .map(SimWire::Net)
            .or_else(|_| s.parse::<Protocol>().map(SimWire::Pty))
            .map_err(|_| {
                format!(
                    "unknown protocol {s:?}: use pelco-d or visca (on a pty), or {}",
                    crate::transport::SCHEMES.map(|s| s.as_str()).join(", ")
                )
            })
    }
}

/// Misbehaviour on demand.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    /// Behaves as a healthy unit.
    None,
    /// Reads commands, does nothing, answers nothing.
    Silent,
    /// Stray bytes before every reply (commands still work).
    Garbage,
    /// Pelco-D: replies with a wrong checksum. VISCA (no checksum): replies
    /// with a corrupted message type.
    BadChecksum,
    /// VISCA: every camera command and inquiry answered with the error code
    /// in [`SimPtzOptions::error_code`]. Pelco-D has no error reply: the
    /// dome ignores the command and answers nothing.
    ErrorReply,
    /// VISCA: Completion arrives late; Pelco-D: the dome moves slowly.
    SlowCompletion,
    /// Replies carry the wrong device address.
    WrongAddress,
}

impl Fault {
    /// Every fault, [`Fault::None`] first.
    pub const ALL: [Fault; 7] = [
        Fault::None,
        Fault::Silent,
        Fault::Garbage,
        Fault::BadChecksum,
        Fault::ErrorReply,
        Fault::SlowCompletion,
        Fault::WrongAddress,
    ];

    /// The kebab-case name, as parsed by `FromStr` (`"bad-checksum"`).
    pub fn as_str(self) -> &'static str {
        match self {
            Fault::None => "none",
            Fault::Silent => "silent",
            Fault::Garbage => "garbage",
            Fault::BadChecksum => "bad-checksum",
            Fault::ErrorReply => "error-reply",
            Fault::SlowCompletion => "slow-completion",
            Fault::WrongAddress => "wrong-address",
        }
    }

    fn to_u8(self) -> u8 {
        Fault::ALL.iter().position(|f| *f == self).unwrap_or(0) as u8
    }

    fn from_u8(v: u8) -> Fault {
        Fault::ALL
            .get(usize::from(v))
            .copied()
            .unwrap_or(Fault::None)
    }
}

impl fmt::Display for Fault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Fault {
    type Err = String;
    fn from_str(s: &str) -> Result<Fault, String> {
        Fault::ALL
            .iter()
            .copied()
            .find(|f| f.as_str() == s)
            .ok_or_else(|| {
                let names: Vec<_> = Fault::ALL.iter().map(|f| f.as_str()).collect();
                format!("unknown fault {s:?}: use one of {}", names.join(", "))
            })
    }
}

/// The physical pan angle over time: a ramp from `from` to `to`.
#[derive(Debug, Clone, Copy)]
struct Motion {
    from: f64,
    to: f64,
    start: Timestamp,
    speed_deg_s: f64,
}

impl Motion {
    fn at(&self, t: Timestamp) -> f64 {
        let distance = self.to - self.from;
        let travelled = self.speed_deg_s * t.since(self.start).as_secs_f64();
        if travelled >= distance.abs() {
            self.to
        } else {
            self.from + distance.signum() * travelled
        }
    }

    fn ends_at(&self) -> Timestamp {
        self.start + Duration::from_secs_f64((self.to - self.from).abs() / self.speed_deg_s)
    }

    fn retarget(&mut self, now: Timestamp, to: f64, speed_deg_s: f64) {
        self.from = self.at(now);
        self.to = to;
        self.start = now;
        self.speed_deg_s = speed_deg_s;
    }

    fn halt(&mut self, now: Timestamp) {
        let here = self.at(now);
        self.retarget(now, here, self.speed_deg_s);
    }
}

#[derive(Debug)]
struct Shared {
    motion: Mutex<Motion>,
    fault: AtomicU8,
    error_code: AtomicU8,
    commands: AtomicUsize,
    log: Mutex<Vec<String>>,
    net: Arc<NetFaults>,
}

/// Most entries kept in the command log.
const MAX_LOG: usize = 1000;

impl Shared {
    fn fault(&self) -> Fault {
        Fault::from_u8(self.fault.load(Ordering::Relaxed))
    }

    fn record(&self, what: String) {
        self.commands.fetch_add(1, Ordering::Relaxed);
        let mut log = self.log.lock().unwrap();
        if log.len() >= MAX_LOG {
            log.remove(0);
        }
        log.push(what);
    }

    fn pan_at(&self, t: Timestamp) -> f64 {
        normalize_deg(self.motion.lock().unwrap().at(t))
    }
}

struct MotionSource(Arc<Shared>);

impl PanSource for MotionSource {
    fn pan_deg_at(&self, t: Timestamp) -> f64 {
        self.0.pan_at(t)
    }
}

/// A simulated pan unit on a pty. Dropping it stops the thread and closes
/// the pty.
pub struct SimPtz {
    path: PathBuf,
    shared: Arc<Shared>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    // Held open so the master side never sees a hang-up between clients
    // (none when serving an existing tty).
    _slave: Option<TTYPort>,
}

impl fmt::Debug for SimPtz {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("SimPtz")
            .field("path", &self.path)
            .field("fault", &self.shared.fault())
            .finish()
    }
}

/// Garbage written before replies under [`Fault::Garbage`]: it holds a sync
/// byte / terminator so decoders must resynchronise, but forms no valid
/// frame with what follows.
const PELCO_GARBAGE: [u8; 5] = [0x13, 0xFF, 0x00, 0x42, 0x99];
const VISCA_GARBAGE: [u8; 6] = [0x13, 0x37, 0xFF, 0x9A, 0x00, 0x42];

impl SimPtz {
    /// Refuses options no unit could have.
    fn check(opts: &SimPtzOptions) -> std::io::Result<()> {
        let invalid = |m: String| std::io::Error::new(std::io::ErrorKind::InvalidInput, m);
        if !(opts.speed_deg_s.is_finite() && opts.speed_deg_s > 0.0) {
            return Err(invalid(format!(
                "simulated pan speed must be above 0, got {}",
                opts.speed_deg_s
            )));
        }
        if opts.protocol == Protocol::Visca && !(1..=7).contains(&opts.address) {
            return Err(invalid(format!(
                "VISCA address must be 1..=7, got {}",
                opts.address
            )));
        }
        if !opts.start_deg.is_finite() {
            return Err(invalid(format!(
                "start angle must be finite, got {}",
                opts.start_deg
            )));
        }
        if opts.address == 0 {
            return Err(invalid("address must be at least 1".to_string()));
        }
        if !(opts.units_per_degree.is_finite() && opts.units_per_degree > 0.0) {
            return Err(invalid(format!(
                "units per degree must be above 0, got {}",
                opts.units_per_degree
            )));
        }
        Ok(())
    }

    /// Opens a pty pair and starts serving the protocol on it.
    pub fn spawn(opts: SimPtzOptions) -> std::io::Result<SimPtz> {
        SimPtz::check(&opts)?;
        let (master, slave) = TTYPort::pair().map_err(std::io::Error::from)?;
        let path = PathBuf::from(
            slave
                .name()
                .ok_or_else(|| std::io::Error::other("the pty has no slave path"))?,
        );
        SimPtz::serve(opts, master, path, Some(slave))
    }

    /// Serves the protocol on a tty that already exists, e.g. the host side
    /// of a virtual machine's UART (QEMU's `-serial pty`). The line is put in
    /// raw mode; its speed does not matter to a pty.
    pub fn serve_tty(opts: SimPtzOptions, path: &Path) -> std::io::Result<SimPtz> {
        SimPtz::check(&opts)?;
        let port = serialport::new(path.to_string_lossy(), 9600)
            .open_native()
            .map_err(|e| {
                let e = std::io::Error::from(e);
                std::io::Error::new(e.kind(), format!("cannot open {}: {e}", path.display()))
            })?;
        SimPtz::serve(opts, port, path.to_path_buf(), None)
    }

    fn serve(
        opts: SimPtzOptions,
        mut master: TTYPort,
        path: PathBuf,
        slave: Option<TTYPort>,
    ) -> std::io::Result<SimPtz> {
        master
            .set_timeout(Duration::from_millis(5))
            .map_err(std::io::Error::from)?;
        SimPtz::serve_wire(opts, Box::new(master), path, slave, Arc::default())
    }

    /// Serves the protocol of `scheme` on a socket at `listen`, a loopback
    /// address (port 0: any free one); [`SimPtz::address`] is then its URL.
    /// Lost and doubled datagrams are set with [`SimPtz::set_datagram_faults`].
    pub fn serve_net(
        opts: SimPtzOptions,
        scheme: Scheme,
        listen: SocketAddr,
    ) -> std::io::Result<SimPtz> {
        let opts = SimPtzOptions {
            protocol: scheme.protocol(),
            ..opts
        };
        SimPtz::check(&opts)?;
        let net = Arc::new(NetFaults::default());
        let (wire, local) = ptz_net::listen(scheme, listen, net.clone())?;
        let url = Endpoint::Net {
            scheme,
            host: local.ip().to_string(),
            port: local.port(),
        };
        SimPtz::serve_wire(opts, wire, PathBuf::from(url.to_string()), None, net)
    }

    fn serve_wire(
        opts: SimPtzOptions,
        wire: Box<dyn Wire>,
        path: PathBuf,
        slave: Option<TTYPort>,
        net: Arc<NetFaults>,
    ) -> std::io::Result<SimPtz> {
        let now = Timestamp::now();
        let start = normalize_deg(opts.start_deg);
        let shared = Arc::new(Shared {
            motion: Mutex::new(Motion {
                from: start,
                to: start,
                start: now,
                speed_deg_s: opts.speed_deg_s,
            }),
            fault: AtomicU8::new(Fault::None.to_u8()),
            error_code: AtomicU8::new(opts.error_code),
            commands: AtomicUsize::new(0),
            log: Mutex::new(Vec::new()),
            net,
        });
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let shared = shared.clone();
            let stop = stop.clone();
            std::thread::Builder::new()
                .name(format!("sim-{}", opts.protocol))
                .spawn(move || Server::new(opts, wire, shared).run(&stop))?
        };
        Ok(SimPtz {
            path,
            shared,
            stop,
            thread: Some(thread),
            _slave: slave,
        })
    }

    /// The slave side of the pty: what a driver opens (for a unit on the
    /// network, its URL).
    pub fn tty_path(&self) -> &Path {
        &self.path
    }

    /// What to give a driver (`--ptz`, `pan.device`): the tty path or the
    /// URL.
    pub fn address(&self) -> String {
        self.path.to_string_lossy().into_owned()
    }

    /// Loses and doubles datagrams (on UDP) with these probabilities, 0..=1.
    pub fn set_datagram_faults(&self, loss: f64, duplicate: f64) {
        let ppm = |p: f64| (p.clamp(0.0, 1.0) * 1e6).round() as u32;
        self.shared.net.loss_ppm.store(ppm(loss), Ordering::Relaxed);
        self.shared
            .net
            .duplicate_ppm
            .store(ppm(duplicate), Ordering::Relaxed);
    }

    /// Datagrams lost and doubled so far.
    pub fn datagrams_lost_and_doubled(&self) -> (usize, usize) {
        (
            self.shared.net.lost.load(Ordering::Relaxed),
            self.shared.net.doubled.load(Ordering::Relaxed),
        )
    }

    /// As a power cycle: a TCP client's connection drops, and a VISCA-over-IP
    /// camera forgets its sequence count. Moves in flight are abandoned.
    pub fn reboot(&self) {
        self.shared.net.reboot.store(true, Ordering::Relaxed);
    }

    /// Switches misbehaviour on, or off with [`Fault::None`].
    pub fn set_fault(&self, fault: Fault) {
        self.shared.fault.store(fault.to_u8(), Ordering::Relaxed);
    }

    /// The misbehaviour in force.
    pub fn fault(&self) -> Fault {
        self.shared.fault()
    }

    /// The VISCA error code [`Fault::ErrorReply`] sends.
    pub fn set_error_code(&self, code: u8) {
        self.shared.error_code.store(code, Ordering::Relaxed);
    }

    /// The physical pan angle over time.
    pub fn pan_source(&self) -> Arc<dyn PanSource> {
        Arc::new(MotionSource(self.shared.clone()))
    }

    /// The physical pan angle now, degrees (paper convention).
    pub fn pan_deg(&self) -> f64 {
        self.shared.pan_at(Timestamp::now())
    }

    /// Valid commands addressed to this unit so far (broadcasts included).
    pub fn commands_received(&self) -> usize {
        self.shared.commands.load(Ordering::Relaxed)
    }

    /// The decoded commands, oldest first (the last 1000).
    pub fn command_log(&self) -> Vec<String> {
        self.shared.log.lock().unwrap().clone()
    }
}

impl Drop for SimPtz {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The serving thread's state.
struct Server {
    opts: SimPtzOptions,
    wire: Box<dyn Wire>,
    /// The tag of the request being answered (its VISCA-over-IP sequence
    /// number).
    tag: u32,
    shared: Arc<Shared>,
    sign: f64,
    pelco: pelco::Decoder,
    visca: visca::Decoder,
    /// VISCA: the address Address Set gave this camera.
    visca_address: u8,
    tilt: i16,
    next_socket: u8,
    /// VISCA moves in flight: socket, when their Completion is due, and the
    /// tag of the command.
    in_flight: Vec<(u8, Timestamp, u32)>,
}

impl Server {
    fn new(opts: SimPtzOptions, wire: Box<dyn Wire>, shared: Arc<Shared>) -> Server {
        Server {
            sign: if opts.direction_sign < 0 { -1.0 } else { 1.0 },
            visca_address: opts.address,
            opts,
            wire,
            tag: 0,
            shared,
            pelco: pelco::Decoder::new(),
            visca: visca::Decoder::new(),
            tilt: 0,
            next_socket: 1,
            in_flight: Vec::new(),
        }
    }

    fn run(mut self, stop: &AtomicBool) {
        let mut buf = [0u8; 256];
        while !stop.load(Ordering::Relaxed) {
            if let Some((n, tag)) = self.wire.recv(&mut buf) {
                self.tag = tag;
                match self.opts.protocol {
                    Protocol::PelcoD => self.serve_pelco(&buf[..n]),
                    Protocol::Visca => self.serve_visca(&buf[..n]),
                }
            }
            self.send_due_completions();
        }
    }

    fn send(&mut self, bytes: &[u8]) {
        let garbage: &[u8] = match (self.shared.fault(), self.opts.protocol) {
            (Fault::Garbage, Protocol::PelcoD) => &PELCO_GARBAGE,
            (Fault::Garbage, Protocol::Visca) => &VISCA_GARBAGE,
            _ => &[],
        };
        let mut out = garbage.to_vec();
        out.extend_from_slice(bytes);
        self.wire.send(&out, self.tag);
    }

    fn now_deg(&self) -> f64 {
        self.shared.pan_at(Timestamp::now())
    }

    fn move_speed(&self) -> f64 {
        match (self.shared.fault(), self.opts.protocol) {
            (Fault::SlowCompletion, Protocol::PelcoD) => self.opts.speed_deg_s / 4.0,
            _ => self.opts.speed_deg_s,
        }
    }

    // ---- Pelco-D ----

    fn serve_pelco(&mut self, bytes: &[u8]) {
        self.pelco.push(bytes);
        while let Some(event) = self.pelco.next_event() {
            let Ok(message) = event else { continue };
            if message.address != self.opts.address {
                continue;
            }
            let command = message.command();
            self.shared.record(format!("{command:?}"));
            match self.shared.fault() {
                Fault::Silent | Fault::ErrorReply => continue,
                _ => {}
            }
            let now = Timestamp::now();
            match command {
                PelcoCommand::Stop => self.shared.motion.lock().unwrap().halt(now),
                PelcoCommand::SetPanPosition { hundredths } => {
                    let device_deg = f64::from(hundredths) / 100.0;
                    let target = normalize_deg(self.sign * device_deg);
                    let speed = self.move_speed();
                    let mut motion = self.shared.motion.lock().unwrap();
                    // A dome takes the short way round.
                    let here = motion.at(now);
                    let to = here + normalize_deg(target - here);
                    motion.retarget(now, to, speed);
                }
                PelcoCommand::PanLeft { speed } | PelcoCommand::PanRight { speed } => {
                    let device_dir = if matches!(command, PelcoCommand::PanRight { .. }) {
                        1.0
                    } else {
                        -1.0
                    };
                    let deg_s =
                        self.move_speed() * f64::from(speed) / f64::from(pelco::MAX_PAN_SPEED);
                    let mut motion = self.shared.motion.lock().unwrap();
                    if deg_s > 0.0 {
                        // Endless rotation until Stop.
                        let here = motion.at(now);
                        motion.retarget(now, here + self.sign * device_dir * 1.0e6, deg_s);
                    } else {
                        motion.halt(now);
                    }
                }
                PelcoCommand::QueryPanPosition if self.opts.position_feedback => {
                    let device_deg = self.sign * self.now_deg();
                    let mut address = self.opts.address;
                    if self.shared.fault() == Fault::WrongAddress {
                        address = address.wrapping_add(1).max(1);
                    }
                    let mut frame =
                        pelco::pan_position_response(address, pelco::deg_to_hundredths(device_deg))
                            .encode();
                    if self.shared.fault() == Fault::BadChecksum {
                        frame[pelco::FRAME_LEN - 1] = frame[pelco::FRAME_LEN - 1].wrapping_add(1);
                    }
                    self.send(&frame);
                }
                _ => {}
            }
        }
    }

    // ---- VISCA ----

    fn reply_address(&self) -> u8 {
        if self.shared.fault() == Fault::WrongAddress {
            self.visca_address % 7 + 1
        } else {
            self.visca_address
        }
    }

    fn send_reply(&mut self, mut packet: Vec<u8>) {
        if self.shared.fault() == Fault::BadChecksum && packet.len() >= 3 && packet[0] != 0x88 {
            // No checksum in VISCA: corrupt the message type instead.
            packet[1] = 0x70 | (packet[1] & 0x0F);
        }
        self.send(&packet);
    }

    fn counts_now(&self) -> i16 {
        let counts = (self.sign * self.now_deg() * self.opts.units_per_degree).round();
        counts.clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16
    }

    fn take_socket(&mut self) -> u8 {
        let socket = self.next_socket;
        self.next_socket = if socket == 1 { 2 } else { 1 };
        socket
    }

    /// Starts a move to `counts`; ACK now, Completion when it ends.
    fn start_visca_move(&mut self, counts: i32) {
        let now = Timestamp::now();
        // A new move supersedes one in flight: that one is over now.
        self.complete_in_flight(|_| true);
        let target = self.sign * f64::from(counts) / self.opts.units_per_degree;
        let ends_at = {
            let speed = self.move_speed();
            let mut motion = self.shared.motion.lock().unwrap();
            motion.retarget(now, target, speed);
            motion.ends_at()
        };
        let socket = self.take_socket();
        let a = self.reply_address();
        self.send_reply(visca::ack(a, socket).to_vec());
        let mut due = ends_at;
        if self.shared.fault() == Fault::SlowCompletion {
            due = due + Duration::from_millis(self.opts.slow_completion_ms);
        }
        self.in_flight.push((socket, due, self.tag));
    }

    /// Sends the Completions of the moves in flight that `due` picks, each
    /// tagged as its command was.
    fn complete_in_flight(&mut self, due: impl Fn(Timestamp) -> bool) {
        let (done, waiting): (Vec<_>, Vec<_>) =
            self.in_flight.iter().partition(|(_, at, _)| due(*at));
        self.in_flight = waiting;
        let tag = self.tag;
        for (socket, _, command_tag) in done {
            if self.shared.fault() == Fault::Silent {
                continue;
            }
            self.tag = command_tag;
            let a = self.reply_address();
            self.send_reply(visca::completion(a, socket).to_vec());
        }
        self.tag = tag;
    }

    fn send_due_completions(&mut self) {
        if self.in_flight.is_empty() {
            return;
        }
        let now = Timestamp::now();
        self.complete_in_flight(|at| at <= now);
    }

    fn serve_visca(&mut self, bytes: &[u8]) {
        self.visca.push(bytes);
        while let Some(item) = self.visca.next_packet() {
            let Ok(packet) = item else { continue };
            let Ok(request) = Request::parse(packet.as_bytes()) else {
                continue;
            };
            let to = match request {
                Request::AddressSet { .. } => visca::BROADCAST,
                Request::IfClear { to }
                | Request::Absolute { to, .. }
                | Request::Relative { to, .. }
                | Request::Stop { to }
                | Request::Home { to }
                | Request::PositionInquiry { to }
                | Request::Other { to } => to,
            };
            if to != visca::BROADCAST && to != self.visca_address {
                continue;
            }
            self.shared.record(format!("{request:?}"));
            let fault = self.shared.fault();
            if fault == Fault::Silent {
                continue;
            }
            let a = self.reply_address();
            if fault == Fault::ErrorReply && to != visca::BROADCAST {
                let code = self.shared.error_code.load(Ordering::Relaxed);
                self.send_reply(visca::error_reply(a, 0, code).to_vec());
                continue;
            }
            match request {
                Request::AddressSet { first } => {
                    // Upstream cameras took first..address-1; this one is last.
                    let mine = first.saturating_add(self.opts.address - 1).min(7);
                    self.visca_address = mine;
                    self.send(&visca::address_set_reply(mine + 1));
                }
                Request::IfClear { to } => {
                    self.in_flight.clear();
                    if to == visca::BROADCAST {
                        self.send(&visca::if_clear_broadcast());
                    } else {
                        self.send_reply(visca::completion(a, 0).to_vec());
                    }
                }
                Request::Absolute { pan, tilt, .. } => {
                    self.tilt = tilt;
                    self.start_visca_move(i32::from(pan));
                }
                Request::Relative { pan, tilt, .. } => {
                    self.tilt = self.tilt.saturating_add(tilt);
                    let target = i32::from(self.counts_now()) + i32::from(pan);
                    self.start_visca_move(target.clamp(i32::from(i16::MIN), i32::from(i16::MAX)));
                }
                Request::Home { .. } => {
                    self.tilt = 0;
                    self.start_visca_move(0);
                }
                Request::Stop { .. } => {
                    self.shared.motion.lock().unwrap().halt(Timestamp::now());
                    self.complete_in_flight(|_| true);
                    let socket = self.take_socket();
                    self.send_reply(visca::ack(a, socket).to_vec());
                    self.send_reply(visca::completion(a, socket).to_vec());
                }
                Request::PositionInquiry { .. } => {
                    let pan = self.counts_now();
                    self.send_reply(visca::position_reply(a, pan, self.tilt).to_vec());
                }
                Request::Other { .. } => {
                    self.send_reply(visca::error_reply(a, 0, 0x02).to_vec());
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Read, Write};

    #[test]
    fn motion_ramps_at_speed_and_stops_at_target() {
        let t0 = Timestamp(Duration::from_secs(100));
        let m = Motion {
            from: 0.0,
            to: 10.0,
            start: t0,
            speed_deg_s: 20.0,
        };
        assert_eq!(m.at(t0), 0.0);
        assert!((m.at(t0 + Duration::from_millis(250)) - 5.0).abs() < 1e-9);
        assert_eq!(m.at(t0 + Duration::from_secs(2)), 10.0);
        assert_eq!(m.ends_at(), t0 + Duration::from_millis(500));
        let back = Motion {
            from: 10.0,
            to: -10.0,
            start: t0,
            speed_deg_s: 40.0,
        };
        assert!((back.at(t0 + Duration::from_millis(100)) - 6.0).abs() < 1e-9);
        // Before the start (a frame stamped earlier) it is at the start.
        assert_eq!(back.at(Timestamp(Duration::from_secs(99))), 10.0);
    }

    #[test]
    fn halt_freezes_mid_move() {
        let t0 = Timestamp(Duration::from_secs(1));
        let mut m = Motion {
            from: 0.0,
            to: 90.0,
            start: t0,
            speed_deg_s: 10.0,
        };
        m.halt(t0 + Duration::from_secs(2));
        assert!((m.at(t0 + Duration::from_secs(5)) - 20.0).abs() < 1e-9);
    }

    #[test]
    fn faults_parse_and_print() {
        for f in Fault::ALL {
            assert_eq!(f.as_str().parse::<Fault>(), Ok(f));
            assert_eq!(Fault::from_u8(f.to_u8()), f);
        }
        assert!("loud".parse::<Fault>().unwrap_err().contains("silent"));
    }

    #[test]
    fn sim_wires_parse_and_print() {
        for text in [
            "pelco-d",
            "visca",
            "visca-ip",
            "visca-tcp",
            "visca-udp",
            "pelco-d-tcp",
        ] {
            let wire: SimWire = text.parse().unwrap();
            assert_eq!(wire.to_string(), text);
        }
        assert_eq!(
            "visca-ip".parse::<SimWire>().unwrap().protocol(),
            Protocol::Visca
        );
        assert_eq!(
            "pelco-d-tcp".parse::<SimWire>().unwrap().protocol(),
            Protocol::PelcoD
        );
        let e = "morse".parse::<SimWire>().unwrap_err();
        assert!(e.contains("visca-ip") && e.contains("pelco-d"), "{e}");
        assert_eq!(
            SimWire::Net(Scheme::ViscaIp).default_listen(),
            Some("127.0.0.2:52381".parse().unwrap())
        );
        assert_eq!(SimWire::Pty(Protocol::Visca).default_listen(), None);
    }

    #[test]
    fn network_units_serve_loopback_only() {
        let e = SimPtz::serve_net(
            SimPtzOptions::default(),
            Scheme::ViscaTcp,
            "0.0.0.0:0".parse().unwrap(),
        )
        .unwrap_err();
        assert!(e.to_string().contains("loopback"), "{e}");
    }

    #[test]
    fn spawn_rejects_bad_options() {
        assert!(
            SimPtz::spawn(SimPtzOptions {
                speed_deg_s: 0.0,
                ..Default::default()
            })
            .is_err()
        );
        let visca = SimPtzOptions {
            protocol: Protocol::Visca,
            address: 8,
            ..Default::default()
        };
        assert!(SimPtz::spawn(visca).is_err());
    }

    #[test]
    fn pelco_sim_answers_a_query_over_the_pty() {
        let sim = SimPtz::spawn(SimPtzOptions {
            start_deg: -5.0,
            ..Default::default()
        })
        .unwrap();
        let mut port = serialport::new(sim.tty_path().to_string_lossy(), 9600)
            .timeout(Duration::from_millis(500))
            .open_native()
            .unwrap();
        port.write_all(&pelco::query_pan_position(1).encode())
            .unwrap();
        let mut reply = [0u8; 7];
        port.read_exact(&mut reply).unwrap();
        assert_eq!(reply, pelco::pan_position_response(1, 35500).encode());
        assert_eq!(sim.commands_received(), 1);
        assert_eq!(sim.command_log(), vec!["QueryPanPosition".to_string()]);
    }

    #[test]
    fn serves_an_existing_tty() {
        // The pair's master stands for QEMU's side of a guest UART; the
        // simulator serves the slave, as it would the host pty of ttyS1.
        let (mut guest, host) = TTYPort::pair().unwrap();
        let sim = SimPtz::serve_tty(
            SimPtzOptions {
                start_deg: 10.0,
                ..Default::default()
            },
            Path::new(host.name().as_deref().unwrap()),
        )
        .unwrap();
        guest.set_timeout(Duration::from_millis(500)).unwrap();
        guest
            .write_all(&pelco::query_pan_position(1).encode())
            .unwrap();
        let mut reply = [0u8; 7];
        guest.read_exact(&mut reply).unwrap();
        assert_eq!(reply, pelco::pan_position_response(1, 1000).encode());
        assert_eq!(sim.tty_path(), Path::new(host.name().as_deref().unwrap()));
        assert!(
            SimPtz::serve_tty(SimPtzOptions::default(), Path::new("/nonexistent/tty")).is_err()
        );
    }
}
