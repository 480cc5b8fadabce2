//! Events, lens health, MQTT and hooks (issue 15) with real parts: a real
//! mosquitto broker on a free loopback port with its own config, read by
//! mosquitto_sub, and `wiperd --simulate` as a process.

// The daemon tests' fast simulated rig, with one walker.
use super::daemon::SIM_TOML;
use std::io::Read;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const WIPERD: &str = env!("CARGO_BIN_EXE_wiperd");

fn tool(name: &str) -> PathBuf {
    for dir in ["/usr/sbin", "/usr/bin", "/usr/local/sbin", "/usr/local/bin"] {
        let p = Path::new(dir).join(name);
        if p.exists() {
            return p;
        }
    }
    panic!(
        "{name} not found: run deploy/build-deps.sh (it installs mosquitto and mosquitto-clients)"
    );
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A mosquitto of our own (not the system service).
struct Broker {
    child: Child,
    port: u16,
    conf: PathBuf,
}

impl Broker {
    fn start(dir: &Path, port: u16, extra: &str) -> Broker {
        let conf = dir.join(format!("mosquitto-{port}.conf"));
        std::fs::write(
            &conf,
            format!("listener {port} 127.0.0.1\npersistence false\n{extra}\n"),
        )
        .unwrap();
        let mut broker = Broker {
            child: Command::new(tool("mosquitto"))
                .arg("-c")
                .arg(&conf)
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .unwrap(),
            port,
            conf,
        };
        broker.wait_listening();
        broker
    }

    fn wait_listening(&mut self) {
        let start = Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", self.port)).is_err() {
            assert!(
                self.child.try_wait().unwrap().is_none(),
                "mosquitto exited (config {})",
                self.conf.display()
            );
            assert!(
                start.elapsed() < Duration::from_secs(10),
                "mosquitto not listening"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn stop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Broker {
    fn drop(&mut self) {
        self.stop();
    }
}

/// `mosquitto_sub` writing `retained|topic|payload` lines to a file; the
/// binary topics (frame, snapshot) as their length only.
struct Sub {
    child: Child,
    file: PathBuf,
}

impl Sub {
    /// Returns once the broker delivers to it: a probe topic of its own
    /// (outside `wiperd/#`) is published until it comes back, so that
    /// nothing wiperd says afterwards can arrive before the subscription.
    fn start(dir: &Path, port: u16, name: &str, args: &[&str]) -> Sub {
        let file = dir.join(format!("{name}.txt"));
        let out = std::fs::File::create(&file).unwrap();
        let probe = format!("wiperd-probe/{name}");
        let child = Command::new(tool("mosquitto_sub"))
            .args(["-h", "127.0.0.1", "-p", &port.to_string()])
            .args(args)
            .args(["-t", &probe])
            .stdout(out)
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let sub = Sub { child, file };
        let start = Instant::now();
        while !sub.lines().iter().any(|l| l.contains(&probe)) {
            assert!(
                start.elapsed() < Duration::from_secs(20),
                "mosquitto_sub {name} never subscribed"
            );
            let _ = Command::new(tool("mosquitto_pub"))
                .args(["-h", "127.0.0.1", "-p", &port.to_string()])
                .args(["-t", &probe, "-m", "ready"])
                .status();
            std::thread::sleep(Duration::from_millis(50));
        }
        sub
    }

    /// Everything but the images, `retained|topic|payload` a line.
    fn text(dir: &Path, port: u16, name: &str) -> Sub {
        Sub::start(
            dir,
            port,
            name,
            &[
                "-v",
                "-F",
                "%r|%t|%p",
                "-t",
                "wiperd/#",
                "-t",
                "homeassistant/#",
                "-T",
                "wiperd/+/frame",
                "-T",
                "wiperd/+/snapshot",
            ],
        )
    }

    fn lines(&self) -> Vec<String> {
        let mut s = String::new();
        std::fs::File::open(&self.file)
            .unwrap()
            .read_to_string(&mut s)
            .unwrap();
        s.lines().map(str::to_string).collect()
    }

    fn wait_for(&self, what: &str, timeout: Duration, found: impl Fn(&[String]) -> bool) {
        let start = Instant::now();
        while !found(&self.lines()) {
            assert!(
                start.elapsed() < timeout,
                "no {what} in {:#?}",
                self.lines()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Sub {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `(retained, topic, payload)` of a line.
fn split(line: &str) -> Option<(bool, &str, &str)> {
    let mut parts = line.splitn(3, '|');
    let retained = parts.next()? == "1";
    Some((retained, parts.next()?, parts.next()?))
}

fn payloads<'a>(lines: &'a [String], topic: &str) -> Vec<&'a str> {
    lines
        .iter()
        .filter_map(|l| split(l))
        .filter(|(_, t, _)| *t == topic)
        .map(|(_, _, p)| p)
        .collect()
}

/// The first `count` messages a new subscriber to `topic` gets (retained
/// ones first), as `retained|topic|payload`.
fn retained(port: u16, topic: &str, count: usize) -> Vec<String> {
    let out = Command::new(tool("mosquitto_sub"))
        .args(["-h", "127.0.0.1", "-p", &port.to_string(), "-W", "5"])
        .args(["-C", &count.to_string(), "-F", "%r|%t|%p", "-t", topic])
        .output()
        .unwrap();
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(str::to_string)
        .collect()
}

fn write_config(dir: &Path, extra: &str) -> PathBuf {
    let path = dir.join("wiperd.toml");
    std::fs::write(&path, format!("{SIM_TOML}\n{extra}")).unwrap();
    path
}

fn mqtt_section(port: u16, extra: &str) -> String {
    format!("[mqtt]\nenabled = true\nhost = \"127.0.0.1\"\nport = {port}\n{extra}\n")
}

fn wiperd(config: &Path, out: &Path, cycles: Option<u32>) -> Command {
    let mut c = Command::new(WIPERD);
    c.arg("--simulate")
        .arg("--output")
        .arg(out)
        .arg("--config")
        .arg(config);
    if let Some(n) = cycles {
        c.args(["--cycles", &n.to_string()]);
    }
    c.stdout(Stdio::null());
    c
}

fn frames_written(out: &Path) -> usize {
    std::fs::read_to_string(out.join("frames.jsonl"))
        .unwrap_or_default()
        .lines()
        .count()
}

fn events_log(out: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(out.join("events.jsonl"))
        .unwrap_or_default()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// `type:id` of each message, to say briefly how two lists differ.
fn kinds(messages: &[serde_json::Value]) -> String {
    let kind = |m: &serde_json::Value| {
        format!(
            "{}:{}",
            m["type"].as_str().unwrap_or("?"),
            m["after"]["id"].as_str().unwrap_or("?")
        )
    };
    let all: Vec<String> = messages.iter().map(kind).collect();
    format!("{} [{}]", all.len(), all.join(" "))
}

/// new, then update(s), then end, all of one id: the first event that
/// went all the way.
fn one_whole_event(messages: &[serde_json::Value]) -> Option<String> {
    let ids: Vec<String> = messages
        .iter()
        .filter(|m| m["type"] == "new")
        .map(|m| m["after"]["id"].as_str().unwrap().to_string())
        .collect();
    ids.into_iter().find(|id| {
        let kinds: Vec<&str> = messages
            .iter()
            .filter(|m| m["after"]["id"] == id.as_str())
            .map(|m| m["type"].as_str().unwrap())
            .collect();
        kinds.first() == Some(&"new")
            && kinds.last() == Some(&"end")
            && kinds.contains(&"update")
            && kinds.iter().filter(|&&k| k == "new" || k == "end").count() == 2
    })
}

#[test]
fn mqtt_shows_availability_discovery_lens_and_a_walkers_event() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let _broker = Broker::start(dir.path(), port, "allow_anonymous true");
    let sub = Sub::text(dir.path(), port, "sub");
    let snap = Sub::start(
        dir.path(),
        port,
        "snap",
        &["-F", "%t %l", "-t", "wiperd/+/snapshot"],
    );
    let out = dir.path().join("out");
    // A queue that holds the whole run: what is checked here is what is
    // published, not what a full queue drops (that has its own test), and a
    // loaded machine can hold the client back for a while.
    let config = write_config(dir.path(), &mqtt_section(port, "queue = 10000"));
    let result = wiperd(&config, &out, Some(40)).output().unwrap();
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert!(result.status.success(), "{stderr}");
    assert!(!stderr.contains("mqtt_dropped"), "{stderr}");
    sub.wait_for("offline", Duration::from_secs(10), |l| {
        payloads(l, "wiperd/available").last() == Some(&"offline")
    });
    let lines = sub.lines();

    // Availability: online (retained), then offline as it stopped.
    let available = payloads(&lines, "wiperd/available");
    assert_eq!(available.first(), Some(&"online"), "{lines:#?}");
    // Discovery: four entities of one device, with what HA requires.
    let configs: Vec<(String, serde_json::Value)> = lines
        .iter()
        .filter_map(|l| split(l))
        .filter(|(_, t, _)| t.starts_with("homeassistant/") && t.ends_with("/config"))
        .map(|(_, t, p)| (t.to_string(), serde_json::from_str(p).unwrap()))
        .collect();
    // Retained: a client arriving after the run still reads them.
    let late = retained(port, "homeassistant/#", 4);
    assert_eq!(late.len(), 4, "{late:?}");
    assert!(
        late.iter().all(|l| l.starts_with("1|homeassistant/")),
        "{late:?}"
    );
    let components: Vec<&str> = configs
        .iter()
        .map(|(t, _)| t.split('/').nth(1).unwrap())
        .collect();
    assert_eq!(
        components.iter().filter(|&&c| c == "binary_sensor").count(),
        2,
        "{components:?}"
    );
    assert_eq!(components.iter().filter(|&&c| c == "sensor").count(), 1);
    assert_eq!(components.iter().filter(|&&c| c == "camera").count(), 1);
    for (topic, c) in &configs {
        let required = if topic.contains("/camera/") {
            "topic"
        } else {
            "state_topic"
        };
        assert!(
            c[required].as_str().unwrap().starts_with("wiperd/camera/"),
            "{topic}: {c}"
        );
        assert_eq!(c["device"]["identifiers"][0], "wiperd_camera");
        assert!(c["unique_id"].is_string());
    }
    // Lens health, retained.
    let lens = payloads(&lines, "wiperd/camera/lens");
    let health: serde_json::Value =
        serde_json::from_str(lens.last().expect("lens health")).unwrap();
    assert!(health["coverage"].as_f64().unwrap() > 0.0, "{health}");
    assert!(health["drops"].as_u64().unwrap() + health["mud"].as_u64().unwrap() > 0);
    assert_eq!(health["needs_cleaning"], false);
    // The walker: new -> update -> end of one id, Frigate-shaped.
    let events: Vec<serde_json::Value> = payloads(&lines, "wiperd/camera/events")
        .iter()
        .map(|p| serde_json::from_str(p).unwrap())
        .collect();
    let id = one_whole_event(&events).unwrap_or_else(|| panic!("no whole event in {events:#?}"));
    let end = events
        .iter()
        .find(|m| m["type"] == "end" && m["after"]["id"] == id.as_str())
        .unwrap();
    assert_eq!(end["after"]["label"], "moving");
    assert!(
        end["after"]["end_time"].as_f64().unwrap() >= end["after"]["start_time"].as_f64().unwrap()
    );
    assert_eq!(end["after"]["box"].as_array().unwrap().len(), 4);
    // Its snapshot, on disk and over MQTT.
    let snapshot = &end["after"]["snapshot"];
    for key in ["crop", "frame"] {
        let file = out.join(snapshot[key].as_str().unwrap());
        let img = image::open(&file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
        assert!(img.width() > 0);
    }
    assert!(
        snap.lines()
            .iter()
            .any(|l| l.starts_with("wiperd/camera/snapshot "))
    );
    // events.jsonl says the same as MQTT.
    let logged = events_log(&out);
    assert_eq!(
        logged,
        events,
        "events.jsonl (left) and MQTT (right) differ: {} against {}",
        kinds(&logged),
        kinds(&events)
    );
}

#[test]
fn the_last_will_says_offline_after_kill_9() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let _broker = Broker::start(dir.path(), port, "allow_anonymous true");
    let sub = Sub::text(dir.path(), port, "sub");
    let out = dir.path().join("out");
    let config = write_config(dir.path(), &mqtt_section(port, ""));
    let mut child = wiperd(&config, &out, None)
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    sub.wait_for("online", Duration::from_secs(20), |l| {
        payloads(l, "wiperd/available") == ["online"]
    });
    child.kill().unwrap(); // SIGKILL: no goodbye from wiperd itself.
    child.wait().unwrap();
    sub.wait_for("the will", Duration::from_secs(10), |l| {
        payloads(l, "wiperd/available").last() == Some(&"offline")
    });
    // Retained: a client arriving later reads offline too.
    assert_eq!(
        retained(port, "wiperd/available", 1),
        ["1|wiperd/available|offline"]
    );
}

#[test]
fn drops_and_mud_alone_never_make_an_event() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let config = dir.path().join("wiperd.toml");
    let scene = "[simulate.scene]\nwalkers = 0\ndrops = 12\nmud = 6\n";
    std::fs::write(&config, SIM_TOML.replace("[simulate.scene]\n", scene)).unwrap();
    let result = wiperd(&config, &out, Some(30)).output().unwrap();
    assert!(
        result.status.success(),
        "{}",
        String::from_utf8_lossy(&result.stderr)
    );
    assert!(frames_written(&out) >= 30);
    assert_eq!(events_log(&out), Vec::<serde_json::Value>::new());
}

#[test]
fn a_wrong_password_is_one_clear_line_and_capture_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let passwords = dir.path().join("passwd");
    let made = Command::new(tool("mosquitto_passwd"))
        .arg("-c")
        .arg("-b")
        .arg(&passwords)
        .args(["wiperd", "right"])
        .status()
        .unwrap();
    assert!(made.success());
    let _broker = Broker::start(
        dir.path(),
        port,
        &format!(
            "allow_anonymous false\npassword_file {}",
            passwords.display()
        ),
    );
    let secret = dir.path().join("mqtt-password");
    std::fs::write(&secret, "wrong\n").unwrap();
    let out = dir.path().join("out");
    let config = write_config(
        dir.path(),
        &mqtt_section(
            port,
            &format!(
                "username = \"wiperd\"\npassword_file = \"{}\"",
                secret.display()
            ),
        ),
    );
    let result = wiperd(&config, &out, Some(8)).output().unwrap();
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert!(result.status.success(), "{stderr}");
    let refused: Vec<&str> = stderr
        .lines()
        .filter(|l| l.contains("refused the login"))
        .collect();
    assert_eq!(refused.len(), 1, "{stderr}");
    assert!(refused[0].contains("mqtt.password_file"), "{}", refused[0]);
    assert!(!stderr.contains("wrong"), "the password is in the log");
    assert!(frames_written(&out) >= 8);
}

#[test]
fn a_broker_restarted_mid_run_gets_the_messages_after_and_capture_never_pauses() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let mut broker = Broker::start(dir.path(), port, "allow_anonymous true");
    let out = dir.path().join("out");
    // A tiny queue, so that the time without a broker loses messages.
    let config = write_config(dir.path(), &mqtt_section(port, "queue = 2"));
    let log = std::fs::File::create(dir.path().join("wiperd.log")).unwrap();
    let mut child = wiperd(&config, &out, None).stderr(log).spawn().unwrap();
    {
        let sub = Sub::text(dir.path(), port, "before");
        sub.wait_for("online", Duration::from_secs(20), |l| {
            payloads(l, "wiperd/available") == ["online"]
        });
    }
    broker.stop();
    let before = frames_written(&out);
    std::thread::sleep(Duration::from_secs(4));
    let during = frames_written(&out) - before;
    assert!(
        during >= 4,
        "only {during} frames written while the broker was down"
    );
    let mut broker = Broker::start(dir.path(), port, "allow_anonymous true");
    let sub = Sub::text(dir.path(), port, "after");
    // Reconnected (back-off at most a few seconds here): availability and
    // discovery again, and lens health that is new since.
    sub.wait_for("online again", Duration::from_secs(30), |l| {
        payloads(l, "wiperd/available").contains(&"online")
            && payloads(l, "homeassistant/sensor/wiperd_camera/lens_coverage/config").len() == 1
    });
    // SAFETY: kill(2) on our own child's pid.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGTERM) }, 0);
    assert!(child.wait().unwrap().success());
    sub.wait_for("offline", Duration::from_secs(10), |l| {
        payloads(l, "wiperd/available").last() == Some(&"offline")
    });
    broker.stop();
    let stderr = std::fs::read_to_string(dir.path().join("wiperd.log")).unwrap();
    assert!(stderr.contains("mqtt_down"), "{stderr}");
    assert!(stderr.contains("mqtt_connected"), "{stderr}");
    let dropped = stderr
        .lines()
        .find(|l| l.contains("mqtt_summary"))
        .unwrap_or_else(|| panic!("no count of dropped messages in {stderr}"));
    assert!(dropped.contains("dropped="), "{dropped}");
}

#[test]
fn hooks_run_with_the_events_fields_in_their_environment() {
    let dir = tempfile::tempdir().unwrap();
    let record = dir.path().join("hooks");
    std::fs::create_dir(&record).unwrap();
    let script = dir.path().join("hook.sh");
    std::fs::write(
        &script,
        "#!/bin/sh\nenv | grep '^WIPERD_' | sort > \"$1/$WIPERD_HOOK.$WIPERD_EVENT_ID.env\"\n",
    )
    .unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&script, std::fs::Permissions::from_mode(0o755)).unwrap();
    let out = dir.path().join("out");
    let hook = format!("[\"{}\", \"{}\"]", script.display(), record.display());
    let config = write_config(
        dir.path(),
        &format!("[hooks]\non_event_start = {hook}\non_event_end = {hook}\n"),
    );
    let result = wiperd(&config, &out, Some(40)).output().unwrap();
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert!(result.status.success(), "{stderr}");
    let events = events_log(&out);
    let id = one_whole_event(&events).unwrap_or_else(|| panic!("no whole event in {events:#?}"));
    let read = |kind: &str| {
        std::fs::read_to_string(record.join(format!("{kind}.{id}.env")))
            .unwrap_or_else(|e| panic!("hook {kind} of {id}: {e}; {stderr}"))
    };
    let start = read("on_event_start");
    assert!(
        start.contains(&format!("WIPERD_EVENT_ID={id}\n")),
        "{start}"
    );
    assert!(start.contains("WIPERD_CAMERA=camera\n"));
    assert!(start.contains("WIPERD_LABEL=moving\n"));
    assert!(
        start
            .lines()
            .any(|l| l.starts_with("WIPERD_BOX=") && l.split(',').count() == 4)
    );
    assert!(!start.contains("WIPERD_END_TIME"));
    let end = read("on_event_end");
    assert!(end.contains("WIPERD_END_TIME="), "{end}");
    assert!(end.contains("WIPERD_SNAPSHOT=events/"), "{end}");
}
