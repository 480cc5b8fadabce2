//! The Pelco-D wire format, pure: messages to bytes and a stream decoder
//! that resynchronises on the sync byte.
//!
//! Facts from the Pelco "D" Protocol Manual (TF-0002 v2 r1) and the command
//! tables dome vendors print: a message is 7 bytes,
//! `FF addr cmd1 cmd2 data1 data2 checksum`, the checksum is the sum of
//! bytes 2..=6 modulo 256; cmd2 bit 1 (0x02) pans right, bit 2 (0x04) pans
//! left, data1 is the pan speed 0x00..=0x3F; all-zero command bytes stop.
//! Extended commands (cmd2 bit 0 set, cmd1 zero) include Set Pan
//! Position 0x4B (data = hundredths of a degree, 0..=35999, MSB in data1),
//! Query Pan Position 0x51, answered by Query Pan Position Response 0x59.

/// Pelco-D's sync byte: every message starts with it.
pub const SYNC: u8 = 0xFF;
/// Bytes in a message, sync and checksum included.
pub const FRAME_LEN: usize = 7;
/// Fastest pan speed of the standard command (0x40 is "turbo" on some domes).
pub const MAX_PAN_SPEED: u8 = 0x3F;
/// One full turn in the protocol's position unit (hundredths of a degree).
pub const HUNDREDTHS_PER_TURN: u16 = 36000;

/// cmd2 bits and extended opcodes used here.
pub mod op {
    /// cmd2 bit 1: pan right, at the speed in data1.
    pub const PAN_RIGHT: u8 = 0x02;
    /// cmd2 bit 2: pan left, at the speed in data1.
    pub const PAN_LEFT: u8 = 0x04;
    /// Extended Set Pan Position; data1:data2 = hundredths of a degree.
    pub const SET_PAN_POSITION: u8 = 0x4B;
    /// Extended Query Pan Position; the dome answers with [`PAN_POSITION_RESPONSE`].
    pub const QUERY_PAN_POSITION: u8 = 0x51;
    /// Extended Query Pan Position Response; data1:data2 = hundredths of a degree.
    pub const PAN_POSITION_RESPONSE: u8 = 0x59;
}

/// One Pelco-D message without its sync byte and checksum.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Message {
    /// Receiver (or, in a response, sender) address, 1..=255 on most domes.
    pub address: u8,
    /// Byte 3: sense, auto/manual scan, camera on/off, iris and focus bits.
    pub command1: u8,
    /// Byte 4: direction, zoom and focus bits, or an extended opcode ([`op`]).
    pub command2: u8,
    /// Byte 5: pan speed 0x00..=0x3F, or the data word's high byte.
    pub data1: u8,
    /// Byte 6: tilt speed, or the data word's low byte.
    pub data2: u8,
}

/// The sum of address, commands and data modulo 256.
pub fn checksum(address: u8, command1: u8, command2: u8, data1: u8, data2: u8) -> u8 {
    address
        .wrapping_add(command1)
        .wrapping_add(command2)
        .wrapping_add(data1)
        .wrapping_add(data2)
}

impl Message {
    /// The 7 bytes on the wire.
    pub fn encode(&self) -> [u8; FRAME_LEN] {
        let Message {
            address,
            command1,
            command2,
            data1,
            data2,
        } = *self;
        [
            SYNC,
            address,
            command1,
            command2,
            data1,
            data2,
            checksum(address, command1, command2, data1, data2),
        ]
    }

    /// Parses exactly one frame; checks the sync byte and checksum.
    pub fn decode(frame: &[u8; FRAME_LEN]) -> Result<Message, DecodeError> {
        if frame[0] != SYNC {
            return Err(DecodeError::Garbage { skipped: 1 });
        }
        let m = Message {
            address: frame[1],
            command1: frame[2],
            command2: frame[3],
            data1: frame[4],
            data2: frame[5],
        };
        let expected = checksum(m.address, m.command1, m.command2, m.data1, m.data2);
        if expected != frame[6] {
            return Err(DecodeError::BadChecksum {
                address: m.address,
                expected,
                got: frame[6],
            });
        }
        Ok(m)
    }

