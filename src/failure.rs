//! How a command fails: a one-line message and a process exit code.

use std::fmt;

/// A command's failure, printed as `wiperd: <message>` on stderr.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Failure {
    pub code: u8,
    pub message: String,
}

impl Failure {
    /// Exit code for a generic failure.
    pub const GENERIC: u8 = 1;
    /// Exit code for bad command-line input (sysexits EX_USAGE).
    pub const USAGE: u8 = 64;
    /// Exit code for bad input data (sysexits EX_DATAERR).
    pub const DATA: u8 = 65;
    /// Exit code for an unavailable device (sysexits EX_UNAVAILABLE).
    pub const UNAVAILABLE: u8 = 69;
    /// Exit code for an I/O failure writing output (sysexits EX_IOERR).
    pub const IO: u8 = 74;
    /// Exit code for an invalid configuration (sysexits EX_CONFIG); systemd's
    /// unit does not restart on it.
    pub const CONFIG: u8 = 78;

    pub fn new(code: u8, message: impl Into<String>) -> Self {
        Failure {
            code,
            message: message.into(),
        }
    }

    pub fn generic(message: impl Into<String>) -> Self {
        Failure::new(Self::GENERIC, message)
    }
}

impl fmt::Display for Failure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for Failure {}
