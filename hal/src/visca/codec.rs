//! The VISCA wire format, pure: command packets to bytes, reply packets from
//! bytes, and a stream decoder that resynchronises.
//!
//! Facts from Sony's VISCA technical manuals (EVI-D70, EVI-D80/D90,
//! EVI-D100): a packet is a header byte, a message, and the terminator
//! `FF`, 16 bytes at most. The controller's header is `8x` (x = camera
//! address 1..=7, 8 = broadcast); a camera's reply header is `(8+x)0`, so
//! camera 1 answers `90`. Replies: ACK `z0 4y FF`, Completion `z0 5y FF`
//! (y = socket), error `z0 6y ee FF` with codes 01 message length, 02
//! syntax, 03 command buffer full, 04 command cancelled, 05 no socket, 41
//! command not executable. Broadcasts: IF_Clear `88 01 00 01 FF` (echoed),
//! Address Set `88 30 01 FF` (each camera takes the number and passes it on
//! incremented, so the controller gets back `88 30 0n FF`, n = cameras + 1).
//! Pan-tilt: absolute `8x 01 06 02 VV WW 0Y 0Y 0Y 0Y 0Z 0Z 0Z 0Z FF`,
//! relative `8x 01 06 03 ...`, stop `8x 01 06 01 VV WW 03 03 FF`, home
//! `8x 01 06 04 FF`, position inquiry `8x 09 06 12 FF` answered
//! `z0 50 0p 0p 0p 0p 0t 0t 0t 0t FF`. Positions are signed 16-bit values
//! sent one nibble per byte, most significant first.

/// VISCA's packet terminator: ends every packet.
pub const TERMINATOR: u8 = 0xFF;
/// Longest packet, header and terminator included.
pub const MAX_PACKET_LEN: usize = 16;
/// Pan speed codes run 0x01 (slowest) to 0x18 (fastest).
pub const MAX_PAN_SPEED: u8 = 0x18;
/// Tilt speed codes run 0x01 to 0x14 (0x17 on some models).
pub const MAX_TILT_SPEED: u8 = 0x14;
/// The address byte x = 8 in a header is a broadcast.
pub const BROADCAST: u8 = 8;

/// IF_Clear, broadcast: clears every camera's command buffers.
pub fn if_clear_broadcast() -> [u8; 5] {
    [0x88, 0x01, 0x00, 0x01, TERMINATOR]
}

/// Address Set, broadcast: the first camera on the chain becomes 1.
pub fn address_set_broadcast() -> [u8; 4] {
    [0x88, 0x30, 0x01, TERMINATOR]
}

fn command_header(address: u8) -> u8 {
    0x80 | (address & 0x0F)
}

/// A signed 16-bit position as four nibble bytes, most significant first.
pub fn position_nibbles(value: i16) -> [u8; 4] {
    let v = value as u16;
    [
        (v >> 12) as u8 & 0x0F,
        (v >> 8) as u8 & 0x0F,
        (v >> 4) as u8 & 0x0F,
        v as u8 & 0x0F,
    ]
}

/// The inverse of [`position_nibbles`]; `None` if a byte has its high nibble
/// set, which no valid packet has.
pub fn nibbles_position(bytes: &[u8]) -> Option<i16> {
    if bytes.len() != 4 || bytes.iter().any(|b| b & 0xF0 != 0) {
        return None;
    }
    let v = bytes.iter().fold(0u16, |acc, &b| (acc << 4) | u16::from(b));
    Some(v as i16)
}

fn pan_tilt_position(
    address: u8,
    opcode: u8,
    pan_speed: u8,
    tilt_speed: u8,
    pan: i16,
    tilt: i16,
) -> [u8; 15] {
    let mut p = [0u8; 15];
    p[..6].copy_from_slice(&[
        command_header(address),
        0x01,
        0x06,
        opcode,
        pan_speed.clamp(1, MAX_PAN_SPEED),
        tilt_speed.clamp(1, MAX_TILT_SPEED),
    ]);
    p[6..10].copy_from_slice(&position_nibbles(pan));
    p[10..14].copy_from_slice(&position_nibbles(tilt));
    p[14] = TERMINATOR;
    p
}

/// Pan-tilt drive, absolute position; speeds are clamped to their ranges.
pub fn pan_tilt_absolute(
    address: u8,
    pan_speed: u8,
    tilt_speed: u8,
    pan: i16,
    tilt: i16,
) -> [u8; 15] {
    pan_tilt_position(address, 0x02, pan_speed, tilt_speed, pan, tilt)
}