    /// The 16-bit data word, data1 being the most significant byte.
    pub fn data_word(&self) -> u16 {
        u16::from_be_bytes([self.data1, self.data2])
    }

    /// What this message means, as far as a pan axis cares.
    pub fn command(&self) -> Command {
        let word = self.data_word();
        match (self.command1, self.command2) {
            (0, 0) => Command::Stop,
            (0, op::SET_PAN_POSITION) if word < HUNDREDTHS_PER_TURN => {
                Command::SetPanPosition { hundredths: word }
            }
            (0, op::QUERY_PAN_POSITION) => Command::QueryPanPosition,
            (0, op::PAN_POSITION_RESPONSE) => Command::PanPositionResponse { hundredths: word },
            // Standard command: bit 0 of cmd2 is always 0; left and right
            // together make no sense and are not a pan.
            (c1, c2) if c1 & 0x60 == 0 && c2 & 0x01 == 0 => {
                match (c2 & op::PAN_RIGHT != 0, c2 & op::PAN_LEFT != 0) {
                    (true, false) => Command::PanRight {
                        speed: self.data1.min(MAX_PAN_SPEED),
                    },
                    (false, true) => Command::PanLeft {
                        speed: self.data1.min(MAX_PAN_SPEED),
                    },
                    _ => Command::Other,
                }
            }
            _ => Command::Other,
        }
    }
}

/// The messages a pan axis sends or answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    /// All command bytes zero: stop all motion.
    Stop,
    /// Pan right (clockwise seen from above).
    PanRight {
        /// 0..=[`MAX_PAN_SPEED`].
        speed: u8,
    },
    /// Pan left (anticlockwise seen from above).
    PanLeft {
        /// 0..=[`MAX_PAN_SPEED`].
        speed: u8,
    },
    /// Go to an absolute pan position.
    SetPanPosition {
        /// Hundredths of a degree, 0..=35999.
        hundredths: u16,
    },
    /// Ask the dome where it is pointing.
    QueryPanPosition,
    /// The dome's answer to [`Command::QueryPanPosition`].
    PanPositionResponse {
        /// Hundredths of a degree, as sent (not range-checked).
        hundredths: u16,
    },
    /// Anything else (tilt, zoom, presets, auxiliaries, ...).
    Other,
}

/// Stop all motion.
pub fn stop(address: u8) -> Message {
    Message {
        address,
        command1: 0,
        command2: 0,
        data1: 0,
        data2: 0,
    }
}

/// Pan right (clockwise seen from above on a dome) at `speed`, clamped to
/// [`MAX_PAN_SPEED`].
pub fn pan_right(address: u8, speed: u8) -> Message {
    Message {
        address,
        command1: 0,
        command2: op::PAN_RIGHT,
        data1: speed.min(MAX_PAN_SPEED),
        data2: 0,
    }
}

/// Pan left at `speed`, clamped to [`MAX_PAN_SPEED`].
pub fn pan_left(address: u8, speed: u8) -> Message {
    Message {
        address,
        command1: 0,
        command2: op::PAN_LEFT,
        data1: speed.min(MAX_PAN_SPEED),
        data2: 0,
    }
}

/// Set Pan Position (extended 0x4B); `hundredths` is taken modulo one turn.
pub fn set_pan_position(address: u8, hundredths: u16) -> Message {
    let [data1, data2] = (hundredths % HUNDREDTHS_PER_TURN).to_be_bytes();
    Message {
        address,
        command1: 0,
        command2: op::SET_PAN_POSITION,
        data1,
        data2,
    }
}

/// Query Pan Position (extended 0x51).
pub fn query_pan_position(address: u8) -> Message {
    Message {
        address,
        command1: 0,
        command2: op::QUERY_PAN_POSITION,
        data1: 0,
        data2: 0,
    }
}

/// The dome's answer to [`query_pan_position`] (0x59).
pub fn pan_position_response(address: u8, hundredths: u16) -> Message {
    let [data1, data2] = hundredths.to_be_bytes();
    Message {
        address,
        command1: 0,
        command2: op::PAN_POSITION_RESPONSE,
        data1,
        data2,
    }
}

