//! The one error type of the HAL.
//!
//! Every driver returns [`Error`]: an [`ErrorKind`] the daemon acts on
//! (reopen, retry, give up), a one-line context for the user, and where a
//! lower layer failed, that failure as [`std::error::Error::source`].

use std::fmt;

/// What went wrong, in terms a caller can act on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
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

/// A boxed lower-level failure carried as [`Error`]'s source.
pub type Source = Box<dyn std::error::Error + Send + Sync + 'static>;

/// A hardware failure: its kind, what was being done (one line, naming the
/// device), the lower-level cause where there is one, and what to do.
///
/// Displays on one line as `context[: cause][; hint]`.
#[derive(Debug)]
pub struct Error {
    kind: ErrorKind,
    context: String,
    source: Option<Source>,
    hint: Option<String>,
}

/// A HAL result.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// An error without a lower-level cause.
    pub fn new(kind: ErrorKind, context: impl Into<String>) -> Self {
        Error {
            kind,
            context: one_line(context.into()),
            source: None,
            hint: None,
        }
    }

    /// An error caused by `source`, which [`fmt::Display`] appends.
    pub fn with_source(
        kind: ErrorKind,
        context: impl Into<String>,
        source: impl Into<Source>,
    ) -> Self {
        Error {
            kind,
            context: one_line(context.into()),
            source: Some(source.into()),
            hint: None,
        }
    }

    /// Adds what the user should do, shown after the cause.
    pub fn with_hint(mut self, hint: impl Into<String>) -> Self {
        self.hint = Some(one_line(hint.into()));
        self
    }

    /// What the caller can do about it.
    pub fn kind(&self) -> ErrorKind {
        self.kind
    }

    /// The one-line context, without the cause.
    pub fn context(&self) -> &str {
        &self.context
    }
}

/// Device text or OS messages must not break a log line.
fn one_line(s: String) -> String {
    if s.contains(['\n', '\r']) {
        s.replace(['\n', '\r'], " ")
    } else {
        s
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.context)?;
        if let Some(source) = &self.source {
            let cause = source.to_string();
            write!(f, ": {}", one_line(cause))?;
        }
        if let Some(hint) = &self.hint {
            write!(f, "; {hint}")?;
        }
        Ok(())
    }
}

impl std::error::Error for Error {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        self.source
            .as_deref()
            .map(|s| s as &(dyn std::error::Error + 'static))
    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::error::Error as _;

    #[test]
    fn display_is_context_then_cause_on_one_line() {
        let plain = Error::new(ErrorKind::Timeout, "line one\nline two");
        assert_eq!(plain.to_string(), "line one line two");
        assert_eq!(plain.kind(), ErrorKind::Timeout);
        assert!(plain.source().is_none());

        let io = std::io::Error::from_raw_os_error(libc::ENODEV);
        let caused = Error::with_source(ErrorKind::Disconnected, "camera /dev/video0: poll", io)
            .with_hint("plug it in");
        let text = caused.to_string();
        assert!(text.starts_with("camera /dev/video0: poll: "), "{text}");
        assert!(text.ends_with("(os error 19); plug it in"), "{text}");
        assert_eq!(caused.context(), "camera /dev/video0: poll");
        let source = caused.source().unwrap();
        let io = source.downcast_ref::<std::io::Error>().unwrap();
        assert_eq!(io.raw_os_error(), Some(libc::ENODEV));
    }

    #[test]
    fn errors_cross_threads() {
        fn send_sync<T: Send + Sync + 'static>() {}
        send_sync::<Error>();
    }

    #[test]
    fn vanished_devices_read_as_disconnected() {
        for errno in [libc::ENODEV, libc::ENXIO, libc::EIO] {
            let e = std::io::Error::from_raw_os_error(errno);
            assert_eq!(io_error_kind(&e), ErrorKind::Disconnected, "{e}");
        }
        let e = std::io::Error::from(std::io::ErrorKind::TimedOut);
        assert_eq!(io_error_kind(&e), ErrorKind::Timeout);
    }
}
