//! MQTT (off by default): availability with a last will, Frigate-shaped
//! events, retained lens health and state, the latest snapshot, the latest
//! restored frame for a Home Assistant camera, and HA discovery.
//!
//! Never in capture's way: publishing is `try_publish` into rumqttc's
//! bounded request queue (`mqtt.queue`); what does not fit is dropped and
//! counted. The connection is driven by its own task, which reconnects with
//! a back-off and says clearly when the broker refuses the login.

use super::config::MqttConfig;
use crate::events::{EventMessage, LensHealth};
use rumqttc::{
    AsyncClient, ConnectReturnCode, ConnectionError, Event, EventLoop, LastWill, MqttOptions,
    Outgoing, Packet, Publish, QoS, Request, TlsConfiguration, Transport,
};
use serde_json::json;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tracing::{error, info, warn};

/// The topics of one camera.
#[derive(Debug, Clone, PartialEq)]
pub struct Topics {
    pub available: String,
    pub events: String,
    pub lens: String,
    pub state: String,
    pub snapshot: String,
    pub motion: String,
    pub frame: String,
}

impl Topics {
    pub fn new(prefix: &str, camera: &str) -> Topics {
        let cam = |leaf: &str| format!("{prefix}/{camera}/{leaf}");
        Topics {
            available: format!("{prefix}/available"),
            events: cam("events"),
            lens: cam("lens"),
            state: cam("state"),
            snapshot: cam("snapshot"),
            motion: cam("motion"),
            frame: cam("frame"),
        }
    }
}

/// Home Assistant discovery: `(topic, payload)` of each entity, one device
/// per camera. HA requires `state_topic` of a sensor and a binary sensor
/// and `topic` of a camera; `unique_id` and `device.identifiers` group
/// them into one device.
pub fn discovery(
    discovery_prefix: &str,
    camera: &str,
    topics: &Topics,
) -> Vec<(String, serde_json::Value)> {
    let node = format!("wiperd_{camera}");
    let device = json!({
        "identifiers": [node.clone()],
        "name": format!("wiperd {camera}"),
        "manufacturer": "wiperd",
        "model": "Virtual Wiper",
        "sw_version": env!("CARGO_PKG_VERSION"),
    });
    let common = |name: &str, object: &str| {
        json!({
            "name": name,
            "unique_id": format!("{node}_{object}"),
            "object_id": format!("{node}_{object}"),
            "availability_topic": topics.available,
            "payload_available": "online",
            "payload_not_available": "offline",
            "device": device.clone(),
        })
    };
    let with = |mut base: serde_json::Value, extra: serde_json::Value| {
        if let (Some(b), Some(e)) = (base.as_object_mut(), extra.as_object()) {
            b.extend(e.clone());
        }
        base
    };
    let topic = |component: &str, object: &str| {
        format!("{discovery_prefix}/{component}/{node}/{object}/config")
    };
    vec![
        (
            topic("binary_sensor", "motion"),
            with(
                common("Motion", "motion"),
                json!({
                    "state_topic": topics.motion,
                    "payload_on": "ON",
                    "payload_off": "OFF",
                    "device_class": "motion",
                }),
            ),
        ),
        (
            topic("sensor", "lens_coverage"),
            with(
                common("Lens coverage", "lens_coverage"),
                json!({
                    "state_topic": topics.lens,
                    "value_template": "{{ (value_json.coverage * 100) | round(2) }}",
                    "unit_of_measurement": "%",
                    "state_class": "measurement",
                    "icon": "mdi:water",
                    "json_attributes_topic": topics.lens,
                }),
            ),
        ),
        (
            topic("binary_sensor", "needs_cleaning"),
            with(
                common("Lens needs cleaning", "needs_cleaning"),
                json!({
                    "state_topic": topics.lens,
                    "value_template": "{{ 'ON' if value_json.needs_cleaning else 'OFF' }}",
                    "payload_on": "ON",
                    "payload_off": "OFF",
                    "device_class": "problem",
                }),
            ),
        ),
        (
            topic("camera", "restored"),
            with(
                common("Restored view", "restored"),
                json!({ "topic": topics.frame }),
            ),
        ),
    ]
}