/// Degrees (any sign, any number of turns) to the protocol's 0..=35999.
pub fn deg_to_hundredths(deg: f64) -> u16 {
    let h = (deg.rem_euclid(360.0) * 100.0).round();
    // rem_euclid can give 359.999..., which rounds to a full turn.
    (h as u32 % u32::from(HUNDREDTHS_PER_TURN)) as u16
}

/// The protocol's hundredths of a degree to degrees in (-180, 180]; `None`
/// for values past a full turn, which no dome should send.
pub fn hundredths_to_deg(hundredths: u16) -> Option<f64> {
    (hundredths < HUNDREDTHS_PER_TURN)
        .then(|| crate::ptz::normalize_deg(f64::from(hundredths) / 100.0))
}

/// Why bytes did not make a message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DecodeError {
    /// Bytes before a sync byte were dropped.
    Garbage {
        /// Number of bytes dropped.
        skipped: usize,
    },
    /// A frame whose checksum does not match; its sync byte was dropped and
    /// decoding resumes at the next sync byte.
    BadChecksum {
        /// The frame's address byte, as received.
        address: u8,
        /// Checksum computed from the frame's bytes 2..=6.
        expected: u8,
        /// Checksum byte the frame carried.
        got: u8,
    },
}

impl std::fmt::Display for DecodeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DecodeError::Garbage { skipped } => {
                write!(f, "{skipped} stray byte(s) before a sync byte")
            }
            DecodeError::BadChecksum {
                address,
                expected,
                got,
            } => write!(
                f,
                "frame from address {address} with checksum {got:#04x}, expected {expected:#04x}"
            ),
        }
    }
}

impl std::error::Error for DecodeError {}

/// Most bytes held between calls; more than this is garbage by definition.
const MAX_BUFFERED: usize = 256;

/// Splits a byte stream into messages. Push bytes as they arrive, then take
/// events until `None`.
#[derive(Debug, Default, Clone)]
pub struct Decoder {
    buf: Vec<u8>,
    dropped_overflow: usize,
}

impl Decoder {
    /// An empty decoder.
    pub fn new() -> Self {
        Decoder::default()
    }