/// Pan-tilt drive, relative position.
pub fn pan_tilt_relative(
    address: u8,
    pan_speed: u8,
    tilt_speed: u8,
    pan: i16,
    tilt: i16,
) -> [u8; 15] {
    pan_tilt_position(address, 0x03, pan_speed, tilt_speed, pan, tilt)
}

/// Pan-tilt drive, stop.
pub fn pan_tilt_stop(address: u8, pan_speed: u8, tilt_speed: u8) -> [u8; 9] {
    [
        command_header(address),
        0x01,
        0x06,
        0x01,
        pan_speed.clamp(1, MAX_PAN_SPEED),
        tilt_speed.clamp(1, MAX_TILT_SPEED),
        0x03,
        0x03,
        TERMINATOR,
    ]
}

/// Pan-tilt drive, home.
pub fn pan_tilt_home(address: u8) -> [u8; 5] {
    [command_header(address), 0x01, 0x06, 0x04, TERMINATOR]
}

/// Pan-tilt position inquiry.
pub fn pan_tilt_position_inquiry(address: u8) -> [u8; 5] {
    [command_header(address), 0x09, 0x06, 0x12, TERMINATOR]
}

fn reply_header(address: u8) -> u8 {
    0x80 | ((address & 0x07) << 4)
}

/// A camera's ACK for a command put in `socket`.
pub fn ack(address: u8, socket: u8) -> [u8; 3] {
    [reply_header(address), 0x40 | (socket & 0x0F), TERMINATOR]
}

/// A camera's Completion for the command in `socket`.
pub fn completion(address: u8, socket: u8) -> [u8; 3] {
    [reply_header(address), 0x50 | (socket & 0x0F), TERMINATOR]
}

/// A camera's error reply.
pub fn error_reply(address: u8, socket: u8, code: u8) -> [u8; 4] {
    [
        reply_header(address),
        0x60 | (socket & 0x0F),
        code,
        TERMINATOR,
    ]
}

/// A camera's answer to [`pan_tilt_position_inquiry`].
pub fn position_reply(address: u8, pan: i16, tilt: i16) -> [u8; 11] {
    let mut p = [0u8; 11];
    p[0] = reply_header(address);
    p[1] = 0x50;
    p[2..6].copy_from_slice(&position_nibbles(pan));
    p[6..10].copy_from_slice(&position_nibbles(tilt));
    p[10] = TERMINATOR;
    p
}

/// The last camera's answer to Address Set: `next` is the cameras + 1.
pub fn address_set_reply(next: u8) -> [u8; 4] {
    [0x88, 0x30, next & 0x0F, TERMINATOR]
}

/// A VISCA error code, from an error reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorCode {
    /// 01: the packet was too long or cut short.
    MessageLength,
    /// 02: a command the camera does not know.
    Syntax,
    /// 03: both command sockets are busy.
    CommandBufferFull,
    /// 04: the command was cancelled by a Cancel command.
    CommandCancelled,
    /// 05: a Cancel named a socket with no command in it.
    NoSocket,
    /// 41: the camera cannot run the command in its present state.
    CommandNotExecutable,
    /// A code not in the manuals, kept as received.
    Unknown(u8),
}

impl ErrorCode {
    /// The code byte `ee` of an error reply `z0 6y ee FF`.
    pub fn from_byte(code: u8) -> ErrorCode {
        match code {
            0x01 => ErrorCode::MessageLength,
            0x02 => ErrorCode::Syntax,
            0x03 => ErrorCode::CommandBufferFull,
            0x04 => ErrorCode::CommandCancelled,
            0x05 => ErrorCode::NoSocket,
            0x41 => ErrorCode::CommandNotExecutable,
            other => ErrorCode::Unknown(other),
        }
    }

    /// The inverse of [`ErrorCode::from_byte`].
    pub fn byte(self) -> u8 {
        match self {
            ErrorCode::MessageLength => 0x01,
            ErrorCode::Syntax => 0x02,
            ErrorCode::CommandBufferFull => 0x03,
            ErrorCode::CommandCancelled => 0x04,
            ErrorCode::NoSocket => 0x05,
            ErrorCode::CommandNotExecutable => 0x41,
            ErrorCode::Unknown(b) => b,
        }
    }