/// The messages sent first on every connection: availability, discovery
/// and the latest retained state, so a broker that restarted (and lost
/// its retained messages) has them again.
#[derive(Debug, Default)]
struct Retained {
    messages: Vec<(String, Vec<u8>)>,
}

impl Retained {
    fn set(&mut self, topic: &str, payload: Vec<u8>) {
        match self.messages.iter_mut().find(|(t, _)| t == topic) {
            Some(slot) => slot.1 = payload,
            None => self.messages.push((topic.to_string(), payload)),
        }
    }
}

/// The publishing side, used by the events stage's thread.
#[derive(Debug)]
pub struct Mqtt {
    client: AsyncClient,
    pub topics: Topics,
    qos: QoS,
    retained: Arc<Mutex<Retained>>,
    dropped: Arc<AtomicU64>,
    drop_log: Mutex<Option<Instant>>,
}

/// Why MQTT could not start.
#[derive(Debug, thiserror::Error)]
pub enum MqttError {
    #[error("mqtt.password_file {0}: cannot read it: {1}")]
    PasswordFile(String, std::io::Error),
    #[error("mqtt.ca_file {0}: {1}")]
    CaFile(String, String),
    #[error("mqtt.tls: needs mqtt.ca_file")]
    NoCaFile,
}

impl MqttError {
    pub fn kind(&self) -> &'static str {
        match self {
            MqttError::PasswordFile(..) => "password_file",
            MqttError::CaFile(..) | MqttError::NoCaFile => "tls",
        }
    }
}

fn qos_of(level: u8) -> QoS {
    match level {
        0 => QoS::AtMostOnce,
        1 => QoS::AtLeastOnce,
        _ => QoS::ExactlyOnce,
    }
}

/// The first line of a password file, without its line end.
pub fn read_password(path: &std::path::Path) -> std::io::Result<String> {
    let text = std::fs::read_to_string(path)?;
    Ok(text.lines().next().unwrap_or("").to_string())
}

fn tls_config(ca_file: &std::path::Path) -> Result<TlsConfiguration, MqttError> {
    use rustls::pki_types::CertificateDer;
    use rustls::pki_types::pem::PemObject;
    let name = ca_file.display().to_string();
    let fail = |m: String| MqttError::CaFile(name.clone(), m);
    let mut roots = rustls::RootCertStore::empty();
    let certs = CertificateDer::pem_file_iter(ca_file).map_err(|e| fail(e.to_string()))?;
    for cert in certs {
        roots
            .add(cert.map_err(|e| fail(e.to_string()))?)
            .map_err(|e| fail(e.to_string()))?;
    }
    if roots.is_empty() {
        return Err(fail("no PEM certificate in it".to_string()));
    }
    // ring, not aws-lc: no C toolchain beyond cc, and a smaller build; it
    // offers no post-quantum key exchange, hence the deprecation.
    #[allow(deprecated)]
    let provider = rustls::crypto::ring::default_provider();
    let config = rustls::ClientConfig::builder_with_provider(Arc::new(provider))
        .with_safe_default_protocol_versions()
        .map_err(|e| fail(e.to_string()))?
        .with_root_certificates(roots)
        .with_no_client_auth();
    Ok(TlsConfiguration::Rustls(Arc::new(config)))
}

/// The largest message sent: a restored frame as JPEG.
const MAX_PACKET_BYTES: usize = 8 << 20;

