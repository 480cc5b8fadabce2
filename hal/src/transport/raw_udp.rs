//! Raw VISCA over UDP, sans I/O: one packet a datagram, with no header, so
//! no sequence number tells a retransmission from a new command.
//!
//! Hence the decisions: an inquiry (no effect on the camera) is resent when
//! its reply is late; a command is sent once, since a camera would perform
//! a resent relative move twice. A datagram equal to the one received just
//! before, with nothing sent between, is the network doubling it: no camera
//! sends the same reply twice unasked (each Completion names its socket).

use super::visca_ip::is_inquiry;
use std::time::Duration;

/// The inquiry awaiting its reply.
#[derive(Debug, Clone)]
struct Inquiry {
    packet: Vec<u8>,
    last_sent: Duration,
    sends: u32,
}

/// The controller's bookkeeping for raw VISCA datagrams.
#[derive(Debug, Clone)]
pub struct RawDatagrams {
    retransmit_after: Duration,
    max_sends: u32,
    inquiry: Option<Inquiry>,
    last_received: Option<Vec<u8>>,
}

/// What [`RawDatagrams::receive`] makes of a datagram.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Received {
    /// For the driver.
    Deliver,
    /// A doubled datagram: dropped.
    Duplicate,
}

/// Whether a VISCA packet answers an inquiry: an inquiry reply
/// (`y0 50 data.. FF`) or an error in socket 0 (`y0 60 ee FF`).
fn answers_inquiry(packet: &[u8]) -> bool {
    match packet.get(1) {
        Some(0x50) => packet.len() > 3,
        Some(0x60) => true,
        _ => false,
    }
}

impl RawDatagrams {
    /// Resends an unanswered inquiry after `retransmit_after`, at most
    /// `max_sends` times in all.
    pub fn new(retransmit_after: Duration, max_sends: u32) -> RawDatagrams {
        RawDatagrams {
            retransmit_after,
            max_sends: max_sends.max(1),
            inquiry: None,
            last_received: None,
        }
    }

    /// Notes a packet sent at `now`.
    pub fn sent(&mut self, packet: &[u8], now: Duration) {
        self.last_received = None;
        self.inquiry = is_inquiry(packet).then(|| Inquiry {
            packet: packet.to_vec(),
            last_sent: now,
            sends: 1,
        });
    }

    /// When [`RawDatagrams::poll`] next has something to do.
    pub fn next_deadline(&self) -> Option<Duration> {
        self.inquiry
            .as_ref()
            .filter(|i| i.sends < self.max_sends)
            .map(|i| i.last_sent + self.retransmit_after)
    }

    /// The inquiry to resend, if its time came unanswered.
    pub fn poll(&mut self, now: Duration) -> Option<Vec<u8>> {
        let due = self.next_deadline()?;
        let inquiry = self.inquiry.as_mut()?;
        if now < due {
            return None;
        }
        inquiry.sends += 1;
        inquiry.last_sent = now;
        // A reply to the resend may equal one to the first send.
        self.last_received = None;
        Some(inquiry.packet.clone())
    }

    /// Judges one received datagram.
    pub fn receive(&mut self, datagram: &[u8]) -> Received {
        if self.last_received.as_deref() == Some(datagram) {
            return Received::Duplicate;
        }
        self.last_received = Some(datagram.to_vec());
        if answers_inquiry(datagram) {
            self.inquiry = None;
        }
        Received::Deliver
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: Duration = Duration::from_millis(1);
    const INQUIRY: [u8; 5] = [0x81, 0x09, 0x06, 0x12, 0xFF];
    const MOVE: [u8; 5] = [0x81, 0x01, 0x06, 0x04, 0xFF];
    const POSITION: [u8; 11] = [0x90, 0x50, 0, 0, 0, 5, 0, 0, 0, 0, 0xFF];

    #[test]
    fn inquiries_are_resent_until_answered_and_commands_never() {
        let mut r = RawDatagrams::new(100 * MS, 3);
        r.sent(&MOVE, Duration::ZERO);
        assert_eq!(r.next_deadline(), None);
        assert_eq!(r.poll(Duration::from_secs(9)), None);
        r.sent(&INQUIRY, Duration::ZERO);
        assert_eq!(r.poll(99 * MS), None);
        assert_eq!(r.poll(100 * MS), Some(INQUIRY.to_vec()));
        assert_eq!(r.poll(200 * MS), Some(INQUIRY.to_vec()));
        assert_eq!(r.poll(300 * MS), None, "three sends in all");
        r.sent(&INQUIRY, Duration::ZERO);
        // A move's Completion does not answer the inquiry; the reply does.
        assert_eq!(r.receive(&[0x90, 0x51, 0xFF]), Received::Deliver);
        assert!(r.next_deadline().is_some());
        assert_eq!(r.receive(&POSITION), Received::Deliver);
        assert_eq!(r.next_deadline(), None);
    }

    #[test]
    fn doubled_datagrams_are_dropped_but_asked_repeats_are_not() {
        let mut r = RawDatagrams::new(100 * MS, 3);
        r.sent(&MOVE, Duration::ZERO);
        assert_eq!(r.receive(&[0x90, 0x41, 0xFF]), Received::Deliver);
        assert_eq!(r.receive(&[0x90, 0x41, 0xFF]), Received::Duplicate);
        assert_eq!(r.receive(&[0x90, 0x51, 0xFF]), Received::Deliver);
        assert_eq!(r.receive(&[0x90, 0x51, 0xFF]), Received::Duplicate);
        // Two inquiries in a row get the same reply twice: both count.
        r.sent(&INQUIRY, Duration::ZERO);
        assert_eq!(r.receive(&POSITION), Received::Deliver);
        r.sent(&INQUIRY, MS);
        assert_eq!(r.receive(&POSITION), Received::Deliver);
    }
}
