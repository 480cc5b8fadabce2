//! Error kinds shared by every driver.
//!
//! Each driver has its own error type; all of them implement [`HalError`], so
//! the daemon can act on the [`ErrorKind`] without knowing the driver.

use std::fmt;

/// What went wrong, in terms a caller can act on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorKind {
    /// The device is gone (unplugged, port closed): reopen it.
    Disconnected,
    /// The device did not answer in time: retry, or treat it as silent.
    Timeout,
    /// The device answered with bytes that do not make a valid reply.
    Protocol,
    /// The device understood the command and refused it (for example a
    /// VISCA error reply).
    Rejected,
    /// The caller asked for something out of range.
    InvalidInput,
    /// Anything else (an I/O error without a clearer meaning).
    Other,
}

impl fmt::Display for ErrorKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ErrorKind::Disconnected => "disconnected",
            ErrorKind::Timeout => "timeout",
            ErrorKind::Protocol => "protocol error",
            ErrorKind::Rejected => "rejected by device",
            ErrorKind::InvalidInput => "invalid input",
            ErrorKind::Other => "error",
        })
    }
}

/// Implemented by every driver's error type.
pub trait HalError: std::error::Error + Send + Sync + 'static {
    fn kind(&self) -> ErrorKind;
}

/// Maps an I/O error to the kind a caller acts on. Shared by the serial and
/// V4L2 drivers.
pub fn io_error_kind(e: &std::io::Error) -> ErrorKind {
    use std::io::ErrorKind as K;
    match e.kind() {
        K::TimedOut | K::WouldBlock => ErrorKind::Timeout,
        K::NotFound | K::BrokenPipe | K::NotConnected | K::ConnectionReset | K::UnexpectedEof => {
            ErrorKind::Disconnected
        }
        K::InvalidInput => ErrorKind::InvalidInput,
        _ => match e.raw_os_error() {
            // ENODEV and ENXIO: the device node exists no more (camera or USB
            // serial adapter unplugged); EIO is what a vanished tty reads as.
            Some(libc::ENODEV) | Some(libc::ENXIO) | Some(libc::EIO) => ErrorKind::Disconnected,
            _ => ErrorKind::Other,
        },
    }
}