impl Mqtt {
    /// Connects in the background (on the current tokio runtime).
    pub fn start(
        cfg: &MqttConfig,
        camera: &str,
    ) -> Result<(Mqtt, tokio::task::JoinHandle<()>), MqttError> {
        let topics = Topics::new(&cfg.prefix, camera);
        let qos = qos_of(cfg.qos);
        let mut options = MqttOptions::new(&cfg.client_id, &cfg.host, cfg.port);
        options
            .set_keep_alive(Duration::from_secs(30))
            .set_max_packet_size(64 * 1024, MAX_PACKET_BYTES)
            .set_last_will(LastWill::new(&topics.available, "offline", qos, true));
        if let Some(user) = &cfg.username {
            let password = match &cfg.password_file {
                Some(path) => read_password(path)
                    .map_err(|e| MqttError::PasswordFile(path.display().to_string(), e))?,
                None => String::new(),
            };
            options.set_credentials(user, password);
        }
        if cfg.tls {
            let ca = cfg.ca_file.as_deref().ok_or(MqttError::NoCaFile)?;
            options.set_transport(Transport::tls_with_config(tls_config(ca)?));
        }
        let (client, eventloop) = AsyncClient::new(options, cfg.queue.max(1));
        let retained = Arc::new(Mutex::new(Retained::default()));
        {
            let mut r = retained.lock().unwrap();
            r.set(&topics.available, b"online".to_vec());
            if cfg.discovery {
                for (topic, payload) in discovery(&cfg.discovery_prefix, camera, &topics) {
                    r.set(&topic, payload.to_string().into_bytes());
                }
            }
        }
        let dropped = Arc::new(AtomicU64::new(0));
        let driver = Driver {
            broker: format!("{}:{}", cfg.host, cfg.port),
            qos,
            retained: retained.clone(),
            dropped: dropped.clone(),
        };
        let task = tokio::spawn(driver.run(eventloop));
        Ok((
            Mqtt {
                client,
                topics,
                qos,
                retained,
                dropped,
                drop_log: Mutex::new(None),
            },
            task,
        ))
    }

    /// Messages dropped so far (queue full while the broker was away, or
    /// lost with the connection).
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    fn publish(&self, topic: &str, retain: bool, payload: Vec<u8>) {
        if retain {
            self.retained.lock().unwrap().set(topic, payload.clone());
        }
        if self
            .client
            .try_publish(topic, self.qos, retain, payload)
            .is_err()
        {
            let n = self.dropped.fetch_add(1, Ordering::Relaxed) + 1;
            let mut last = self.drop_log.lock().unwrap();
            let now = Instant::now();
            if last.is_none_or(|t| now.duration_since(t) >= Duration::from_secs(30)) {
                *last = Some(now);
                warn!(
                    event = "mqtt_dropped",
                    total = n,
                    "MQTT queue full (broker unreachable?): dropping messages, still capturing"
                );
            }
        }
    }

    pub fn event(&self, message: &EventMessage) {
        self.publish(
            &self.topics.events,
            false,
            serde_json::to_vec(message).unwrap_or_default(),
        );
    }

    pub fn lens(&self, health: &LensHealth) {
        self.publish(
            &self.topics.lens,
            true,
            serde_json::to_vec(health).unwrap_or_default(),
        );
    }

    /// `running`, `camera_lost` or `pan_unit_lost`.
    pub fn state(&self, state: &str) {
        self.publish(&self.topics.state, true, state.as_bytes().to_vec());
    }

    pub fn motion(&self, on: bool) {
        self.publish(
            &self.topics.motion,
            true,
            if on { "ON" } else { "OFF" }.into(),
        );
    }

    /// The latest event snapshot (JPEG crop).
    pub fn snapshot(&self, jpeg: Vec<u8>) {
        self.publish(&self.topics.snapshot, true, jpeg);
    }

    /// The latest restored frame (JPEG), for the HA camera.
    pub fn frame(&self, jpeg: Vec<u8>) {
        self.publish(&self.topics.frame, false, jpeg);
    }

    /// Says `offline` and disconnects; the driver task then ends.
    pub fn close(&self) {
        let _ = self
            .client
            .try_publish(&self.topics.available, self.qos, true, "offline");
        let _ = self.client.try_disconnect();
    }
}

/// The connection's task.
#[derive(Debug)]
struct Driver {
    broker: String,
    qos: QoS,
    retained: Arc<Mutex<Retained>>,
    dropped: Arc<AtomicU64>,
}

const BACKOFF_FIRST: Duration = Duration::from_secs(1);
const BACKOFF_LONGEST: Duration = Duration::from_secs(30);

