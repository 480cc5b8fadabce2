//! How the pan drivers reach their unit: a serial port, or the network.
//!
//! Every transport is a [`Link`]: write bytes, read with a deadline, and map
//! failures to [`ErrorKind`]. The VISCA and Pelco-D drivers speak their
//! codecs over whichever link [`open`] gives for the unit's address, a tty
//! path or one of the URLs of [`Endpoint`]. The VISCA-over-IP framing is a
//! sans-I/O core ([`visca_ip`]); sockets live in [`net`].

pub mod net;
pub mod raw_udp;
pub mod visca_ip;

use crate::error::{Error, ErrorKind, Result};
use crate::ptz::Protocol;
use std::fmt;
use std::str::FromStr;
use std::time::{Duration, Instant};

/// A byte link to one pan unit.
pub trait Link: Send + fmt::Debug {
    /// Writes all of `bytes` (one protocol message), waiting at most
    /// `timeout` in total.
    fn write_all(&mut self, bytes: &[u8], timeout: Duration) -> Result<()>;

    /// Reads what is available into `buf`, waiting until `deadline` for the
    /// first byte. `Ok(0)` means nothing arrived by the deadline.
    fn read_until(&mut self, buf: &mut [u8], deadline: Instant) -> Result<usize>;

    /// Whether the unit may sit on a VISCA daisy chain behind this link (a
    /// serial line, or a serial server passing bytes through), so that
    /// Address Set numbers it. VISCA over IP has one camera per address.
    fn chained(&self) -> bool {
        true
    }
}

impl Link for crate::serial::SerialLink {
    fn write_all(&mut self, bytes: &[u8], timeout: Duration) -> Result<()> {
        crate::serial::SerialLink::write_all(self, bytes, timeout)
    }

    fn read_until(&mut self, buf: &mut [u8], deadline: Instant) -> Result<usize> {
        crate::serial::SerialLink::read_until(self, buf, deadline)
    }
}

/// A network transport, named by its URL scheme.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Scheme {
    /// Sony VISCA over IP: UDP with an 8-byte header (payload type, length,
    /// sequence number); port 52381 unless given.
    ViscaIp,
    /// Raw VISCA packets over TCP (PTZOptics and clones, often port 5678).
    ViscaTcp,
    /// Raw VISCA packets over UDP, one packet a datagram (often port 1259).
    ViscaUdp,
    /// Pelco-D frames over TCP, as a serial-to-Ethernet server passes them.
    PelcoDTcp,
}

/// Every scheme, for messages and parsing.
pub const SCHEMES: [Scheme; 4] = [
    Scheme::ViscaIp,
    Scheme::ViscaTcp,
    Scheme::ViscaUdp,
    Scheme::PelcoDTcp,
];

/// The UDP port Sony cameras take VISCA over IP on.
pub const VISCA_IP_PORT: u16 = 52381;

impl Scheme {
    /// The URL scheme.
    pub fn as_str(self) -> &'static str {
        match self {
            Scheme::ViscaIp => "visca-ip",
            Scheme::ViscaTcp => "visca-tcp",
            Scheme::ViscaUdp => "visca-udp",
            Scheme::PelcoDTcp => "pelco-d-tcp",
        }
    }

    /// The protocol spoken over it.
    pub fn protocol(self) -> Protocol {
        match self {
            Scheme::PelcoDTcp => Protocol::PelcoD,
            Scheme::ViscaIp | Scheme::ViscaTcp | Scheme::ViscaUdp => Protocol::Visca,
        }
    }

    /// The port used where the URL names none; only VISCA over IP has a
    /// fixed one.
    pub fn default_port(self) -> Option<u16> {
        match self {
            Scheme::ViscaIp => Some(VISCA_IP_PORT),
            _ => None,
        }
    }

    /// Whether the transport is UDP (datagrams) rather than a TCP stream.
    pub fn is_udp(self) -> bool {
        matches!(self, Scheme::ViscaIp | Scheme::ViscaUdp)
    }
}