    /// What the code means, and what to do about it.
    pub fn describe(self) -> String {
        match self {
            ErrorCode::MessageLength => "message length error (01): the packet was too long or cut short".into(),
            ErrorCode::Syntax => "syntax error (02): the camera does not know this command".into(),
            ErrorCode::CommandBufferFull => {
                "command buffer full (03): the camera is still busy with earlier commands; retry later".into()
            }
            ErrorCode::CommandCancelled => "command cancelled (04)".into(),
            ErrorCode::NoSocket => "no socket (05): the command to cancel is not running".into(),
            ErrorCode::CommandNotExecutable => {
                "command not executable (41): the camera cannot do it now (out of range, or in a mode that forbids it)".into()
            }
            ErrorCode::Unknown(b) => format!("unknown error code {b:#04x}"),
        }
    }
}

/// A decoded reply from a camera to the controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reply {
    /// `z0 4y FF`: the command was accepted into socket y and has started.
    Ack {
        /// Camera address, 1..=7.
        from: u8,
        /// Command socket, 1 or 2.
        socket: u8,
    },
    /// Completion of a command; `socket` 0 for inquiry answers.
    Completion {
        /// Camera address, 1..=7.
        from: u8,
        /// Command socket; 0 for an inquiry.
        socket: u8,
    },
    /// The answer to a pan-tilt position inquiry.
    Position {
        /// Camera address, 1..=7.
        from: u8,
        /// Pan in the camera's position counts (model-specific counts a degree).
        pan: i16,
        /// Tilt in the camera's position counts.
        tilt: i16,
    },
    /// Some other inquiry answer (payload ignored).
    InquiryReply {
        /// Camera address, 1..=7.
        from: u8,
        /// Packet length in bytes, terminator included.
        len: usize,
    },
    /// `z0 6y ee FF`: the command in socket y failed.
    Error {
        /// Camera address, 1..=7.
        from: u8,
        /// Command socket; 0 when the command never got one.
        socket: u8,
        /// Why it failed.
        code: ErrorCode,
    },
    /// `88 30 0n FF`: Address Set came back; `next` = cameras + 1.
    AddressSet {
        /// The address the next camera on the chain would have taken.
        next: u8,
    },
    /// `88 01 00 01 FF`: IF_Clear came back.
    IfClear,
}

/// Why a packet is not a valid reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PacketError {
    /// Bytes outside a packet (before a header byte) were dropped.
    Garbage {
        /// Number of bytes dropped.
        skipped: usize,
    },
    /// A packet longer than 16 bytes, or cut off by a new header.
    BadLength {
        /// Fragment length, bytes (17: longer than any packet).
        len: usize,
    },
    /// Results the caller did not take in time were dropped, oldest first,
    /// to keep the decoder's queue bounded.
    Overflow {
        /// Number of results (packets or faults) dropped.
        dropped: usize,
    },
    /// A well-framed packet that is not a reply this decoder knows.
    Unrecognised {
        /// First byte.
        header: u8,
        /// Second byte: reply type and socket, or 01 (command) / 09 (inquiry).
        kind: u8,
        /// Packet length in bytes, terminator included.
        len: usize,
    },
}

impl std::fmt::Display for PacketError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PacketError::Garbage { skipped } => {
                write!(f, "{skipped} stray byte(s) outside a packet")
            }
            PacketError::BadLength { len } => {
                write!(f, "a {len}-byte fragment that is not a whole packet")
            }
            PacketError::Overflow { dropped } => {
                write!(
                    f,
                    "{dropped} decoded result(s) dropped: replies came faster than they were read"
                )
            }
            PacketError::Unrecognised { header, kind, len } => {
                write!(
                    f,
                    "an unrecognised {len}-byte packet {header:02X} {kind:02X} ..."
                )
            }
        }
    }
}

impl std::error::Error for PacketError {}

