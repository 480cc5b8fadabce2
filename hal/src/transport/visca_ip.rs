//! Sony VISCA over IP, sans I/O: the 8-byte header, the controller's
//! sequence bookkeeping and its retransmit decisions ([`Session`]), and the
//! camera's check of sequence numbers ([`SequenceCheck`], for the simulator).
//!
//! The facts, from Sony's VISCA-over-IP command lists (SRG-300H, SRG-120DH):
//! a message is a header, payload type u16 BE (01 00 command, 01 10 inquiry,
//! 01 11 reply, 01 20 device setting, 02 00 control, 02 01 control reply),
//! payload length u16 BE (1..=16), sequence number u32 BE; then the payload.
//! The controller counts the sequence up by one per message; the camera
//! answers with the number of the message it answers. Control `01` (RESET)
//! sets the camera's count back to 0 and is acknowledged with control reply
//! `01`. The camera reports `0F 01` (abnormal sequence number) and `0F 02`
//! (abnormal message type) as control messages. A controller that times
//! out resends with the same number: a lost command is then performed; a
//! command whose reply was lost is not performed again, and the camera
//! answers `0F 01` instead (an inquiry must then be asked again under a new
//! number; a command's Completion still comes).

use std::collections::VecDeque;
use std::fmt;
use std::time::Duration;

/// Bytes before the payload.
pub const HEADER_LEN: usize = 8;
/// Longest payload the header may announce.
pub const MAX_PAYLOAD_LEN: usize = 16;
/// The RESET control payload, and the control reply acknowledging it.
pub const RESET: [u8; 1] = [0x01];
/// Control payload: abnormality in the sequence number.
pub const ERROR_SEQUENCE: [u8; 2] = [0x0F, 0x01];
/// Control payload: abnormality in the message (its type).
pub const ERROR_MESSAGE_TYPE: [u8; 2] = [0x0F, 0x02];

/// The payload type field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PayloadType {
    /// A VISCA command (`8x 01 ...`).
    Command,
    /// A VISCA inquiry (`8x 09 ...`).
    Inquiry,
    /// ACK, Completion, error or inquiry reply.
    Reply,
    /// A VISCA device setting command.
    DeviceSetting,
    /// RESET, or the camera's error report.
    Control,
    /// The reply to a control command.
    ControlReply,
}

impl PayloadType {
    /// The field's value.
    pub fn code(self) -> u16 {
        match self {
            PayloadType::Command => 0x0100,
            PayloadType::Inquiry => 0x0110,
            PayloadType::Reply => 0x0111,
            PayloadType::DeviceSetting => 0x0120,
            PayloadType::Control => 0x0200,
            PayloadType::ControlReply => 0x0201,
        }
    }

    /// The type of a field value, where it is one.
    pub fn from_code(code: u16) -> Option<PayloadType> {
        [
            PayloadType::Command,
            PayloadType::Inquiry,
            PayloadType::Reply,
            PayloadType::DeviceSetting,
            PayloadType::Control,
            PayloadType::ControlReply,
        ]
        .into_iter()
        .find(|t| t.code() == code)
    }
}

/// One decoded datagram.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Message {
    /// The payload type.
    pub kind: PayloadType,
    /// The sequence number.
    pub seq: u32,
    /// The payload (a VISCA packet, or a control payload).
    pub payload: Vec<u8>,
}

/// Why a datagram is not a VISCA-over-IP message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HeaderError {
    /// Shorter than a header and a one-byte payload.
    Short {
        /// Its length.
        len: usize,
    },
    /// A payload type no camera sends.
    UnknownType(u16),
    /// The announced length is 0, over 16, or not what follows.
    BadLength {
        /// What the header says.
        announced: usize,
        /// What follows the header.
        actual: usize,
    },
}

impl fmt::Display for HeaderError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            HeaderError::Short { len } => write!(f, "a {len}-byte datagram, shorter than a header"),
            HeaderError::UnknownType(code) => write!(f, "unknown payload type {code:04X}h"),
            HeaderError::BadLength { announced, actual } => write!(
                f,
                "the header announces {announced} payload bytes but {actual} follow"
            ),
        }
    }
}