impl fmt::Display for Scheme {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Scheme {
    type Err = String;
    fn from_str(s: &str) -> Result<Scheme, String> {
        SCHEMES
            .iter()
            .copied()
            .find(|scheme| scheme.as_str().eq_ignore_ascii_case(s))
            .ok_or_else(|| {
                let names: Vec<_> = SCHEMES.iter().map(|s| s.as_str()).collect();
                format!("unknown transport {s:?}: use one of {}", names.join(", "))
            })
    }
}

/// Where a pan unit is: a serial port, or a host and port on the network.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Endpoint {
    /// A tty path, e.g. `/dev/ttyUSB0`.
    Serial(String),
    /// `SCHEME://HOST[:PORT]`; the host is a name or an address (IPv6 in
    /// brackets) and is resolved when the link opens.
    Net {
        /// The transport.
        scheme: Scheme,
        /// Host name or address, without brackets.
        host: String,
        /// The port.
        port: u16,
    },
}

impl Endpoint {
    /// Parses a tty path or a URL; the message says what is wrong with it.
    pub fn parse(text: &str) -> Result<Endpoint, String> {
        let text = text.trim();
        let Some((scheme, rest)) = text.split_once("://") else {
            if text.is_empty() {
                return Err("the pan unit's address is empty: give a tty path or a URL such as visca-ip://HOST".to_string());
            }
            return Ok(Endpoint::Serial(text.to_string()));
        };
        let scheme: Scheme = scheme.parse()?;
        let authority = rest.strip_suffix('/').unwrap_or(rest);
        if authority.contains('/') || authority.contains('?') || authority.contains('@') {
            return Err(format!(
                "{text}: a pan unit URL is {scheme}://HOST:PORT, without a path, query or user"
            ));
        }
        let (host, port) = split_host_port(authority).map_err(|m| format!("{text}: {m}"))?;
        let port = match (port, scheme.default_port()) {
            (Some(port), _) | (None, Some(port)) => port,
            (None, None) => {
                return Err(format!(
                    "{text}: {scheme} has no standard port; give one, as in {scheme}://{host}:PORT"
                ));
            }
        };
        if port == 0 {
            return Err(format!("{text}: port 0 is not a port to connect to"));
        }
        Ok(Endpoint::Net {
            scheme,
            host: host.to_string(),
            port,
        })
    }

    /// A URL, not a tty path.
    pub fn is_network(&self) -> bool {
        matches!(self, Endpoint::Net { .. })
    }

    /// The protocol the URL's scheme sets; `None` for a tty path.
    pub fn protocol(&self) -> Option<Protocol> {
        match self {
            Endpoint::Serial(_) => None,
            Endpoint::Net { scheme, .. } => Some(scheme.protocol()),
        }
    }

    /// Refuses a protocol that contradicts the URL's scheme.
    pub fn check_protocol(&self, protocol: Protocol) -> Result<(), String> {
        match self {
            Endpoint::Net { scheme, .. } if scheme.protocol() != protocol => Err(format!(
                "{self} speaks {}, but the protocol is set to {protocol}; drop the protocol setting or make it {}",
                scheme.protocol(),
                scheme.protocol()
            )),
            _ => Ok(()),
        }
    }
}

impl fmt::Display for Endpoint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Endpoint::Serial(path) => f.write_str(path),
            Endpoint::Net { scheme, host, port } if host.contains(':') => {
                write!(f, "{scheme}://[{host}]:{port}")
            }
            Endpoint::Net { scheme, host, port } => write!(f, "{scheme}://{host}:{port}"),
        }
    }
}

impl FromStr for Endpoint {
    type Err = String;
    fn from_str(s: &str) -> Result<Endpoint, String> {
        Endpoint::parse(s)
    }
}

/// `HOST`, `HOST:PORT`, `[V6]` or `[V6]:PORT`.
fn split_host_port(authority: &str) -> Result<(&str, Option<u16>), String> {
    let (host, port) = if let Some(rest) = authority.strip_prefix('[') {
        let (host, after) = rest
            .split_once(']')
            .ok_or("an IPv6 address needs its closing ]")?;
        match after {
            "" => (host, None),
            _ => match after.strip_prefix(':') {
                Some(port) => (host, Some(port)),
                None => return Err(format!("unexpected {after:?} after the address")),
            },
        }
    } else {
        match authority.rsplit_once(':') {
            Some((host, _)) if host.contains(':') => {
                return Err("put an IPv6 address in brackets, as in [::1]:5678".to_string());
            }
            Some((host, port)) => (host, Some(port)),
            None => (authority, None),
        }
    };
    if host.is_empty() {
        return Err("the host is empty".to_string());
    }
    let port = port
        .map(|p| {
            p.parse::<u16>()
                .map_err(|_| format!("port {p:?} is not a number 1..=65535"))
        })
        .transpose()?;
    Ok((host, port))
}