impl Reply {
    /// Parses one whole packet, terminator included.
    pub fn parse(packet: &[u8]) -> Result<Reply, PacketError> {
        let len = packet.len();
        let unrecognised = || PacketError::Unrecognised {
            header: packet.first().copied().unwrap_or(0),
            kind: packet.get(1).copied().unwrap_or(0),
            len,
        };
        if !(3..=MAX_PACKET_LEN).contains(&len) || packet[len - 1] != TERMINATOR {
            return Err(PacketError::BadLength { len });
        }
        let header = packet[0];
        if header == 0x88 {
            return match packet {
                [0x88, 0x30, n, TERMINATOR] if *n <= 0x0F => Ok(Reply::AddressSet { next: *n }),
                [0x88, 0x01, 0x00, 0x01, TERMINATOR] => Ok(Reply::IfClear),
                _ => Err(unrecognised()),
            };
        }
        // Reply headers are 1xxx 0000: sender in bits 4..=6, receiver 0.
        if header & 0x8F != 0x80 || header == 0x80 {
            return Err(unrecognised());
        }
        let from = (header >> 4) & 0x07;
        let kind = packet[1];
        let socket = kind & 0x0F;
        match (kind & 0xF0, len) {
            (0x40, 3) => Ok(Reply::Ack { from, socket }),
            (0x50, 3) => Ok(Reply::Completion { from, socket }),
            (0x50, 11) if socket == 0 => {
                match (
                    nibbles_position(&packet[2..6]),
                    nibbles_position(&packet[6..10]),
                ) {
                    (Some(pan), Some(tilt)) => Ok(Reply::Position { from, pan, tilt }),
                    _ => Err(unrecognised()),
                }
            }
            (0x50, _) if socket == 0 => Ok(Reply::InquiryReply { from, len }),
            (0x60, 4) => Ok(Reply::Error {
                from,
                socket,
                code: ErrorCode::from_byte(packet[2]),
            }),
            _ => Err(unrecognised()),
        }
    }
}

/// A decoded command from the controller to a camera (what a simulated
/// camera needs to understand).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Request {
    /// `8x 01 00 01 FF`: clear the command buffers.
    IfClear {
        /// Camera address 1..=7, or [`BROADCAST`].
        to: u8,
    },
    /// `88 30 0n FF`: number the cameras on the chain.
    AddressSet {
        /// The address the receiving camera takes, 1 from the controller.
        first: u8,
    },
    /// `8x 01 06 02 ...`: drive to an absolute position.
    Absolute {
        /// Camera address 1..=7, or [`BROADCAST`].
        to: u8,
        /// Speed code as sent, not clamped (valid 0x01..=[`MAX_PAN_SPEED`]).
        pan_speed: u8,
        /// Speed code as sent, not clamped (valid 0x01..=[`MAX_TILT_SPEED`]).
        tilt_speed: u8,
        /// Target pan in the camera's position counts.
        pan: i16,
        /// Target tilt in the camera's position counts.
        tilt: i16,
    },
    /// `8x 01 06 03 ...`: drive by an offset from where the camera is.
    Relative {
        /// Camera address 1..=7, or [`BROADCAST`].
        to: u8,
        /// Speed code as sent, not clamped (valid 0x01..=[`MAX_PAN_SPEED`]).
        pan_speed: u8,
        /// Speed code as sent, not clamped (valid 0x01..=[`MAX_TILT_SPEED`]).
        tilt_speed: u8,
        /// Pan offset in position counts, signed.
        pan: i16,
        /// Tilt offset in position counts, signed.
        tilt: i16,
    },
    /// `8x 01 06 01 VV WW 03 03 FF`: stop pan and tilt.
    Stop {
        /// Camera address 1..=7, or [`BROADCAST`].
        to: u8,
    },
    /// `8x 01 06 04 FF`: drive to the home position (pan 0, tilt 0).
    Home {
        /// Camera address 1..=7, or [`BROADCAST`].
        to: u8,
    },
    /// `8x 09 06 12 FF`: ask for the pan-tilt position.
    PositionInquiry {
        /// Camera address 1..=7, or [`BROADCAST`].
        to: u8,
    },
    /// Well framed but unknown here: a camera answers a syntax error.
    Other {
        /// Camera address 1..=7, or [`BROADCAST`].
        to: u8,
    },
}