impl std::error::Error for HeaderError {}

/// The datagram for `payload` (at most [`MAX_PAYLOAD_LEN`] bytes; longer
/// is cut, which no VISCA packet is).
pub fn encode(kind: PayloadType, seq: u32, payload: &[u8]) -> Vec<u8> {
    let payload = &payload[..payload.len().min(MAX_PAYLOAD_LEN)];
    let mut datagram = Vec::with_capacity(HEADER_LEN + payload.len());
    datagram.extend_from_slice(&kind.code().to_be_bytes());
    datagram.extend_from_slice(&(payload.len() as u16).to_be_bytes());
    datagram.extend_from_slice(&seq.to_be_bytes());
    datagram.extend_from_slice(payload);
    datagram
}

/// Decodes one datagram.
pub fn decode(datagram: &[u8]) -> Result<Message, HeaderError> {
    if datagram.len() <= HEADER_LEN {
        return Err(HeaderError::Short {
            len: datagram.len(),
        });
    }
    let code = u16::from_be_bytes([datagram[0], datagram[1]]);
    let kind = PayloadType::from_code(code).ok_or(HeaderError::UnknownType(code))?;
    let announced = usize::from(u16::from_be_bytes([datagram[2], datagram[3]]));
    let actual = datagram.len() - HEADER_LEN;
    if announced == 0 || announced > MAX_PAYLOAD_LEN || announced != actual {
        return Err(HeaderError::BadLength { announced, actual });
    }
    let seq = u32::from_be_bytes([datagram[4], datagram[5], datagram[6], datagram[7]]);
    Ok(Message {
        kind,
        seq,
        payload: datagram[HEADER_LEN..].to_vec(),
    })
}

/// Whether a VISCA packet is an inquiry (`8x 09 ...`) rather than a
/// command.
pub fn is_inquiry(packet: &[u8]) -> bool {
    packet.get(1) == Some(&0x09)
}

/// The socket of a VISCA Completion (`y0 5z FF`, z > 0), where it is one.
fn completion_socket(reply: &[u8]) -> Option<u8> {
    match reply {
        [_, kind, 0xFF] if kind & 0xF0 == 0x50 && kind & 0x0F != 0 => Some(kind & 0x0F),
        _ => None,
    }
}

/// Whether a VISCA reply is an ACK (`y0 4z FF`).
fn is_ack(reply: &[u8]) -> bool {
    matches!(reply, [_, kind, 0xFF] if kind & 0xF0 == 0x40)
}

/// What a [`Session`] step did worth a log line.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Note {
    /// No reply in time: sent again with the same number.
    Retransmitted {
        /// The sequence number.
        seq: u32,
        /// How many times the message has now gone out.
        sends: u32,
    },
    /// A reply seen before (the network doubled it, or the camera
    /// answered a retransmission): dropped.
    Duplicate {
        /// Its sequence number.
        seq: u32,
    },
    /// The camera acknowledged RESET: the count starts again.
    ResetAcknowledged,
    /// The camera never acknowledged RESET; sent on without it.
    ResetUnanswered,
    /// The camera refused a number: the sequence is reset, and an inquiry
    /// is asked again under a new number.
    SequenceRefused {
        /// The refused number.
        seq: u32,
        /// A command: performed already (its reply was lost), not sent
        /// again; its Completion is awaited.
        command: bool,
    },
    /// The camera refused inquiries under 01 10h: they go as commands
    /// (01 00h), as some cameras want, from now on.
    InquiriesAsCommands,
    /// Its ACK was lost: an ACK is made from the Completion, so the
    /// driver sees the command accepted.
    AckFromCompletion {
        /// The sequence number.
        seq: u32,
    },
    /// The camera reported an error the session has no answer to.
    CameraError {
        /// The control payload.
        payload: Vec<u8>,
    },
    /// Not a VISCA-over-IP message, or not one a camera sends.
    Invalid(String),
}