    /// Appends received bytes; past 256 buffered, the oldest are dropped and
    /// reported as [`DecodeError::Garbage`] by the next [`Decoder::next_event`].
    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
        if self.buf.len() > MAX_BUFFERED {
            // Keep the newest bytes; a frame is only 7 long.
            let excess = self.buf.len() - MAX_BUFFERED;
            self.buf.drain(..excess);
            self.dropped_overflow += excess;
        }
    }

    /// Bytes waiting for the rest of a frame.
    pub fn buffered(&self) -> usize {
        self.buf.len()
    }

    /// The next message or decode error, `None` when more bytes are needed.
    pub fn next_event(&mut self) -> Option<Result<Message, DecodeError>> {
        if self.dropped_overflow > 0 {
            let skipped = std::mem::take(&mut self.dropped_overflow);
            return Some(Err(DecodeError::Garbage { skipped }));
        }
        let sync_at = self.buf.iter().position(|&b| b == SYNC);
        match sync_at {
            None if self.buf.is_empty() => return None,
            None => {
                let skipped = self.buf.len();
                self.buf.clear();
                return Some(Err(DecodeError::Garbage { skipped }));
            }
            Some(0) => {}
            Some(n) => {
                self.buf.drain(..n);
                return Some(Err(DecodeError::Garbage { skipped: n }));
            }
        }
        if self.buf.len() < FRAME_LEN {
            return None;
        }
        let mut frame = [0u8; FRAME_LEN];
        frame.copy_from_slice(&self.buf[..FRAME_LEN]);
        match Message::decode(&frame) {
            Ok(m) => {
                self.buf.drain(..FRAME_LEN);
                Some(Ok(m))
            }
            Err(e) => {
                // Drop only the sync byte: the real frame may start inside.
                self.buf.drain(..1);
                Some(Err(e))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    // Frames as the Pelco-D command tables give them, with the checksum
    // worked out by hand from the rule "sum of bytes 2 to 6 modulo 256".
    #[test]
    fn stop_camera_1_matches_documented_frame() {
        assert_eq!(stop(1).encode(), [0xFF, 0x01, 0x00, 0x00, 0x00, 0x00, 0x01]);
    }

    #[test]
    fn pan_right_and_left_match_documented_frames() {
        // Right: FF addr 00 02 speed 00 SUM; Left: FF addr 00 04 speed 00 SUM.
        assert_eq!(
            pan_right(1, 0x20).encode(),
            [0xFF, 0x01, 0x00, 0x02, 0x20, 0x00, 0x23]
        );
        assert_eq!(
            pan_left(1, 0x3F).encode(),
            [0xFF, 0x01, 0x00, 0x04, 0x3F, 0x00, 0x44]
        );
        // Speed is clamped to 0x3F (0x40 would be turbo).
        assert_eq!(
            pan_left(2, 0x7F).encode(),
            [0xFF, 0x02, 0x00, 0x04, 0x3F, 0x00, 0x45]
        );
    }

    #[test]
    fn query_and_response_match_documented_frames() {
        // Query Pan Position: FF addr 00 51 00 00 SUM.
        assert_eq!(
            query_pan_position(1).encode(),
            [0xFF, 0x01, 0x00, 0x51, 0x00, 0x00, 0x52]
        );
        // Response: FF addr 00 59 MSB LSB SUM; 90.00 degrees = 9000 = 0x2328.
        assert_eq!(
            pan_position_response(1, 9000).encode(),
            [0xFF, 0x01, 0x00, 0x59, 0x23, 0x28, 0xA5]
        );
    }

    #[test]
    fn set_pan_position_matches_documented_frame() {
        // Set Pan Position 0x4B: 180.00 degrees = 18000 = 0x4650.
        assert_eq!(
            set_pan_position(1, 18000).encode(),
            [0xFF, 0x01, 0x00, 0x4B, 0x46, 0x50, 0xE2]
        );
        // Checksum wraps modulo 256: address 0xFE, 359.99 = 35999 = 0x8C9F.
        assert_eq!(
            set_pan_position(0xFE, 35999).encode(),
            [0xFF, 0xFE, 0x00, 0x4B, 0x8C, 0x9F, 0x74]
        );
    }

    #[test]
    fn commands_are_recognised() {
        assert_eq!(stop(3).command(), Command::Stop);
        assert_eq!(pan_right(3, 9).command(), Command::PanRight { speed: 9 });
        assert_eq!(pan_left(3, 9).command(), Command::PanLeft { speed: 9 });
        assert_eq!(
            set_pan_position(3, 123).command(),
            Command::SetPanPosition { hundredths: 123 }
        );
        assert_eq!(query_pan_position(3).command(), Command::QueryPanPosition);
        assert_eq!(
            pan_position_response(3, 35999).command(),
            Command::PanPositionResponse { hundredths: 35999 }
        );
        // Go To Preset 0x07 and tilt up are not pan commands.
        let preset = Message {
            address: 1,
            command1: 0,
            command2: 0x07,
            data1: 0,
            data2: 1,
        };
        assert_eq!(preset.command(), Command::Other);
        let up = Message {
            address: 1,
            command1: 0,
            command2: 0x08,
            data1: 0,
            data2: 0x20,
        };
        assert_eq!(up.command(), Command::Other);
        // An out-of-range set position is not a valid set position.
        let bad = Message {
            address: 1,
            command1: 0,
            command2: 0x4B,
            data1: 0xFF,
            data2: 0xFF,
        };
        assert_eq!(bad.command(), Command::Other);
    }

    #[test]
    fn degrees_map_to_hundredths_and_back() {
        assert_eq!(deg_to_hundredths(0.0), 0);
        assert_eq!(deg_to_hundredths(5.0), 500);
        assert_eq!(deg_to_hundredths(-5.0), 35500);
        assert_eq!(deg_to_hundredths(360.0), 0);
        assert_eq!(deg_to_hundredths(-0.001), 0);
        assert_eq!(deg_to_hundredths(359.996), 0);
        assert_eq!(deg_to_hundredths(725.25), 525);
        assert_eq!(hundredths_to_deg(500), Some(5.0));
        assert_eq!(hundredths_to_deg(35500), Some(-5.0));
        assert_eq!(hundredths_to_deg(18000), Some(180.0));
        assert_eq!(hundredths_to_deg(18001), Some(-179.99));
        assert_eq!(hundredths_to_deg(36000), None);
    }

    #[test]
    fn decoder_resyncs_after_garbage_and_bad_checksum() {
        let mut d = Decoder::new();
        let mut bad = query_pan_position(1).encode();
        bad[6] ^= 0x10;
        let good = pan_position_response(1, 500).encode();
        d.push(&[0x00, 0x13]);
        d.push(&bad);
        d.push(&good[..3]);
        assert_eq!(
            d.next_event(),
            Some(Err(DecodeError::Garbage { skipped: 2 }))
        );
        assert_eq!(
            d.next_event(),
            Some(Err(DecodeError::BadChecksum {
                address: 1,
                expected: 0x52,
                got: 0x42
            }))
        );
        // The bad frame's remaining 6 bytes hold no sync byte: dropped.
        assert_eq!(
            d.next_event(),
            Some(Err(DecodeError::Garbage { skipped: 6 }))
        );
        // Half a frame: wait.
        assert_eq!(d.next_event(), None);
        d.push(&good[3..]);
        assert_eq!(d.next_event(), Some(Ok(pan_position_response(1, 500))));
        assert_eq!(d.next_event(), None);
        assert_eq!(d.buffered(), 0);
    }

    #[test]
    fn decoder_finds_frame_starting_inside_a_bad_one() {
        // A stray FF right before a real frame makes a bad frame that
        // swallows the real one's first bytes; the decoder must recover it.
        let good = query_pan_position(1).encode();
        let mut d = Decoder::new();
        d.push(&[0xFF]);
        d.push(&good);
        let mut got = vec![];
        while let Some(e) = d.next_event() {
            got.push(e);
        }
        assert_eq!(got.last(), Some(&Ok(query_pan_position(1))), "{got:?}");
    }

    proptest! {
        #[test]
        fn every_message_round_trips(address: u8, c1: u8, c2: u8, d1: u8, d2: u8) {
            let m = Message { address, command1: c1, command2: c2, data1: d1, data2: d2 };
            let mut d = Decoder::new();
            d.push(&m.encode());
            prop_assert_eq!(d.next_event(), Some(Ok(m)));
            prop_assert_eq!(d.next_event(), None);
        }

        #[test]
        fn decoder_never_panics_and_stays_bounded(chunks in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..64), 0..16)) {
            let mut d = Decoder::new();
            for chunk in &chunks {
                d.push(chunk);
                let mut events = 0;
                while let Some(e) = d.next_event() {
                    if let Ok(m) = e {
                        // Whatever decodes re-encodes to a frame with a valid checksum.
                        let f = m.encode();
                        prop_assert_eq!(Message::decode(&f), Ok(m));
                    }
                    events += 1;
                    prop_assert!(events <= 1000);
                }
                prop_assert!(d.buffered() < FRAME_LEN);
            }
        }

        // Garbage holding a sync byte can, by a 1-in-256 checksum accident,
        // swallow the start of the real frame; that is inherent to Pelco-D.
        #[test]
        fn valid_frame_after_garbage_is_found(garbage in proptest::collection::vec(0u8..SYNC, 0..40), h in 0u16..36000) {
            let m = pan_position_response(7, h);
            let mut d = Decoder::new();
            d.push(&garbage);
            d.push(&m.encode());
            let mut found = false;
            while let Some(e) = d.next_event() {
                if e == Ok(m) { found = true; }
            }
            prop_assert!(found);
        }

        #[test]
        fn hundredths_round_trip_through_degrees(h in 0u16..36000) {
            let deg = hundredths_to_deg(h).unwrap();
            prop_assert!(deg > -180.0 && deg <= 180.0);
            prop_assert_eq!(deg_to_hundredths(deg), h);
        }
    }
}