impl Driver {
    async fn run(self, mut eventloop: EventLoop) {
        let mut backoff = BACKOFF_FIRST;
        let mut connected = false;
        let mut refused_said = false;
        let mut down_said = false;
        loop {
            let pending_before = eventloop.pending.len();
            match eventloop.poll().await {
                Ok(Event::Incoming(Packet::ConnAck(ack))) => {
                    // A new session drops what was pending from the last.
                    if !ack.session_present && pending_before > 0 {
                        self.dropped
                            .fetch_add(pending_before as u64, Ordering::Relaxed);
                    }
                    let hello = self.retained.lock().unwrap().messages.clone();
                    for (topic, payload) in hello.into_iter().rev() {
                        let mut p = Publish::new(topic, self.qos, payload);
                        p.retain = true;
                        eventloop.pending.push_front(Request::Publish(p));
                    }
                    info!(event = "mqtt_connected", broker = %self.broker, dropped = self.dropped.load(Ordering::Relaxed), "connected to the MQTT broker");
                    connected = true;
                    refused_said = false;
                    down_said = false;
                    backoff = BACKOFF_FIRST;
                }
                Ok(Event::Outgoing(Outgoing::Disconnect)) => return,
                Ok(_) => {}
                Err(ConnectionError::ConnectionRefused(code)) => {
                    if !refused_said {
                        refused_said = true;
                        match code {
                            ConnectReturnCode::BadUserNamePassword
                            | ConnectReturnCode::NotAuthorized => error!(
                                event = "mqtt_login_refused",
                                broker = %self.broker,
                                "MQTT broker {} refused the login ({code:?}): check mqtt.username and the password in mqtt.password_file",
                                self.broker
                            ),
                            _ => {
                                error!(event = "mqtt_refused", broker = %self.broker, "MQTT broker {} refused the connection ({code:?}): check mqtt.client_id and the broker's settings", self.broker)
                            }
                        }
                    }
                    connected = false;
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(BACKOFF_LONGEST);
                }
                Err(ConnectionError::RequestsDone) => return,
                Err(e) => {
                    if connected || !down_said {
                        down_said = true;
                        warn!(event = "mqtt_down", broker = %self.broker, error = %e, "MQTT broker {} unreachable: retrying with back-off up to {}s, still capturing", self.broker, BACKOFF_LONGEST.as_secs());
                    }
                    connected = false;
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(BACKOFF_LONGEST);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn discovery_has_the_keys_home_assistant_requires() {
        let topics = Topics::new("wiperd", "porch");
        let configs = discovery("homeassistant", "porch", &topics);
        assert_eq!(configs.len(), 4);
        for (topic, payload) in &configs {
            assert!(
                topic.starts_with("homeassistant/") && topic.ends_with("/config"),
                "{topic}"
            );
            let component = topic.split('/').nth(1).unwrap();
            let required = if component == "camera" {
                "topic"
            } else {
                "state_topic"
            };
            assert!(payload[required].is_string(), "{topic} lacks {required}");
            assert_eq!(payload["availability_topic"], "wiperd/available");
            assert_eq!(payload["device"]["identifiers"][0], "wiperd_porch");
            assert!(
                payload["unique_id"]
                    .as_str()
                    .unwrap()
                    .starts_with("wiperd_porch_")
            );
        }
        let ids: std::collections::HashSet<_> = configs
            .iter()
            .map(|(_, p)| p["unique_id"].to_string())
            .collect();
        assert_eq!(ids.len(), 4);
        assert_eq!(configs[3].1["topic"], "wiperd/porch/frame");
    }

    #[test]
    fn topics_follow_the_prefix_and_camera() {
        let t = Topics::new("home/wiperd", "cam-1");
        assert_eq!(t.available, "home/wiperd/available");
        assert_eq!(t.events, "home/wiperd/cam-1/events");
        assert_eq!(t.lens, "home/wiperd/cam-1/lens");
    }

    #[test]
    fn a_retained_topic_keeps_only_its_latest_payload() {
        let mut r = Retained::default();
        r.set("a", b"1".to_vec());
        r.set("b", b"2".to_vec());
        r.set("a", b"3".to_vec());
        assert_eq!(
            r.messages,
            vec![("a".into(), b"3".to_vec()), ("b".into(), b"2".to_vec())]
        );
    }
}