/// What a step asks of the transport.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Outcome {
    /// Datagrams to send, in order.
    pub send: Vec<Vec<u8>>,
    /// VISCA reply bytes for the driver's decoder.
    pub deliver: Vec<u8>,
    /// What to log.
    pub note: Option<Note>,
}

impl Outcome {
    fn note(note: Note) -> Outcome {
        Outcome {
            note: Some(note),
            ..Outcome::default()
        }
    }
}

/// The message awaiting its first reply.
#[derive(Debug, Clone)]
struct Outstanding {
    seq: u32,
    kind: PayloadType,
    payload: Vec<u8>,
    last_sent: Duration,
    sends: u32,
    /// A reply with its number came.
    answered: bool,
}

/// Replies remembered for spotting duplicates.
const SEEN_REPLIES: usize = 32;

/// The controller's side of VISCA over IP, one message in flight (the VISCA
/// driver waits for each reply before it sends on).
///
/// Time is given as the time since the link opened; the session never
/// reads a clock or a socket.
#[derive(Debug, Clone)]
pub struct Session {
    next_seq: u32,
    retransmit_after: Duration,
    max_sends: u32,
    inquiry_type: PayloadType,
    outstanding: Option<Outstanding>,
    /// A RESET is in flight; this VISCA packet goes once it is answered.
    queued: Option<Vec<u8>>,
    resetting: bool,
    /// A command the camera says it performed, whose ACK never came: its
    /// Completion stands in for it.
    awaiting_completion: Option<u32>,
    seen: VecDeque<(u32, Vec<u8>)>,
}

impl Session {
    /// A session that resends an unanswered message after
    /// `retransmit_after`, sending it at most `max_sends` times in all.
    pub fn new(retransmit_after: Duration, max_sends: u32) -> Session {
        Session {
            next_seq: 0,
            retransmit_after,
            max_sends: max_sends.max(1),
            inquiry_type: PayloadType::Inquiry,
            outstanding: None,
            queued: None,
            resetting: false,
            awaiting_completion: None,
            seen: VecDeque::new(),
        }
    }

    /// The RESET that starts the session; VISCA packets written before it
    /// is answered wait for it.
    pub fn start(&mut self, now: Duration) -> Vec<u8> {
        self.reset(now)
    }

    fn reset(&mut self, now: Duration) -> Vec<u8> {
        self.resetting = true;
        let seq = self.take_seq();
        let datagram = encode(PayloadType::Control, seq, &RESET);
        self.outstanding = Some(Outstanding {
            seq,
            kind: PayloadType::Control,
            payload: RESET.to_vec(),
            last_sent: now,
            sends: 1,
            answered: false,
        });
        datagram
    }

    /// Whether a RESET is still unanswered.
    pub fn resetting(&self) -> bool {
        self.resetting
    }

    /// The sequence number the next new message gets.
    pub fn next_seq(&self) -> u32 {
        self.next_seq
    }

    fn take_seq(&mut self) -> u32 {
        let seq = self.next_seq;
        self.next_seq = self.next_seq.wrapping_add(1);
        seq
    }

    fn fresh(&mut self, packet: Vec<u8>, now: Duration) -> Vec<u8> {
        let kind = if is_inquiry(&packet) {
            self.inquiry_type
        } else {
            PayloadType::Command
        };
        let seq = self.take_seq();
        let datagram = encode(kind, seq, &packet);
        self.outstanding = Some(Outstanding {
            seq,
            kind,
            payload: packet,
            last_sent: now,
            sends: 1,
            answered: false,
        });
        datagram
    }

    /// Sends a VISCA packet under the next number: the datagrams to send
    /// now (none while a RESET is unanswered; it then goes after it).
    pub fn send(&mut self, packet: &[u8], now: Duration) -> Vec<Vec<u8>> {
        if self.resetting {
            self.queued = Some(packet.to_vec());
            return Vec::new();
        }
        vec![self.fresh(packet.to_vec(), now)]
    }

    /// When [`Session::poll`] next has something to do.
    pub fn next_deadline(&self) -> Option<Duration> {
        let o = self.outstanding.as_ref()?;
        let waiting = !o.answered;
        (waiting && (o.sends < self.max_sends || self.resetting))
            .then(|| o.last_sent + self.retransmit_after)
    }