/// Opens the link to the unit at `address` (a tty path or a URL): a serial
/// port at `baud`, or a socket to the resolved host. `reply_timeout` bounds
/// the TCP connect and paces VISCA-over-IP retransmissions.
pub fn open(address: &str, baud: u32, reply_timeout: Duration) -> Result<Box<dyn Link>> {
    let endpoint = Endpoint::parse(address).map_err(|m| Error::new(ErrorKind::InvalidInput, m))?;
    match endpoint {
        Endpoint::Serial(path) => Ok(Box::new(crate::serial::SerialLink::open(&path, baud)?)),
        Endpoint::Net { scheme, host, port } => net::open(scheme, &host, port, reply_timeout),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn net(scheme: Scheme, host: &str, port: u16) -> Endpoint {
        Endpoint::Net {
            scheme,
            host: host.to_string(),
            port,
        }
    }

    #[test]
    fn paths_and_urls_parse() {
        assert_eq!(
            Endpoint::parse("/dev/ttyUSB0").unwrap(),
            Endpoint::Serial("/dev/ttyUSB0".into())
        );
        assert_eq!(
            Endpoint::parse("visca-ip://cam.local").unwrap(),
            net(Scheme::ViscaIp, "cam.local", 52381)
        );
        assert_eq!(
            Endpoint::parse("VISCA-IP://10.0.0.5:1000/").unwrap(),
            net(Scheme::ViscaIp, "10.0.0.5", 1000)
        );
        assert_eq!(
            Endpoint::parse("visca-tcp://[fe80::1]:5678").unwrap(),
            net(Scheme::ViscaTcp, "fe80::1", 5678)
        );
        assert_eq!(
            Endpoint::parse("pelco-d-tcp://serial-server:4001").unwrap(),
            net(Scheme::PelcoDTcp, "serial-server", 4001)
        );
        assert_eq!(
            Endpoint::parse("visca-udp://127.0.0.1:1259").unwrap(),
            net(Scheme::ViscaUdp, "127.0.0.1", 1259)
        );
    }

    #[test]
    fn bad_urls_say_what_is_wrong() {
        let cases = [
            ("visca-tcp://cam", "no standard port"),
            ("morse://cam:1", "unknown transport"),
            ("visca-ip://:52381", "host is empty"),
            ("visca-ip://cam:99999", "not a number"),
            ("visca-ip://cam:0", "port 0"),
            ("visca-ip://fe80::1", "brackets"),
            ("visca-ip://[fe80::1", "closing ]"),
            ("visca-ip://cam/path", "without a path"),
            ("", "empty"),
        ];
        for (text, want) in cases {
            let e = Endpoint::parse(text).unwrap_err();
            assert!(e.contains(want), "{text}: {e}");
            assert!(!e.contains('\n'));
        }
    }

    #[test]
    fn display_round_trips() {
        for text in [
            "visca-ip://cam:52381",
            "visca-tcp://[::1]:5678",
            "pelco-d-tcp://10.1.2.3:4001",
            "/dev/ttyS1",
        ] {
            let endpoint = Endpoint::parse(text).unwrap();
            assert_eq!(endpoint.to_string(), text);
            assert_eq!(Endpoint::parse(&endpoint.to_string()).unwrap(), endpoint);
        }
    }

    #[test]
    fn the_scheme_sets_the_protocol() {
        let ip = Endpoint::parse("visca-ip://cam").unwrap();
        assert_eq!(ip.protocol(), Some(Protocol::Visca));
        ip.check_protocol(Protocol::Visca).unwrap();
        let e = ip.check_protocol(Protocol::PelcoD).unwrap_err();
        assert!(e.contains("speaks visca"), "{e}");
        let pelco = Endpoint::parse("pelco-d-tcp://cam:1").unwrap();
        assert!(pelco.check_protocol(Protocol::Visca).is_err());
        let tty = Endpoint::parse("/dev/ttyUSB0").unwrap();
        assert_eq!(tty.protocol(), None);
        tty.check_protocol(Protocol::PelcoD).unwrap();
        tty.check_protocol(Protocol::Visca).unwrap();
    }

    #[test]
    fn schemes_parse_and_print() {
        for scheme in SCHEMES {
            assert_eq!(scheme.as_str().parse::<Scheme>(), Ok(scheme));
        }
        assert!("visca".parse::<Scheme>().is_err());
    }
}
