//! Integration tests of the web view (issue 16) against the real binary:
//! `wiperd --simulate --http 127.0.0.1:PORT`, a real browser (headless
//! chromium over the DevTools protocol), a real Prometheus text parser,
//! the token on a non-loopback bind, path traversal, and a thousand slow
//! clients.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const WIPERD: &str = env!("CARGO_BIN_EXE_wiperd");

/// The daemon tests' small simulated rig (fast restoration, so that
/// capture drops nothing on a busy machine), paced at a pair every 0.8 s.
fn small_toml() -> String {
    format!("[pan]\ninterval_ms = 800\n{}", super::daemon::SIM_TOML)
}

/// A port nobody listens on now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A running `wiperd --simulate --http`, killed on drop.
struct Daemon {
    child: Child,
    addr: SocketAddr,
    _dir: tempfile::TempDir,
}

impl Daemon {
    /// Starts wiperd with `toml` as its config plus `--http listen`, and
    /// waits until it has written a restored frame.
    fn start(toml: &str, listen: &str, token: Option<&str>) -> Daemon {
        let dir = tempfile::tempdir().unwrap();
        let mut toml = toml.to_string();
        if let Some(token) = token {
            let path = dir.path().join("token");
            std::fs::write(&path, token).unwrap();
            toml.push_str(&format!("[http]\ntoken_file = {:?}\n", path));
        }
        let config = dir.path().join("wiperd.toml");
        std::fs::write(&config, toml).unwrap();
        let child = Command::new(WIPERD)
            .args(["--simulate", "--http", listen, "--config"])
            .arg(&config)
            .arg("--output")
            .arg(dir.path().join("out"))
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(dir.path().join("stderr.log")).unwrap())
            .spawn()
            .unwrap();
        let port = listen.rsplit(':').next().unwrap().parse().unwrap();
        let daemon = Daemon {
            child,
            addr: SocketAddr::from(([127, 0, 0, 1], port)),
            _dir: dir,
        };
        let auth = token.map(|t| format!("?token={t}")).unwrap_or_default();
        daemon.wait_until(Duration::from_secs(120), "a restored frame", |d| {
            d.status(&auth)
                .is_some_and(|s| s["counts"]["restored"].as_u64() > Some(0))
        });
        daemon
    }

    fn wait_until(&self, limit: Duration, what: &str, mut done: impl FnMut(&Self) -> bool) {
        let start = Instant::now();
        while !done(self) {
            assert!(
                start.elapsed() < limit,
                "wiperd did not reach {what} in {limit:?}"
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    fn get(&self, target: &str) -> Option<Response> {
        get(self.addr, target, &[])
    }

    fn status(&self, query: &str) -> Option<serde_json::Value> {
        let r = self.get(&format!("/api/status{query}"))?;
        (r.status == 200).then(|| serde_json::from_slice(&r.body).unwrap())
    }

    /// What the daemon logged so far.
    fn log(&self) -> String {
        std::fs::read_to_string(self._dir.path().join("stderr.log")).unwrap_or_default()
    }

    fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.addr)
    }

    /// Resident memory of the daemon, bytes.
    fn rss(&self) -> u64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).unwrap();
        let kb: u64 = status
            .lines()
            .find_map(|l| l.strip_prefix("VmRSS:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
            .unwrap();
        kb * 1024
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[derive(Debug)]
struct Response {
    status: u16,
    headers: String,
    body: Vec<u8>,
}

/// One HTTP/1.1 GET with the target sent exactly as given (no
/// normalisation: traversal attempts reach the server as written).
fn get(addr: SocketAddr, target: &str, headers: &[&str]) -> Option<Response> {
    let mut s = TcpStream::connect_timeout(&addr, Duration::from_secs(5)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(10))).ok()?;
    let extra: String = headers.iter().map(|h| format!("{h}\r\n")).collect();
    // An address as Host: chromium's DevTools server accepts no other.
    write!(
        s,
        "GET {target} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n{extra}\r\n"
    )
    .ok()?;
    // Read the head, then Content-Length bytes or to the end (chromium
    // keeps the connection open).
    let mut raw = Vec::new();
    let mut chunk = [0u8; 8192];
    let split = loop {
        if let Some(split) = raw.windows(4).position(|w| w == b"\r\n\r\n") {
            break split;
        }
        let n = s.read(&mut chunk).ok()?;
        if n == 0 {
            return None;
        }
        raw.extend_from_slice(&chunk[..n]);
    };
    let headers = String::from_utf8_lossy(&raw[..split]).to_string();
    let status = headers.split(' ').nth(1)?.parse().ok()?;
    let length = headers.lines().find_map(|l| {
        let (name, value) = l.split_once(':')?;
        name.eq_ignore_ascii_case("content-length")
            .then(|| value.trim().parse::<usize>().ok())?
    });
    let mut body = raw[split + 4..].to_vec();
    match length {
        Some(length) => {
            while body.len() < length {
                let n = s.read(&mut chunk).ok()?;
                if n == 0 {
                    return None;
                }
                body.extend_from_slice(&chunk[..n]);
            }
        }
        None => {
            s.read_to_end(&mut body).ok()?;
        }
    }
    Some(Response {
        status,
        headers,
        body,
    })
}

/// The status of a GET whose body is a never-ending stream (`/api/live`).
fn status_only(addr: SocketAddr, target: &str, headers: &[&str]) -> u16 {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let extra: String = headers.iter().map(|h| format!("{h}\r\n")).collect();
    write!(s, "GET {target} HTTP/1.1\r\nHost: wiperd\r\n{extra}\r\n").unwrap();
    let mut line = String::new();
    BufReader::new(s).read_line(&mut line).unwrap();
    line.split(' ').nth(1).unwrap().parse().unwrap()
}

const ROUTES: [&str; 8] = [
    "/",
    "/app.js",
    "/style.css",
    "/api/status",
    "/api/frame/latest.jpg?kind=raw",
    "/api/events?limit=5",
    "/metrics",
    "/api/live",
];

#[test]
fn metrics_parse_as_prometheus_text_and_count_the_run() {
    let port = free_port();
    let d = Daemon::start(&small_toml(), &format!("127.0.0.1:{port}"), None);
    let r = d.get("/metrics").unwrap();
    assert_eq!(r.status, 200);
    assert!(
        r.headers.contains("text/plain; version=0.0.4"),
        "{}",
        r.headers
    );
    let text = String::from_utf8(r.body).unwrap();
    let lines = text.lines().map(|l| Ok(l.to_string()));
    let scrape = prometheus_parse::Scrape::parse(lines).expect("parses as Prometheus text");
    let value = |name: &str| {
        scrape
            .samples
            .iter()
            .find(|s| s.metric == name)
            .map(|s| s.value.clone())
            .unwrap_or_else(|| panic!("{name} missing from\n{text}"))
    };
    let number = |name: &str| match value(name) {
        prometheus_parse::Value::Counter(v)
        | prometheus_parse::Value::Gauge(v)
        | prometheus_parse::Value::Untyped(v) => v,
        other => panic!("{name} is {other:?}"),
    };
    assert!(number("wiperd_frames_captured_total") >= 2.0);
    assert!(number("wiperd_frames_restored_total") >= 1.0);
    assert_eq!(number("wiperd_camera_up"), 1.0);
    assert_eq!(number("wiperd_pan_unit_up"), 1.0);
    let coverage = number("wiperd_lens_coverage_ratio");
    assert!((0.0..=1.0).contains(&coverage), "{coverage}");
    for name in [
        "wiperd_frames_dropped_total",
        "wiperd_write_failures_total",
        "wiperd_events_total",
    ] {
        assert!(number(name) >= 0.0);
    }
    // The simulated pan unit moves as commanded: the estimate is close.
    assert!(number("wiperd_pan_angle_error_degrees").abs() < 0.5);
    let histogram = |name: &str| match value(name) {
        prometheus_parse::Value::Histogram(h) => h,
        other => panic!("{name} is {other:?}"),
    };
    let restore = histogram("wiperd_restore_duration_seconds");
    let inf = restore
        .iter()
        .find(|b| b.less_than == f64::INFINITY)
        .unwrap();
    assert!(inf.count >= 1.0, "{restore:?}");
    assert!(restore.windows(2).all(|w| w[0].count <= w[1].count));
    let angle = histogram("wiperd_pan_angle_abs_error_degrees");
    assert_eq!(angle.last().unwrap().count, inf.count);
}

#[test]
fn a_non_loopback_bind_without_a_token_file_refuses_to_start() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(WIPERD)
        .args(["--simulate", "--http", "0.0.0.0:8780", "--output"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(78), "a config error");
    let stderr = String::from_utf8_lossy(&out.stderr);
    let last = stderr.lines().last().unwrap_or_default();
    assert!(
        last.contains("http.token_file: required to listen on 0.0.0.0:8780"),
        "{stderr}"
    );
}

#[test]
fn without_the_token_every_route_is_401_and_traversal_is_404() {
    let token = "t0ken-for-the-web-test-0123456789";
    let port = free_port();
    let d = Daemon::start(&small_toml(), &format!("0.0.0.0:{port}"), Some(token));
    let bearer = format!("Authorization: Bearer {token}");
    let wrong = "Authorization: Bearer t0ken-for-the-web-test-0123456788";
    for route in ROUTES {
        for headers in [&[][..], &[wrong][..]] {
            assert_eq!(
                status_only(d.addr, route, headers),
                401,
                "{route} {headers:?}"
            );
        }
        assert_eq!(
            status_only(d.addr, route, &[&bearer]),
            200,
            "{route} with the token"
        );
        let sep = if route.contains('?') { '&' } else { '?' };
        let in_query = format!("{route}{sep}token={token}");
        assert_eq!(status_only(d.addr, &in_query, &[]), 200, "{in_query}");
    }
    assert_eq!(
        status_only(d.addr, "/no/such/page", &[]),
        401,
        "unknown paths too"
    );
    let r = get(d.addr, "/api/status", &[]).unwrap();
    assert!(
        r.headers
            .to_ascii_lowercase()
            .contains("www-authenticate: bearer")
    );

    // Traversal, raw and percent-encoded, before, inside and after every route.
    for route in ROUTES {
        let path = route.split('?').next().unwrap();
        let attempts = [
            format!("{path}/../../../etc/passwd"),
            format!("/..{path}"),
            format!("/%2e%2e{path}"),
            format!("{path}/%2e%2e/%2e%2e/etc/passwd"),
            format!("{}/..%2f..%2fetc%2fpasswd", path.trim_end_matches('/')),
            format!("/api/..{path}"),
            format!("/./..{path}"),
        ];
        for attempt in attempts {
            let r = get(d.addr, &attempt, &[&bearer]).unwrap();
            assert_eq!(r.status, 404, "{attempt}");
            assert!(
                !String::from_utf8_lossy(&r.body).contains("root:"),
                "{attempt}"
            );
        }
    }
}

/// Raises this process's open-file limit to its hard limit (the test
/// holds a thousand sockets).
fn raise_fd_limit() -> u64 {
    let mut limit = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit/setrlimit on a valid struct of our own.
    unsafe {
        libc::getrlimit(libc::RLIMIT_NOFILE, &mut limit);
        limit.rlim_cur = limit.rlim_max;
        libc::setrlimit(libc::RLIMIT_NOFILE, &limit);
        libc::getrlimit(libc::RLIMIT_NOFILE, &mut limit);
    }
    limit.rlim_cur
}

/// The bound the slow clients may add to the daemon's resident memory:
/// `http.max_connections` (64) connections at hyper's bounded buffers
/// (well under 1 MiB each) and the cached JPEGs, with room for the
/// allocator's slack.
const SLOW_CLIENT_RSS_BOUND: u64 = 48 << 20;

#[test]
fn a_thousand_slow_clients_cost_capture_no_frames_and_bounded_memory() {
    assert!(
        raise_fd_limit() >= 1200,
        "need 1200 open files for this test"
    );
    let port = free_port();
    let d = Daemon::start(&small_toml(), &format!("127.0.0.1:{port}"), None);
    let before = d.status("").unwrap();
    let rss_before = d.rss();
    let dropped_before = before["counts"]["dropped"].as_u64().unwrap();
    let captured_before = before["counts"]["captured"].as_u64().unwrap();

    // Half send half a request and stop (slowloris), half ask for a frame
    // and never read the answer, with a tiny receive buffer.
    let mut clients = Vec::new();
    for i in 0..1000 {
        let Ok(mut s) = TcpStream::connect_timeout(&d.addr, Duration::from_secs(5)) else {
            continue;
        };
        let request = if i % 2 == 0 {
            "GET /api/frame/latest.jpg?kind=raw HTTP/1.1\r\nHost: w".to_string()
        } else {
            let kind = ["raw", "restored", "glass"][i % 3];
            format!("GET /api/frame/latest.jpg?kind={kind} HTTP/1.1\r\nHost: w\r\n\r\n")
        };
        let _ = s.write_all(request.as_bytes());
        clients.push(s);
    }
    assert!(
        clients.len() >= 900,
        "only {} clients connected",
        clients.len()
    );
    // Capture goes on meanwhile: a few more pairs while they all hang.
    let mut peak = d.rss();
    d.wait_until(Duration::from_secs(60), "3 more captures", |d| {
        peak = peak.max(d.rss());
        d.status("")
            .is_some_and(|s| s["counts"]["captured"].as_u64().unwrap() >= captured_before + 3)
    });
    peak = peak.max(d.rss());
    let during = d.status("").unwrap();
    drop(clients);
    assert_eq!(
        during["counts"]["dropped"].as_u64().unwrap(),
        dropped_before,
        "slow clients made capture drop frames; the log:\n{}",
        d.log()
    );
    assert!(
        peak < rss_before + SLOW_CLIENT_RSS_BOUND,
        "RSS rose from {} MiB to {} MiB",
        rss_before >> 20,
        peak >> 20
    );
    // The server still answers once they are gone.
    d.wait_until(Duration::from_secs(30), "an answer again", |d| {
        d.status("").is_some()
    });
}

// ---- a real browser ----

/// Headless chromium with the DevTools protocol on a websocket.
struct Browser {
    child: Child,
    socket: tungstenite::WebSocket<TcpStream>,
    next_id: u64,
    _profile: tempfile::TempDir,
}

impl Browser {
    fn launch() -> Browser {
        let binary = ["chromium", "chromium-browser"]
            .into_iter()
            .find(|b| {
                Command::new(b)
                    .arg("--version")
                    .output()
                    .is_ok_and(|o| o.status.success())
            })
            .expect("chromium not found: run deploy/build-deps.sh (it installs Debian's chromium)");
        let profile = tempfile::tempdir().unwrap();
        let mut child = Command::new(binary)
            .args([
                "--headless",
                // Root in a container: chromium's sandbox cannot start there.
                "--no-sandbox",
                "--disable-gpu",
                "--disable-dev-shm-usage",
                "--no-first-run",
                "--hide-scrollbars",
                "--remote-debugging-port=0",
                "--window-size=1100,1300",
            ])
            .arg(format!("--user-data-dir={}", profile.path().display()))
            .arg("about:blank")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // "DevTools listening on ws://127.0.0.1:PORT/devtools/browser/ID"
        let stderr = BufReader::new(child.stderr.take().unwrap());
        let mut lines = stderr.lines().map_while(Result::ok);
        let port = lines.by_ref().find_map(|line| {
            let rest = line.split("ws://127.0.0.1:").nth(1)?.to_string();
            rest.split('/').next().and_then(|p| p.parse::<u16>().ok())
        });
        // Keep draining its stderr, so that it never blocks on a full pipe.
        std::thread::spawn(move || lines.for_each(drop));
        let port = port.expect("chromium printed no DevTools address");
        let addr = SocketAddr::from(([127, 0, 0, 1], port));
        let list = get(addr, "/json/list", &[]).expect("DevTools /json/list");
        let targets: serde_json::Value = serde_json::from_slice(&list.body).unwrap();
        let ws = targets
            .as_array()
            .unwrap()
            .iter()
            .find(|t| t["type"] == "page")
            .and_then(|t| t["webSocketDebuggerUrl"].as_str())
            .expect("a page target")
            .to_string();
        let stream = TcpStream::connect(addr).unwrap();
        stream
            .set_read_timeout(Some(Duration::from_secs(30)))
            .unwrap();
        let (socket, _) = tungstenite::client(ws.as_str(), stream).expect("DevTools websocket");
        Browser {
            child,
            socket,
            next_id: 1,
            _profile: profile,
        }
    }

    /// Sends a DevTools command and returns its result, skipping events.
    fn call(&mut self, method: &str, params: serde_json::Value) -> serde_json::Value {
        let id = self.next_id;
        self.next_id += 1;
        let message = serde_json::json!({ "id": id, "method": method, "params": params });
        self.socket
            .send(tungstenite::Message::text(message.to_string()))
            .unwrap();
        loop {
            let reply = self.socket.read().expect("DevTools reply");
            let tungstenite::Message::Text(text) = reply else {
                continue;
            };
            let v: serde_json::Value = serde_json::from_str(&text).unwrap();
            if v["id"] == id {
                assert!(v.get("error").is_none(), "{method}: {v}");
                return v["result"].clone();
            }
        }
    }

    /// Evaluates `expression` in the page; its value (JSON).
    fn eval(&mut self, expression: &str) -> serde_json::Value {
        let r = self.call(
            "Runtime.evaluate",
            serde_json::json!({ "expression": expression, "returnByValue": true }),
        );
        r["result"]["value"].clone()
    }

    /// Waits until `expression` is truthy in the page; its value.
    fn wait_for(&mut self, what: &str, expression: &str) -> serde_json::Value {
        let start = Instant::now();
        loop {
            let v = self.eval(expression);
            if !(v.is_null() || v == false || v == "" || v == 0) {
                return v;
            }
            assert!(
                start.elapsed() < Duration::from_secs(60),
                "the page never showed {what}"
            );
            std::thread::sleep(Duration::from_millis(250));
        }
    }

    /// A real click (mouse events) at the middle of `selector`.
    fn click(&mut self, selector: &str) {
        let rect = self.eval(&format!(
            "(() => {{ const r = document.querySelector('{selector}').getBoundingClientRect(); return [r.x + r.width / 2, r.y + r.height / 2]; }})()"
        ));
        let (x, y) = (rect[0].as_f64().unwrap(), rect[1].as_f64().unwrap());
        for kind in ["mousePressed", "mouseReleased"] {
            self.call(
                "Input.dispatchMouseEvent",
                serde_json::json!({ "type": kind, "x": x, "y": y, "button": "left", "clickCount": 1 }),
            );
        }
    }

    fn screenshot(&mut self, path: &Path) {
        use base64::Engine;
        let r = self.call(
            "Page.captureScreenshot",
            serde_json::json!({ "format": "png" }),
        );
        let png = base64::engine::general_purpose::STANDARD
            .decode(r["data"].as_str().unwrap())
            .unwrap();
        image::load_from_memory(&png).expect("a PNG screenshot");
        std::fs::write(path, png).unwrap();
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn target_dir() -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target");
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn a_headless_browser_shows_live_frames_the_glass_overlay_and_events() {
    let port = free_port();
    // The default 640x480 scene, paced for a readable screenshot.
    let toml = "[pan]\ninterval_ms = 300\n[output.retention]\nmin_free_bytes = 0\n";
    let d = Daemon::start(toml, &format!("127.0.0.1:{port}"), None);
    let mut b = Browser::launch();
    b.call("Page.navigate", serde_json::json!({ "url": d.url("/") }));

    // Live: both pictures load, then change to a newer frame.
    let loaded = "(() => { const r = document.getElementById('restored'), w = document.getElementById('raw'); \
        return r.complete && r.naturalWidth > 0 && w.naturalWidth > 0 && r.dataset.frame; })()";
    let first = b.wait_for("the first frame", loaded);
    let changed = format!(
        "(() => {{ const r = document.getElementById('restored'); \
         return r.dataset.frame !== {first} && r.naturalWidth > 0 \
         && document.getElementById('raw').dataset.frame === r.dataset.frame && r.dataset.frame; }})()"
    );
    let second = b.wait_for("a newer frame", &changed);
    assert_ne!(first, second);
    assert_eq!(b.eval("document.body.dataset.state"), "live");
    assert_eq!(b.eval("document.getElementById('camera').className"), "up");

    // The glass overlay: hidden, shown on a click, hidden on another.
    let overlay_shown = "(() => { const g = document.querySelector('#restored-frame .glass'); \
        return !g.hidden && getComputedStyle(g).display !== 'none' && g.naturalWidth > 0 \
        && getComputedStyle(document.querySelector('#restored-frame .movers')).display !== 'none'; })()";
    assert_eq!(b.eval(overlay_shown), false);
    b.click("#overlay-toggle");
    b.wait_for("the glass overlay", overlay_shown);
    assert_eq!(b.eval("document.body.dataset.overlay"), "on");
    // The simulated walkers are boxed once a pair finds them.
    b.wait_for(
        "a mover's box",
        "document.querySelectorAll('#restored-frame .movers rect').length",
    );
    // The coverage chart has its first point.
    b.wait_for(
        "a coverage point",
        "Number(document.getElementById('coverage').dataset.points)",
    );
    // Events: the simulated walker becomes one, listed with its snapshot.
    let events_shown = "(() => { const imgs = [...document.querySelectorAll('#events li img')]; \
        return imgs.length > 0 && imgs.every((i) => i.complete && i.naturalWidth > 0) \
        && Number(document.getElementById('events').dataset.count); })()";
    b.wait_for("an event with its snapshot", events_shown);
    let api: serde_json::Value =
        serde_json::from_slice(&d.get("/api/events?limit=1").unwrap().body).unwrap();
    let id = api["events"][0]["id"].as_str().unwrap().to_string();
    // The page hears of it over its event stream, a moment after the API.
    b.wait_for(
        &format!("the page lists the newest event {id}"),
        &format!(
            "[...document.querySelectorAll('#events li')].some((li) => li.dataset.id === {id:?})"
        ),
    );
    // The screenshot for the README: with boxes on it where there are any.
    b.wait_for(
        "a mover's box",
        "document.querySelectorAll('#restored-frame .movers rect').length",
    );
    let shot = target_dir().join("web-view.png");
    b.screenshot(&shot);
    b.click("#overlay-toggle");
    b.wait_for("the overlay hidden", &format!("!{overlay_shown}"));
    assert_eq!(b.eval("document.body.dataset.overlay"), "off");
}