impl Request {
    /// Parses one whole packet from the controller.
    pub fn parse(packet: &[u8]) -> Result<Request, PacketError> {
        let len = packet.len();
        if !(3..=MAX_PACKET_LEN).contains(&len) || packet[len - 1] != TERMINATOR {
            return Err(PacketError::BadLength { len });
        }
        let header = packet[0];
        if header & 0xF0 != 0x80 || header & 0x0F == 0 || header & 0x0F > BROADCAST {
            return Err(PacketError::Unrecognised {
                header,
                kind: packet[1],
                len,
            });
        }
        let to = header & 0x0F;
        let position = |p: &[u8]| nibbles_position(&p[6..10]).zip(nibbles_position(&p[10..14]));
        Ok(match &packet[1..] {
            [0x01, 0x00, 0x01, TERMINATOR] => Request::IfClear { to },
            [0x30, n, TERMINATOR] if to == BROADCAST => Request::AddressSet { first: *n },
            [0x01, 0x06, 0x01, _, _, 0x03, 0x03, TERMINATOR] => Request::Stop { to },
            [0x01, 0x06, 0x04, TERMINATOR] => Request::Home { to },
            [0x09, 0x06, 0x12, TERMINATOR] => Request::PositionInquiry { to },
            [0x01, 0x06, op @ (0x02 | 0x03), vv, ww, ..] if len == 15 => match position(packet) {
                Some((pan, tilt)) if *op == 0x02 => Request::Absolute {
                    to,
                    pan_speed: *vv,
                    tilt_speed: *ww,
                    pan,
                    tilt,
                },
                Some((pan, tilt)) => Request::Relative {
                    to,
                    pan_speed: *vv,
                    tilt_speed: *ww,
                    pan,
                    tilt,
                },
                None => Request::Other { to },
            },
            _ => Request::Other { to },
        })
    }
}

/// A complete packet as cut from the stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Packet {
    bytes: [u8; MAX_PACKET_LEN],
    len: usize,
}

impl Packet {
    /// A packet begun by its header byte.
    fn starting(header: u8) -> Packet {
        let mut bytes = [0; MAX_PACKET_LEN];
        bytes[0] = header;
        Packet { bytes, len: 1 }
    }

    /// The packet's bytes, header to terminator.
    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes[..self.len]
    }
}

/// Cuts a byte stream into packets: a packet starts at a byte with the high
/// bit set and ends at `FF`. A new header before the terminator, a packet
/// past 16 bytes, or bytes outside a packet are reported and dropped; a
/// packet too long is one fault, its tail up to the terminator is skipped
/// with it. (Payload bytes are below 0x80 in every packet this crate speaks, so a
/// high byte mid-packet means the packet was cut short.)
#[derive(Debug, Default, Clone)]
pub struct Decoder {
    current: Option<Packet>,
    garbage: usize,
    /// In the tail of a packet already reported too long: bytes up to its
    /// terminator (or the next header) belong to that fault, not to garbage.
    skipping_overlong: bool,
    ready: std::collections::VecDeque<Result<Packet, PacketError>>,
    /// Results dropped since the caller last took one, reported first.
    dropped_overflow: usize,
}

/// Most decoded items held before the oldest are dropped.
const MAX_READY: usize = 64;

impl Decoder {
    /// An empty decoder.
    pub fn new() -> Self {
        Decoder::default()
    }