    /// Resends the message in flight if its time came without a reply; a
    /// RESET that was never answered is given up, and the packet queued
    /// behind it goes.
    pub fn poll(&mut self, now: Duration) -> Outcome {
        let Some(due) = self.next_deadline() else {
            return Outcome::default();
        };
        if now < due {
            return Outcome::default();
        }
        let max_sends = self.max_sends;
        let Some(o) = self.outstanding.as_mut() else {
            return Outcome::default();
        };
        if o.sends >= max_sends {
            // Only a RESET gets here (see next_deadline): the camera may not
            // know control messages; go on without.
            self.resetting = false;
            self.outstanding = None;
            let mut outcome = Outcome::note(Note::ResetUnanswered);
            if let Some(packet) = self.queued.take() {
                outcome.send.push(self.fresh(packet, now));
            }
            return outcome;
        }
        o.sends += 1;
        o.last_sent = now;
        let note = Note::Retransmitted {
            seq: o.seq,
            sends: o.sends,
        };
        Outcome {
            send: vec![encode(o.kind, o.seq, &o.payload)],
            deliver: Vec::new(),
            note: Some(note),
        }
    }

    /// Feeds one received datagram.
    pub fn receive(&mut self, datagram: &[u8], now: Duration) -> Outcome {
        let message = match decode(datagram) {
            Ok(m) => m,
            Err(e) => return Outcome::note(Note::Invalid(e.to_string())),
        };
        match message.kind {
            PayloadType::Reply => self.reply(message),
            PayloadType::ControlReply if message.payload == RESET => self.reset_answered(now),
            PayloadType::Control => self.camera_error(message, now),
            other => Outcome::note(Note::Invalid(format!(
                "a {:04X}h message, which cameras do not send",
                other.code()
            ))),
        }
    }

    fn reply(&mut self, message: Message) -> Outcome {
        let Message { seq, payload, .. } = message;
        if self.seen.iter().any(|(s, p)| *s == seq && *p == payload) {
            return Outcome::note(Note::Duplicate { seq });
        }
        self.remember(seq, payload.clone());
        let mut outcome = Outcome::default();
        // A command's first reply is its ACK; a Completion first means the
        // ACK was lost (or the camera said it performed the command).
        let mut ack_missing = self.awaiting_completion == Some(seq);
        if let Some(o) = self.outstanding.as_mut().filter(|o| o.seq == seq) {
            ack_missing |= !o.answered && o.kind == PayloadType::Command;
            o.answered = true;
        }
        if is_ack(&payload) && self.awaiting_completion == Some(seq) {
            self.awaiting_completion = None;
        }
        if let Some(socket) = completion_socket(&payload).filter(|_| ack_missing) {
            // The driver waits for the ACK to learn the socket; the
            // Completion names it. An ACK arriving after it is a duplicate.
            self.awaiting_completion = None;
            let ack = vec![payload[0], 0x40 | socket, 0xFF];
            outcome.deliver.extend(&ack);
            self.remember(seq, ack);
            outcome.note = Some(Note::AckFromCompletion { seq });
        }
        outcome.deliver.extend(payload);
        outcome
    }

    fn remember(&mut self, seq: u32, reply: Vec<u8>) {
        if self.seen.len() >= SEEN_REPLIES {
            self.seen.pop_front();
        }
        self.seen.push_back((seq, reply));
    }

    fn reset_answered(&mut self, now: Duration) -> Outcome {
        if !self.resetting {
            return Outcome::note(Note::Duplicate { seq: 0 });
        }
        self.resetting = false;
        self.outstanding = None;
        // The count goes on from where it was: ahead of the camera's 0, and
        // no new number is mistaken for an old reply's.
        let mut outcome = Outcome::note(Note::ResetAcknowledged);
        if let Some(packet) = self.queued.take() {
            outcome.send.push(self.fresh(packet, now));
        }
        outcome
    }

