//! Serial transport shared by the Pelco-D and VISCA drivers: open a port at a
//! baud rate, write, read with a deadline, and map failures to [`ErrorKind`].

use crate::error::{Error, ErrorKind, Result, io_error_kind};
use serialport::SerialPort;
use std::io::{Read, Write};
use std::time::{Duration, Instant};

/// Maps a `serialport` error to the kind a caller acts on.
pub fn serialport_error_kind(e: &serialport::Error) -> ErrorKind {
    match e.kind() {
        serialport::ErrorKind::NoDevice => ErrorKind::Disconnected,
        serialport::ErrorKind::InvalidInput => ErrorKind::InvalidInput,
        serialport::ErrorKind::Io(k) => io_error_kind(&std::io::Error::from(k)),
        serialport::ErrorKind::Unknown => ErrorKind::Other,
    }
}

/// An open serial port: 8 data bits, no parity, one stop bit, no flow
/// control (what Pelco-D and VISCA use).
#[derive(Debug)]
pub struct SerialLink {
    port: serialport::TTYPort,
    path: String,
}

impl SerialLink {
    /// Opens `path` at `baud`, exclusively, and drops anything already
    /// waiting in the input buffer.
    pub fn open(path: &str, baud: u32) -> Result<SerialLink> {
        let port = serialport::new(path, baud)
            .data_bits(serialport::DataBits::Eight)
            .parity(serialport::Parity::None)
            .stop_bits(serialport::StopBits::One)
            .flow_control(serialport::FlowControl::None)
            .timeout(Duration::from_millis(100))
            .open_native()
            .map_err(|e| {
                let kind = match serialport_error_kind(&e) {
                    // Opening a path that is not there is a wiring/config
                    // problem; the caller may retry once it appears.
                    ErrorKind::Other => ErrorKind::Disconnected,
                    k => k,
                };
                Error::with_source(kind, format!("cannot open serial port {path}"), e)
                    .with_hint("check the path and that no other program holds it")
            })?;
        let link = SerialLink {
            port,
            path: path.to_string(),
        };
        let _ = link.port.clear(serialport::ClearBuffer::Input);
        Ok(link)
    }

    /// The port's path.
    pub fn path(&self) -> &str {
        &self.path
    }

    /// Writes all of `bytes`, waiting at most `timeout` in total.
    pub fn write_all(&mut self, bytes: &[u8], timeout: Duration) -> Result<()> {
        let deadline = Instant::now() + timeout;
        let mut rest = bytes;
        while !rest.is_empty() {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(Error::new(
                    ErrorKind::Timeout,
                    format!(
                        "writing to {} timed out after {} ms",
                        self.path,
                        timeout.as_millis()
                    ),
                ));
            }
            self.set_timeout(left)?;
            match self.port.write(rest) {
                Ok(0) => {
                    return Err(Error::new(
                        ErrorKind::Disconnected,
                        format!("serial port {} accepts no more data", self.path),
                    ));
                }
                Ok(n) => rest = &rest[n..],
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) => return Err(self.io_error("writing to", e)),
            }
        }
        Ok(())
    }

    /// Reads what is available into `buf`, waiting until `deadline` for the
    /// first byte. `Ok(0)` means nothing arrived by the deadline.
    pub fn read_until(&mut self, buf: &mut [u8], deadline: Instant) -> Result<usize> {
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(0);
            }
            self.set_timeout(left)?;
            match self.port.read(buf) {
                Ok(0) => {
                    return Err(Error::new(
                        ErrorKind::Disconnected,
                        format!("serial port {} closed (end of file)", self.path),
                    ));
                }
                Ok(n) => return Ok(n),
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => return Ok(0),
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(self.io_error("reading from", e)),
            }
        }
    }

    fn set_timeout(&mut self, timeout: Duration) -> Result<()> {
        // A zero timeout would make poll return at once; one millisecond is
        // the shortest wait that still lets a byte in.
        let timeout = timeout.max(Duration::from_millis(1));
        self.port.set_timeout(timeout).map_err(|e| {
            Error::with_source(
                serialport_error_kind(&e),
                format!("cannot set the timeout on {}", self.path),
                e,
            )
        })
    }

    fn io_error(&self, doing: &str, e: std::io::Error) -> Error {
        let kind = io_error_kind(&e);
        let error = Error::with_source(kind, format!("{doing} {} failed", self.path), e);
        match kind {
            ErrorKind::Disconnected => {
                error.with_hint("the device or adapter is gone: reconnect it")
            }
            _ => error,
        }
    }
}

impl Drop for SerialLink {
    fn drop(&mut self) {
        // TIOCEXCL stays on the tty after close while another process (a
        // simulator, a getty) holds it open; clear it so the next open works.
        let _ = self.port.set_exclusive(false);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn open_missing_port_is_a_clear_error() {
        let e = SerialLink::open("/dev/does-not-exist-wiperd", 9600).unwrap_err();
        assert_eq!(e.kind(), ErrorKind::Disconnected);
        assert!(e.to_string().contains("/dev/does-not-exist-wiperd"), "{e}");
    }

    #[test]
    fn read_until_returns_bytes_or_zero_at_deadline() {
        let (mut master, slave) = serialport::TTYPort::pair().unwrap();
        let path = slave.name().unwrap();
        let mut link = SerialLink::open(&path, 9600).unwrap();
        let mut buf = [0u8; 16];
        let start = Instant::now();
        let n = link
            .read_until(&mut buf, start + Duration::from_millis(30))
            .unwrap();
        // Zero at the deadline, not before (how much after is the
        // scheduler's business, not asserted).
        assert_eq!(n, 0);
        assert!(start.elapsed() >= Duration::from_millis(30));

        master.write_all(&[1, 2, 3]).unwrap();
        let n = link
            .read_until(&mut buf, Instant::now() + Duration::from_millis(500))
            .unwrap();
        assert_eq!(&buf[..n], &[1, 2, 3]);

        link.write_all(&[9, 8], Duration::from_millis(200)).unwrap();
        let mut got = [0u8; 2];
        master.set_timeout(Duration::from_millis(500)).unwrap();
        master.read_exact(&mut got).unwrap();
        assert_eq!(got, [9, 8]);
        drop(slave);
    }

    #[test]
    fn closed_master_reads_as_disconnected() {
        let (master, slave) = serialport::TTYPort::pair().unwrap();
        let path = slave.name().unwrap();
        let mut link = SerialLink::open(&path, 9600).unwrap();
        drop(master);
        drop(slave);
        let mut buf = [0u8; 4];
        let e = link
            .read_until(&mut buf, Instant::now() + Duration::from_millis(200))
            .unwrap_err();
        assert_eq!(e.kind(), ErrorKind::Disconnected, "{e}");
    }
}