    /// Feeds received bytes; take the results with [`Decoder::next_packet`] or
    /// [`Decoder::next_reply`]. Past 64 waiting results, the oldest are dropped
    /// and reported as [`PacketError::Overflow`] by the next call.
    pub fn push(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.push_byte(b);
        }
    }

    fn emit(&mut self, item: Result<Packet, PacketError>) {
        if self.ready.len() >= MAX_READY {
            self.ready.pop_front();
            self.dropped_overflow += 1;
        }
        self.ready.push_back(item);
    }

    fn flush_garbage(&mut self) {
        if self.garbage > 0 {
            let skipped = std::mem::take(&mut self.garbage);
            self.emit(Err(PacketError::Garbage { skipped }));
        }
    }

    fn push_byte(&mut self, b: u8) {
        if self.skipping_overlong {
            if b & 0x80 == 0 {
                return;
            }
            self.skipping_overlong = false;
            if b == TERMINATOR {
                return;
            }
        }
        match (&mut self.current, b) {
            (None, TERMINATOR) => self.garbage += 1,
            (None, b) if b & 0x80 == 0 => self.garbage += 1,
            (None, b) => {
                self.flush_garbage();
                self.current = Some(Packet::starting(b));
            }
            (Some(p), TERMINATOR) => {
                if p.len < MAX_PACKET_LEN {
                    p.bytes[p.len] = b;
                    p.len += 1;
                    let packet = *p;
                    self.current = None;
                    self.emit(Ok(packet));
                } else {
                    self.current = None;
                    self.emit(Err(PacketError::BadLength {
                        len: MAX_PACKET_LEN + 1,
                    }));
                }
            }
            (Some(p), b) if b & 0x80 != 0 => {
                // A new header: the packet so far was cut short.
                let len = p.len;
                self.emit(Err(PacketError::BadLength { len }));
                self.current = Some(Packet::starting(b));
            }
            (Some(p), b) => {
                if p.len < MAX_PACKET_LEN - 1 {
                    p.bytes[p.len] = b;
                    p.len += 1;
                } else {
                    // No room left for the terminator: too long.
                    self.current = None;
                    self.skipping_overlong = true;
                    self.emit(Err(PacketError::BadLength {
                        len: MAX_PACKET_LEN + 1,
                    }));
                }
            }
        }
    }

    /// The next packet or framing error, `None` when more bytes are needed.
    pub fn next_packet(&mut self) -> Option<Result<Packet, PacketError>> {
        if self.dropped_overflow > 0 {
            let dropped = std::mem::take(&mut self.dropped_overflow);
            return Some(Err(PacketError::Overflow { dropped }));
        }
        if self.ready.is_empty() {
            self.flush_garbage();
        }
        self.ready.pop_front()
    }

    /// The next reply, parsed.
    pub fn next_reply(&mut self) -> Option<Result<Reply, PacketError>> {
        self.next_packet()
            .map(|r| r.and_then(|p| Reply::parse(p.as_bytes())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    // Byte strings as printed in Sony's VISCA command lists.
    #[test]
    fn broadcasts_match_documented_bytes() {
        assert_eq!(if_clear_broadcast(), [0x88, 0x01, 0x00, 0x01, 0xFF]);
        assert_eq!(address_set_broadcast(), [0x88, 0x30, 0x01, 0xFF]);
        assert_eq!(
            Reply::parse(&[0x88, 0x30, 0x02, 0xFF]),
            Ok(Reply::AddressSet { next: 2 })
        );
        assert_eq!(
            Reply::parse(&[0x88, 0x01, 0x00, 0x01, 0xFF]),
            Ok(Reply::IfClear)
        );
    }

    #[test]
    fn pan_tilt_commands_match_documented_bytes() {
        assert_eq!(pan_tilt_home(1), [0x81, 0x01, 0x06, 0x04, 0xFF]);
        assert_eq!(pan_tilt_position_inquiry(1), [0x81, 0x09, 0x06, 0x12, 0xFF]);
        assert_eq!(
            pan_tilt_stop(1, 0x18, 0x14),
            [0x81, 0x01, 0x06, 0x01, 0x18, 0x14, 0x03, 0x03, 0xFF]
        );
        // EVI-D70: pan F725h is the left end (-170 deg), tilt 0.
        assert_eq!(
            pan_tilt_absolute(1, 0x18, 0x14, 0xF725u16 as i16, 0),
            [
                0x81, 0x01, 0x06, 0x02, 0x18, 0x14, 0x0F, 0x07, 0x02, 0x05, 0x00, 0x00, 0x00, 0x00,
                0xFF
            ]
        );
        // Right end 08DBh, tilt up 04B0h, camera 2, speeds clamped.
        assert_eq!(
            pan_tilt_relative(2, 0x30, 0x00, 0x08DB, 0x04B0),
            [
                0x82, 0x01, 0x06, 0x03, 0x18, 0x01, 0x00, 0x08, 0x0D, 0x0B, 0x00, 0x04, 0x0B, 0x00,
                0xFF
            ]
        );
    }

    #[test]
    fn replies_match_documented_bytes() {
        assert_eq!(ack(1, 1), [0x90, 0x41, 0xFF]);
        assert_eq!(completion(1, 2), [0x90, 0x52, 0xFF]);
        assert_eq!(error_reply(1, 0, 0x02), [0x90, 0x60, 0x02, 0xFF]);
        assert_eq!(ack(7, 1), [0xF0, 0x41, 0xFF]);
        assert_eq!(
            Reply::parse(&[0x90, 0x41, 0xFF]),
            Ok(Reply::Ack { from: 1, socket: 1 })
        );
        assert_eq!(
            Reply::parse(&[0xA0, 0x52, 0xFF]),
            Ok(Reply::Completion { from: 2, socket: 2 })
        );
        assert_eq!(
            Reply::parse(&[
                0x90, 0x50, 0x0F, 0x07, 0x02, 0x05, 0x00, 0x04, 0x0B, 0x00, 0xFF
            ]),
            Ok(Reply::Position {
                from: 1,
                pan: -2267,
                tilt: 0x04B0
            })
        );
        assert_eq!(
            position_reply(1, -2267, 0x04B0),
            [
                0x90, 0x50, 0x0F, 0x07, 0x02, 0x05, 0x00, 0x04, 0x0B, 0x00, 0xFF
            ]
        );
    }

    #[test]
    fn error_codes_decode() {
        let cases = [
            (0x01, ErrorCode::MessageLength, "message length"),
            (0x02, ErrorCode::Syntax, "syntax"),
            (0x03, ErrorCode::CommandBufferFull, "buffer full"),
            (0x04, ErrorCode::CommandCancelled, "cancelled"),
            (0x05, ErrorCode::NoSocket, "no socket"),
            (0x41, ErrorCode::CommandNotExecutable, "not executable"),
        ];
        for (byte, code, words) in cases {
            assert_eq!(
                Reply::parse(&[0x90, 0x61, byte, 0xFF]),
                Ok(Reply::Error {
                    from: 1,
                    socket: 1,
                    code
                })
            );
            assert_eq!(code.byte(), byte);
            assert!(code.describe().contains(words), "{}", code.describe());
        }
        assert_eq!(ErrorCode::from_byte(0x7E), ErrorCode::Unknown(0x7E));
    }

    #[test]
    fn requests_parse() {
        assert_eq!(
            Request::parse(&if_clear_broadcast()),
            Ok(Request::IfClear { to: 8 })
        );
        assert_eq!(
            Request::parse(&address_set_broadcast()),
            Ok(Request::AddressSet { first: 1 })
        );
        assert_eq!(
            Request::parse(&pan_tilt_home(3)),
            Ok(Request::Home { to: 3 })
        );
        assert_eq!(
            Request::parse(&pan_tilt_stop(3, 5, 5)),
            Ok(Request::Stop { to: 3 })
        );
        assert_eq!(
            Request::parse(&pan_tilt_position_inquiry(2)),
            Ok(Request::PositionInquiry { to: 2 })
        );
        assert_eq!(
            Request::parse(&pan_tilt_absolute(1, 0x10, 0x10, -100, 25)),
            Ok(Request::Absolute {
                to: 1,
                pan_speed: 0x10,
                tilt_speed: 0x10,
                pan: -100,
                tilt: 25
            })
        );
        assert_eq!(
            Request::parse(&pan_tilt_relative(1, 0x10, 0x10, 300, -2)),
            Ok(Request::Relative {
                to: 1,
                pan_speed: 0x10,
                tilt_speed: 0x10,
                pan: 300,
                tilt: -2
            })
        );
        // Zoom tele (81 01 04 07 02 FF) is not ours: Other.
        assert_eq!(
            Request::parse(&[0x81, 0x01, 0x04, 0x07, 0x02, 0xFF]),
            Ok(Request::Other { to: 1 })
        );
        assert!(Request::parse(&[0x90, 0x41, 0xFF]).is_err());
    }

    #[test]
    fn decoder_skips_garbage_cut_packets_and_overlong_ones() {
        let mut d = Decoder::new();
        d.push(&[0x13, 0x37, 0xFF]); // outside any packet
        d.push(&[0x9A, 0x00, 0x42]); // cut short by the next header
        d.push(&ack(1, 1));
        d.push(&[0x90, 0x71, 0xFF]); // well framed, unknown kind
        d.push(&[0x90; 1]);
        d.push(&[0x01; 20]); // too long
        d.push(&completion(1, 1));
        let got: Vec<_> = std::iter::from_fn(|| d.next_reply()).collect();
        assert_eq!(
            got,
            vec![
                Err(PacketError::Garbage { skipped: 3 }),
                Err(PacketError::BadLength { len: 3 }),
                Ok(Reply::Ack { from: 1, socket: 1 }),
                Err(PacketError::Unrecognised {
                    header: 0x90,
                    kind: 0x71,
                    len: 3
                }),
                Err(PacketError::BadLength { len: 17 }),
                Ok(Reply::Completion { from: 1, socket: 1 }),
            ]
        );
    }

    #[test]
    fn an_overlong_packet_is_one_fault_up_to_its_terminator() {
        let mut d = Decoder::new();
        let mut overlong = vec![0x90];
        overlong.extend_from_slice(&[0x01; 30]);
        overlong.push(TERMINATOR);
        d.push(&overlong);
        d.push(&ack(1, 2));
        // Garbage after the overlong packet's terminator is garbage again.
        d.push(&[0x05, 0x06]);
        d.push(&completion(1, 2));
        let got: Vec<_> = std::iter::from_fn(|| d.next_reply()).collect();
        assert_eq!(
            got,
            vec![
                Err(PacketError::BadLength { len: 17 }),
                Ok(Reply::Ack { from: 1, socket: 2 }),
                Err(PacketError::Garbage { skipped: 2 }),
                Ok(Reply::Completion { from: 1, socket: 2 }),
            ]
        );
    }

    #[test]
    fn results_dropped_past_the_queue_bound_are_reported() {
        let mut d = Decoder::new();
        for socket in 0..(MAX_READY + 10) {
            d.push(&ack(1, (socket % 16) as u8));
        }
        assert_eq!(
            d.next_reply(),
            Some(Err(PacketError::Overflow { dropped: 10 }))
        );
        // Then the newest 64, oldest of them first, and nothing else.
        let kept: Vec<_> = std::iter::from_fn(|| d.next_reply()).collect();
        assert_eq!(kept.len(), MAX_READY);
        assert_eq!(
            kept[0],
            Ok(Reply::Ack {
                from: 1,
                socket: 10
            })
        );
        assert!(kept.iter().all(|r| r.is_ok()));
        // The count is reported once.
        d.push(&ack(1, 1));
        assert_eq!(d.next_reply(), Some(Ok(Reply::Ack { from: 1, socket: 1 })));
    }

    #[test]
    fn decoder_waits_for_the_terminator() {
        let mut d = Decoder::new();
        let p = position_reply(1, 5, 6);
        d.push(&p[..5]);
        assert_eq!(d.next_reply(), None);
        d.push(&p[5..]);
        assert_eq!(
            d.next_reply(),
            Some(Ok(Reply::Position {
                from: 1,
                pan: 5,
                tilt: 6
            }))
        );
        assert_eq!(d.next_reply(), None);
    }

    proptest! {
        #[test]
        fn nibbles_round_trip(v: i16) {
            prop_assert_eq!(nibbles_position(&position_nibbles(v)), Some(v));
        }

        #[test]
        fn replies_round_trip(address in 1u8..=7, socket in 0u8..=15, code in 0u8..0x80, pan: i16, tilt: i16) {
            let mut d = Decoder::new();
            d.push(&ack(address, socket));
            d.push(&error_reply(address, socket, code));
            d.push(&position_reply(address, pan, tilt));
            prop_assert_eq!(d.next_reply(), Some(Ok(Reply::Ack { from: address, socket })));
            prop_assert_eq!(d.next_reply(), Some(Ok(Reply::Error { from: address, socket, code: ErrorCode::from_byte(code) })));
            prop_assert_eq!(d.next_reply(), Some(Ok(Reply::Position { from: address, pan, tilt })));
            prop_assert_eq!(d.next_reply(), None);
        }

        #[test]
        fn requests_round_trip(address in 1u8..=7, vv in 1u8..=0x18, ww in 1u8..=0x14, pan: i16, tilt: i16) {
            prop_assert_eq!(
                Request::parse(&pan_tilt_absolute(address, vv, ww, pan, tilt)),
                Ok(Request::Absolute { to: address, pan_speed: vv, tilt_speed: ww, pan, tilt })
            );
        }

        #[test]
        fn decoder_never_panics_and_recovers(garbage in proptest::collection::vec(any::<u8>(), 0..200)) {
            let mut d = Decoder::new();
            d.push(&garbage);
            while let Some(item) = d.next_packet() {
                if let Ok(p) = item {
                    prop_assert!(p.as_bytes().len() <= MAX_PACKET_LEN);
                    prop_assert_eq!(p.as_bytes().last(), Some(&TERMINATOR));
                    let _ = Reply::parse(p.as_bytes());
                    let _ = Request::parse(p.as_bytes());
                }
            }
            // Whatever came before, a whole reply is found after a terminator.
            d.push(&[TERMINATOR]);
            d.push(&completion(1, 2));
            let mut found = false;
            while let Some(item) = d.next_reply() {
                if item == Ok(Reply::Completion { from: 1, socket: 2 }) { found = true; }
            }
            prop_assert!(found);
        }

        #[test]
        fn parsers_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..20)) {
            let _ = Reply::parse(&bytes);
            let _ = Request::parse(&bytes);
        }
    }
}