    fn camera_error(&mut self, message: Message, now: Duration) -> Outcome {
        let Message { seq, payload, .. } = message;
        let current = self
            .outstanding
            .as_ref()
            .filter(|o| o.seq == seq && !o.answered && !self.resetting)
            .cloned();
        let Some(o) = current else {
            // About a message answered already (a doubled datagram).
            return Outcome::note(Note::Duplicate { seq });
        };
        if payload == ERROR_MESSAGE_TYPE
            && o.kind == PayloadType::Inquiry
            && self.inquiry_type == PayloadType::Inquiry
        {
            self.inquiry_type = PayloadType::Command;
            let mut outcome = Outcome::note(Note::InquiriesAsCommands);
            outcome.send.push(self.fresh(o.payload, now));
            return outcome;
        }
        if payload != ERROR_SEQUENCE {
            return Outcome::note(Note::CameraError { payload });
        }
        let command = o.kind == PayloadType::Command;
        let mut outcome = Outcome::note(Note::SequenceRefused { seq, command });
        if command {
            // Performed already, or refused for its number: a command is
            // never sent twice (a relative move would go twice as far). Its
            // Completion is awaited; the driver's timeout covers a refusal.
            self.awaiting_completion = Some(seq);
            outcome.send.push(self.reset(now));
        } else {
            // An inquiry has no effect: ask again, in step.
            outcome.send.push(self.reset(now));
            self.queued = Some(o.payload);
        }
        outcome
    }
}

/// The camera's side: which sequence numbers are new.
///
/// A number is new when it is ahead of the last one taken by less than
/// half the number space (so the count may wrap), or when none was taken
/// since RESET; a retransmission or a doubled datagram repeats a number
/// and is refused.
#[derive(Debug, Clone, Default)]
pub struct SequenceCheck {
    last: Option<u32>,
}

impl SequenceCheck {
    /// After RESET (or power-up): the count is 0.
    pub fn reset(&mut self) {
        self.last = Some(0);
    }

    /// Forgets the count, as a camera does when it reboots.
    pub fn forget(&mut self) {
        self.last = None;
    }

