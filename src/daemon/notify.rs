//! systemd's notification protocol (sd_notify): `READY=1`, `WATCHDOG=1`,
//! `STATUS=...` as datagrams to `$NOTIFY_SOCKET`. A no-op when unset.
//!
//! Hand-written rather than a crate on purpose: the protocol is one
//! datagram of `KEY=VALUE` lines to a path (or an abstract name after `@`),
//! which `std::os::unix::net::UnixDatagram` sends in a few lines with no
//! `unsafe`; the crates for it either link libsystemd (a C dependency the
//! target may lack) or wrap the same few lines behind a larger API.

use std::os::unix::net::UnixDatagram;
use std::time::Duration;

/// Where notifications go; `None` when not run by systemd.
#[derive(Debug)]
pub struct Notifier {
    target: Option<(UnixDatagram, String)>,
    watchdog: Option<Duration>,
}

impl Notifier {
    /// From `$NOTIFY_SOCKET` and `$WATCHDOG_USEC`.
    pub fn from_env() -> Self {
        let socket = std::env::var("NOTIFY_SOCKET")
            .ok()
            .filter(|s| !s.is_empty());
        let watchdog = std::env::var("WATCHDOG_USEC")
            .ok()
            .and_then(|v| watchdog_interval(&v));
        Self::new(socket.as_deref(), watchdog)
    }

    /// `socket`: a path, or an abstract name starting with '@'. `watchdog`:
    /// how often to ping.
    pub fn new(socket: Option<&str>, watchdog: Option<Duration>) -> Self {
        let target =
            socket.and_then(|name| UnixDatagram::unbound().ok().map(|s| (s, name.to_string())));
        Notifier {
            target,
            watchdog: watchdog.filter(|_| socket.is_some()),
        }
    }

    /// A notifier that sends nothing.
    pub fn disabled() -> Self {
        Notifier {
            target: None,
            watchdog: None,
        }
    }

    /// How often the capture loop must ping, if systemd asked for it.
    pub fn watchdog_interval(&self) -> Option<Duration> {
        self.watchdog
    }

    pub fn ready(&self) {
        self.send("READY=1");
    }

    pub fn watchdog(&self) {
        self.send("WATCHDOG=1");
    }

    pub fn stopping(&self) {
        self.send("STOPPING=1");
    }

    pub fn reloading(&self) {
        self.send("RELOADING=1");
    }

    pub fn status(&self, line: &str) {
        // A status is one line; newlines would start a new assignment.
        self.send(&format!("STATUS={}", line.replace('\n', " ")));
    }

    fn send(&self, message: &str) {
        let Some((socket, name)) = &self.target else {
            return;
        };
        let result = if let Some(abstract_name) = name.strip_prefix('@') {
            send_abstract(socket, abstract_name.as_bytes(), message.as_bytes())
        } else {
            socket.send_to(message.as_bytes(), name).map(|_| ())
        };
        if let Err(e) = result {
            tracing::debug!(error = %e, "sd_notify to {name} failed");
        }
    }
}

fn send_abstract(socket: &UnixDatagram, name: &[u8], message: &[u8]) -> std::io::Result<()> {
    use std::os::linux::net::SocketAddrExt;
    let addr = std::os::unix::net::SocketAddr::from_abstract_name(name)?;
    socket.send_to_addr(message, &addr).map(|_| ())
}

/// Half of systemd's watchdog timeout (microseconds), so one late ping does
/// not trip it.
pub fn watchdog_interval(usec: &str) -> Option<Duration> {
    let usec: u64 = usec.trim().parse().ok()?;
    (usec > 0).then(|| Duration::from_micros(usec / 2))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sends_datagrams_to_a_path_socket() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("notify");
        let listener = UnixDatagram::bind(&path).unwrap();
        listener
            .set_read_timeout(Some(Duration::from_secs(2)))
            .unwrap();
        let n = Notifier::new(Some(path.to_str().unwrap()), Some(Duration::from_secs(5)));
        n.ready();
        n.status("cycle 3\nwrote 2");
        let mut buf = [0u8; 256];
        let len = listener.recv(&mut buf).unwrap();
        assert_eq!(&buf[..len], b"READY=1");
        let len = listener.recv(&mut buf).unwrap();
        assert_eq!(&buf[..len], b"STATUS=cycle 3 wrote 2");
        assert_eq!(n.watchdog_interval(), Some(Duration::from_secs(5)));
    }

    #[test]
    fn sends_to_abstract_sockets() {
        use std::os::linux::net::SocketAddrExt;
        let name = format!("wiperd-test-{}", std::process::id());
        let addr = std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes()).unwrap();
        let listener = UnixDatagram::bind_addr(&addr).unwrap();
        listener
            .set_read_timeout(Some(Duration::from_secs(2)))
            .unwrap();
        Notifier::new(Some(&format!("@{name}")), None).watchdog();
        let mut buf = [0u8; 64];
        let len = listener.recv(&mut buf).unwrap();
        assert_eq!(&buf[..len], b"WATCHDOG=1");
    }

    #[test]
    fn disabled_and_missing_sockets_are_quiet() {
        Notifier::disabled().ready();
        Notifier::new(Some("/nonexistent/notify"), None).ready();
        assert_eq!(
            Notifier::new(None, Some(Duration::from_secs(1))).watchdog_interval(),
            None
        );
    }

    #[test]
    fn watchdog_interval_is_half_the_timeout() {
        assert_eq!(watchdog_interval("30000000"), Some(Duration::from_secs(15)));
        assert_eq!(watchdog_interval("0"), None);
        assert_eq!(watchdog_interval("soon"), None);
    }
}