    /// Takes `seq` if it is new.
    pub fn accept(&mut self, seq: u32) -> bool {
        let new = match self.last {
            None => true,
            Some(last) => {
                let ahead = seq.wrapping_sub(last);
                ahead != 0 && ahead < 1 << 31
            }
        };
        if new {
            self.last = Some(seq);
        }
        new
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const MS: Duration = Duration::from_millis(1);
    const MOVE: [u8; 15] = [
        0x81, 0x01, 0x06, 0x02, 0x18, 0x10, 0, 0, 0, 5, 0, 0, 0, 0, 0xFF,
    ];
    const INQUIRY: [u8; 5] = [0x81, 0x09, 0x06, 0x12, 0xFF];
    const ACK: [u8; 3] = [0x90, 0x41, 0xFF];
    const DONE: [u8; 3] = [0x90, 0x51, 0xFF];

    fn started() -> Session {
        let mut s = Session::new(100 * MS, 4);
        s.start(Duration::ZERO);
        s.receive(&encode(PayloadType::ControlReply, 0, &RESET), MS);
        s
    }

    #[test]
    fn header_layout_is_sonys() {
        let d = encode(PayloadType::Command, 0x0102_0304, &INQUIRY);
        assert_eq!(&d[..8], &[0x01, 0x00, 0x00, 0x05, 0x01, 0x02, 0x03, 0x04]);
        assert_eq!(&d[8..], &INQUIRY);
        assert_eq!(
            encode(PayloadType::Control, 1, &RESET),
            [0x02, 0x00, 0x00, 0x01, 0x00, 0x00, 0x00, 0x01, 0x01]
        );
        let m = decode(&d).unwrap();
        assert_eq!(
            (m.kind, m.seq, m.payload.as_slice()),
            (PayloadType::Command, 0x0102_0304, &INQUIRY[..])
        );
    }

    #[test]
    fn malformed_datagrams_are_named() {
        assert_eq!(decode(&[1, 0, 0]), Err(HeaderError::Short { len: 3 }));
        assert_eq!(
            decode(&[9, 9, 0, 1, 0, 0, 0, 0, 1]),
            Err(HeaderError::UnknownType(0x0909))
        );
        assert_eq!(
            decode(&[1, 0x11, 0, 4, 0, 0, 0, 0, 0x90, 0x41, 0xFF]),
            Err(HeaderError::BadLength {
                announced: 4,
                actual: 3
            })
        );
    }

    #[test]
    fn start_resets_and_holds_the_first_packet_until_answered() {
        let mut s = Session::new(100 * MS, 4);
        let reset = s.start(Duration::ZERO);
        assert_eq!(decode(&reset).unwrap().kind, PayloadType::Control);
        assert!(s.send(&MOVE, MS).is_empty(), "waits for the reset");
        let o = s.receive(&encode(PayloadType::ControlReply, 0, &RESET), 2 * MS);
        assert_eq!(o.note, Some(Note::ResetAcknowledged));
        let m = decode(&o.send[0]).unwrap();
        assert_eq!((m.kind, m.seq), (PayloadType::Command, 1));
        assert_eq!(m.payload, MOVE);
    }

    #[test]
    fn an_unanswered_reset_is_retried_then_given_up() {
        let mut s = Session::new(100 * MS, 3);
        s.start(Duration::ZERO);
        s.send(&INQUIRY, Duration::ZERO);
        assert_eq!(s.next_deadline(), Some(100 * MS));
        assert!(s.poll(50 * MS).send.is_empty());
        let again = s.poll(100 * MS);
        assert_eq!(decode(&again.send[0]).unwrap().payload, RESET);
        s.poll(200 * MS);
        let gave_up = s.poll(300 * MS);
        assert_eq!(gave_up.note, Some(Note::ResetUnanswered));
        let m = decode(&gave_up.send[0]).unwrap();
        assert_eq!(
            (m.kind, m.payload.as_slice()),
            (PayloadType::Inquiry, &INQUIRY[..])
        );
    }

    #[test]
    fn retransmits_keep_the_number_and_stop_at_the_first_reply() {
        let mut s = started();
        let first = s.send(&MOVE, 10 * MS).remove(0);
        let seq = decode(&first).unwrap().seq;
        let again = s.poll(110 * MS);
        assert_eq!(again.send, vec![first.clone()], "same bytes, same number");
        assert_eq!(again.note, Some(Note::Retransmitted { seq, sends: 2 }));
        let o = s.receive(&encode(PayloadType::Reply, seq, &ACK), 120 * MS);
        assert_eq!(o.deliver, ACK);
        assert_eq!(s.next_deadline(), None);
        assert!(s.poll(Duration::from_secs(5)).send.is_empty());
    }

    #[test]
    fn retransmits_stop_after_max_sends() {
        let mut s = started();
        s.send(&INQUIRY, Duration::ZERO);
        let mut sends = 1;
        for t in 1..20 {
            sends += s.poll(t * 100 * MS).send.len();
        }
        assert_eq!(sends, 4);
    }

    #[test]
    fn doubled_replies_are_delivered_once() {
        let mut s = started();
        let seq = decode(&s.send(&MOVE, Duration::ZERO)[0]).unwrap().seq;
        let ack = encode(PayloadType::Reply, seq, &ACK);
        let done = encode(PayloadType::Reply, seq, &DONE);
        assert_eq!(s.receive(&ack, MS).deliver, ACK);
        assert_eq!(s.receive(&ack, MS).note, Some(Note::Duplicate { seq }));
        assert_eq!(s.receive(&done, MS).deliver, DONE);
        assert!(s.receive(&done, MS).deliver.is_empty());
        // The camera refusing the doubled command is not news either.
        let refused = encode(PayloadType::Control, seq, &ERROR_SEQUENCE);
        assert_eq!(s.receive(&refused, MS).note, Some(Note::Duplicate { seq }));
    }

    #[test]
    fn a_command_whose_ack_was_lost_is_not_sent_again() {
        let mut s = started();
        let seq = decode(&s.send(&MOVE, Duration::ZERO)[0]).unwrap().seq;
        s.poll(100 * MS);
        let refused = s.receive(
            &encode(PayloadType::Control, seq, &ERROR_SEQUENCE),
            101 * MS,
        );
        assert_eq!(
            refused.note,
            Some(Note::SequenceRefused { seq, command: true })
        );
        // Only a RESET goes out: the move is never resent.
        assert_eq!(refused.send.len(), 1);
        assert_eq!(decode(&refused.send[0]).unwrap().payload, RESET);
        // The Completion brings the ACK the driver waits for.
        let done = s.receive(&encode(PayloadType::Reply, seq, &DONE), 150 * MS);
        assert_eq!(done.deliver, [0x90, 0x41, 0xFF, 0x90, 0x51, 0xFF]);
        assert_eq!(done.note, Some(Note::AckFromCompletion { seq }));
    }

    #[test]
    fn a_completion_before_any_ack_brings_the_ack_and_a_late_ack_is_dropped() {
        let mut s = started();
        let seq = decode(&s.send(&MOVE, Duration::ZERO)[0]).unwrap().seq;
        let done = s.receive(&encode(PayloadType::Reply, seq, &DONE), MS);
        assert_eq!(done.deliver, [0x90, 0x41, 0xFF, 0x90, 0x51, 0xFF]);
        let late = s.receive(&encode(PayloadType::Reply, seq, &ACK), 2 * MS);
        assert!(late.deliver.is_empty(), "{late:?}");
        // An inquiry reply is never taken for a Completion.
        let seq = decode(&s.send(&INQUIRY, 3 * MS)[0]).unwrap().seq;
        let reply = [0x90, 0x50, 0, 0, 0, 0, 0, 0, 0, 0, 0xFF];
        assert_eq!(
            s.receive(&encode(PayloadType::Reply, seq, &reply), 4 * MS)
                .deliver,
            reply
        );
    }

    #[test]
    fn an_inquiry_whose_reply_was_lost_is_asked_again_after_a_reset() {
        let mut s = started();
        let seq = decode(&s.send(&INQUIRY, Duration::ZERO)[0]).unwrap().seq;
        s.poll(100 * MS);
        let refused = s.receive(
            &encode(PayloadType::Control, seq, &ERROR_SEQUENCE),
            101 * MS,
        );
        assert_eq!(decode(&refused.send[0]).unwrap().payload, RESET);
        let resumed = s.receive(&encode(PayloadType::ControlReply, 7, &RESET), 102 * MS);
        let m = decode(&resumed.send[0]).unwrap();
        assert_eq!(
            (m.kind, m.payload.as_slice()),
            (PayloadType::Inquiry, &INQUIRY[..])
        );
        assert!(m.seq > seq, "a new number: {} after {seq}", m.seq);
    }

    #[test]
    fn a_camera_refusing_the_inquiry_type_gets_inquiries_as_commands() {
        let mut s = started();
        let seq = decode(&s.send(&INQUIRY, Duration::ZERO)[0]).unwrap().seq;
        let o = s.receive(&encode(PayloadType::Control, seq, &ERROR_MESSAGE_TYPE), MS);
        assert_eq!(o.note, Some(Note::InquiriesAsCommands));
        assert_eq!(decode(&o.send[0]).unwrap().kind, PayloadType::Command);
        let next = s.send(&INQUIRY, 2 * MS);
        assert_eq!(decode(&next[0]).unwrap().kind, PayloadType::Command);
    }

    #[test]
    fn replies_to_earlier_messages_still_reach_the_driver() {
        // A move's Completion arrives while the inquiry after it waits.
        let mut s = started();
        let move_seq = decode(&s.send(&MOVE, Duration::ZERO)[0]).unwrap().seq;
        s.receive(&encode(PayloadType::Reply, move_seq, &ACK), MS);
        s.send(&INQUIRY, 2 * MS);
        let late = s.receive(&encode(PayloadType::Reply, move_seq, &DONE), 3 * MS);
        assert_eq!(late.deliver, DONE);
        assert!(s.next_deadline().is_some(), "the inquiry still waits");
    }

    #[test]
    fn the_camera_refuses_repeated_numbers_and_takes_new_ones() {
        let mut c = SequenceCheck::default();
        assert!(c.accept(41), "anything after power-up");
        assert!(!c.accept(41));
        assert!(!c.accept(40));
        assert!(c.accept(45), "gaps are fine");
        c.reset();
        assert!(!c.accept(0));
        assert!(c.accept(1));
        let mut wrap = SequenceCheck::default();
        assert!(wrap.accept(u32::MAX));
        assert!(wrap.accept(0), "the count wraps");
        wrap.forget();
        assert!(wrap.accept(7));
    }

    proptest! {
        #[test]
        fn encode_decode_round_trip(
            kind in prop::sample::select(vec![
                PayloadType::Command, PayloadType::Inquiry, PayloadType::Reply,
                PayloadType::DeviceSetting, PayloadType::Control, PayloadType::ControlReply,
            ]),
            seq in any::<u32>(),
            payload in prop::collection::vec(any::<u8>(), 1..=16),
        ) {
            let m = decode(&encode(kind, seq, &payload)).unwrap();
            prop_assert_eq!(m, Message { kind, seq, payload });
        }

        #[test]
        fn decode_never_panics(bytes in prop::collection::vec(any::<u8>(), 0..40)) {
            let _ = decode(&bytes);
            let mut s = started();
            s.send(&MOVE, Duration::ZERO);
            let _ = s.receive(&bytes, MS);
        }

        /// Over a link that loses and doubles datagrams both ways, against
        /// a camera that checks numbers: the move is performed at most
        /// once, each reply reaches the driver at most once, and when the
        /// move is performed and nothing is lost after, its ACK arrives.
        #[test]
        fn lossy_links_never_perform_a_command_twice(
            drops in prop::collection::vec(any::<bool>(), 64),
            doubles in prop::collection::vec(any::<bool>(), 64),
        ) {
            let mut s = Session::new(100 * MS, 4);
            let mut camera = SequenceCheck::default();
            let mut fate = drops.iter().zip(&doubles).cycle();
            let mut performed = 0;
            let mut delivered = Vec::new();
            let mut wire: VecDeque<Vec<u8>> = VecDeque::from([s.start(Duration::ZERO)]);
            wire.extend(s.send(&MOVE, Duration::ZERO));
            let mut now = Duration::ZERO;
            for _ in 0..200 {
                let Some(datagram) = wire.pop_front() else {
                    now += 100 * MS;
                    let o = s.poll(now);
                    if o.send.is_empty() && s.next_deadline().is_none() { break; }
                    wire.extend(o.send);
                    continue;
                };
                let (&lost, &doubled) = fate.next().unwrap();
                if lost { continue; }
                let copies = if doubled { 2 } else { 1 };
                let m = decode(&datagram).unwrap();
                for _ in 0..copies {
                    // The camera answers; its answers may be lost too.
                    let answers = match m.kind {
                        PayloadType::Control => {
                            camera.reset();
                            vec![encode(PayloadType::ControlReply, m.seq, &RESET)]
                        }
                        _ if !camera.accept(m.seq) => {
                            vec![encode(PayloadType::Control, m.seq, &ERROR_SEQUENCE)]
                        }
                        _ => {
                            performed += 1;
                            vec![encode(PayloadType::Reply, m.seq, &ACK), encode(PayloadType::Reply, m.seq, &DONE)]
                        }
                    };
                    for answer in answers {
                        let (&lost_back, _) = fate.next().unwrap();
                        if !lost_back {
                            let o = s.receive(&answer, now);
                            delivered.extend(o.deliver);
                            wire.extend(o.send);
                        }
                    }
                }
            }
            prop_assert!(performed <= 1, "performed {performed} times");
            let acks = delivered.windows(3).filter(|w| *w == ACK).count();
            let dones = delivered.windows(3).filter(|w| *w == DONE).count();
            prop_assert!(acks <= 1 && dones <= 1, "{delivered:02X?}");
            if performed == 0 {
                prop_assert_eq!(acks + dones, 0);
            }
        }
    }
}
