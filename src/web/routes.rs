//! The routes. All are GET and read-only; anything else is 404 (or 405 for
//! another method on a route), so no path reaches the file system. With a
//! token, every request without it is 401, unknown paths included.

use super::WebState;
use super::frames::{Kind, frame_id, frame_label};
use super::metrics::{self, MetricsSnapshot};
use crate::daemon::observe::{Observed, SavedFrame};
use axum::Router;
use axum::extract::{Query, Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use serde_json::{Value, json};
use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

const PAGE: &str = include_str!("page/index.html");
const SCRIPT: &str = include_str!("page/app.js");
const STYLE: &str = include_str!("page/style.css");

/// Only what wiperd serves: the page works offline and loads nothing else.
const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

pub fn router(state: Arc<WebState>) -> Router {
    Router::new()
        .route(
            "/",
            get(|| async { asset("text/html; charset=utf-8", PAGE) }),
        )
        .route(
            "/app.js",
            get(|| async { asset("text/javascript; charset=utf-8", SCRIPT) }),
        )
        .route(
            "/style.css",
            get(|| async { asset("text/css; charset=utf-8", STYLE) }),
        )
        .route("/api/status", get(status))
        .route("/api/live", get(live))
        .route("/api/frame/latest.jpg", get(latest_jpeg))
        .route("/api/events", get(events))
        .route("/api/events/{id}/snapshot.jpg", get(snapshot))
        .route("/metrics", get(metrics_text))
        .fallback(|| async { (StatusCode::NOT_FOUND, "not found\n") })
        .layer(middleware::from_fn_with_state(state.clone(), guard))
        .with_state(state)
}

/// The token check and the headers every answer carries.
async fn guard(State(state): State<Arc<WebState>>, request: Request, next: Next) -> Response {
    if let Some(token) = &state.settings.token {
        let authorization = request
            .headers()
            .get(header::AUTHORIZATION)
            .map(|v| v.as_bytes());
        if !token.admits(authorization, request.uri().query()) {
            let mut denied = (StatusCode::UNAUTHORIZED, "token required\n").into_response();
            denied
                .headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            return denied;
        }
    }
    let mut response = next.run(request).await;
    let h = response.headers_mut();
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(CSP),
    );
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    h.entry(header::CACHE_CONTROL)
        .or_insert(HeaderValue::from_static("no-store"));
    response
}

fn asset(content_type: &'static str, body: &'static str) -> Response {
    ([(header::CONTENT_TYPE, content_type)], body).into_response()
}

fn latest(state: &WebState) -> Option<Arc<Observed>> {
    state.settings.watchers.latest().borrow().clone()
}

/// The state shown on every refresh: counts, devices, the latest frame.
fn live_status(state: &WebState) -> Value {
    let s = state.settings.counters.summary();
    let frame = latest(state).map(|f| frame_status(&f));
    let newest_saved = state
        .settings
        .watchers
        .newest_saved()
        .map(|s| saved_status(&s));
    let t = state.tracked();
    json!({
        "camera": { "source": state.settings.camera, "up": s.camera_up() },
        "pan_unit": { "source": state.settings.pan_unit, "up": s.ptz_up() },
        "fps": t.fps.fps(),
        "uptime_s": state.started.elapsed().as_secs(),
        "counts": {
            "captured": s.captured,
            "pairs": s.pairs,
            "restored": s.written_restored,
            "unrestored": s.written_unrestored,
            "dropped": s.dropped,
            "write_failures": s.write_failures,
        },
        "lens": { "coverage": t.lens_coverage, "needs_cleaning": t.needs_cleaning, "health": t.lens },
        "events": {
            "total": t.events.total(),
            // Changes whenever an event begins, moves or ends.
            "latest": t.events.newest(1).first().map(|e| format!("{}:{}:{}", e.id, e.frames, e.end_time.is_some())),
        },
        "frame": frame,
        "newest_saved": newest_saved,
    })
}

/// The latest frame as the page shows it. `file` is null while its image
/// is not saved: with `output.save = "events"` it waits in the pre-roll
/// and may be saved a few frames later, or not at all; `newest_saved`
/// names the newest frame on disk.
fn frame_status(f: &Observed) -> Value {
    let r = &f.record;
    json!({
        "id": frame_label(frame_id(f)),
        "cycle": r.cycle,
        "time": r.time,
        "file": r.file,
        "saved": r.saved,
        "restored": r.restored,
        "reason": r.reason,
        "width": f.image.width(),
        "height": f.image.height(),
        "has_glass": f.noise.is_some(),
        "noise_fraction": r.noise_fraction,
        "commanded_pan_deg": r.commanded_pan_deg,
        "estimated_pan_deg": r.estimated_pan_deg,
        "movers": r.movers.iter().map(|m| m.bbox).collect::<Vec<_>>(),
    })
}

/// The newest saved frame, named as the page names frames.
fn saved_status(s: &SavedFrame) -> Value {
    json!({
        "id": frame_label((s.cycle, s.sequence)),
        "file": s.file,
        "time": s.time,
        "saved": s.saved,
    })
}

/// `/api/status`: the live state plus the coverage history (`[unix
/// seconds, fraction]`, one a minute over the last day).
async fn status(State(state): State<Arc<WebState>>) -> Response {
    let mut v = live_status(&state);
    let history: Vec<(u64, f64)> = state.tracked().coverage.points().collect();
    v["coverage_history"] = json!(history);
    axum::Json(v).into_response()
}

#[derive(Debug, serde::Deserialize)]
struct FrameQuery {
    kind: Option<Kind>,
}

/// `/api/frame/latest.jpg?kind=raw|restored|glass` (default restored).
async fn latest_jpeg(State(state): State<Arc<WebState>>, Query(q): Query<FrameQuery>) -> Response {
    let kind = q.kind.unwrap_or(Kind::Restored);
    match state.cache.jpeg(kind, latest(&state)).await {
        Some((id, jpeg)) => (
            [
                (header::CONTENT_TYPE, HeaderValue::from_static("image/jpeg")),
                (
                    header::HeaderName::from_static("x-wiperd-frame"),
                    HeaderValue::from_str(&frame_label(id)).unwrap_or(HeaderValue::from_static("")),
                ),
            ],
            jpeg,
        )
            .into_response(),
        None => (StatusCode::SERVICE_UNAVAILABLE, "no frame written yet\n").into_response(),
    }
}

/// `/api/live`: a `status` event (the live state) whenever a new frame is
/// written, at most one per [`super::REFRESH`]. Pull-driven: nothing
/// queues for a client that does not read.
async fn live(State(state): State<Arc<WebState>>) -> impl IntoResponse {
    let mut frames = state.settings.watchers.latest();
    frames.mark_changed();
    let stream = futures_util::stream::unfold(
        (frames, state, None::<tokio::time::Instant>),
        |(mut frames, state, last)| async move {
            if let Some(last) = last {
                tokio::time::sleep_until(last + super::REFRESH).await;
            }
            frames.changed().await.ok()?;
            frames.borrow_and_update();
            let event = Event::default()
                .event("status")
                .json_data(live_status(&state))
                .ok()?;
            let next = (frames, state, Some(tokio::time::Instant::now()));
            Some((Ok::<_, Infallible>(event), next))
        },
    );
    Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(10)))
}

async fn metrics_text(State(state): State<Arc<WebState>>) -> Response {
    let (lens_coverage, needs_cleaning) = {
        let t = state.tracked();
        (t.lens_coverage, t.needs_cleaning)
    };
    let snapshot = MetricsSnapshot {
        summary: state.settings.counters.summary(),
        distributions: state.settings.counters.distributions(),
        lens_coverage,
        needs_cleaning,
        events_total: state.tracked().events.total(),
        jpeg_encodes: state.cache.encodes(),
    };
    (
        [(header::CONTENT_TYPE, metrics::CONTENT_TYPE)],
        metrics::render(&snapshot),
    )
        .into_response()
}

#[derive(Debug, serde::Deserialize)]
struct EventsQuery {
    limit: Option<usize>,
}

/// `/api/events?limit=N` (default 10, at most [`super::recent::KEPT`]):
/// the newest events, each with `snapshot_url` when it has a snapshot.
async fn events(State(state): State<Arc<WebState>>, Query(q): Query<EventsQuery>) -> Response {
    let limit = q.limit.unwrap_or(10).min(super::recent::KEPT);
    let events = state.tracked().events.newest(limit);
    let listed: Vec<Value> = events
        .into_iter()
        .map(|e| {
            let url = e
                .snapshot
                .is_some()
                .then(|| format!("api/events/{}/snapshot.jpg", e.id));
            let mut v = json!(e);
            v["snapshot_url"] = json!(url);
            v
        })
        .collect();
    axum::Json(json!({ "events": listed })).into_response()
}

/// The largest snapshot served, bytes (a crop is a few kilobytes).
const MAX_SNAPSHOT_BYTES: u64 = 8 << 20;

/// `/api/events/{id}/snapshot.jpg`: the crop of a known event. The id is
/// looked up, never used as a path; the event's own path must stay inside
/// the output directory.
async fn snapshot(
    State(state): State<Arc<WebState>>,
    axum::extract::Path(id): axum::extract::Path<String>,
) -> Response {
    let not_found = || (StatusCode::NOT_FOUND, "not found\n").into_response();
    let crop = state
        .tracked()
        .events
        .find(&id)
        .and_then(|e| e.snapshot.as_ref())
        .map(|s| s.crop.clone());
    let Some(path) = crop.as_deref().and_then(inside_output) else {
        return not_found();
    };
    let file = state.settings.output_dir.join(path);
    let read = tokio::task::spawn_blocking(move || {
        use std::io::Read;
        let mut bytes = Vec::new();
        std::fs::File::open(file)?
            .take(MAX_SNAPSHOT_BYTES)
            .read_to_end(&mut bytes)?;
        Ok::<_, std::io::Error>(bytes)
    })
    .await;
    match read {
        Ok(Ok(bytes)) => ([(header::CONTENT_TYPE, "image/jpeg")], bytes).into_response(),
        _ => not_found(),
    }
}

/// `relative` if it names a file below the output directory: relative,
/// with no `..`, root or prefix component.
fn inside_output(relative: &str) -> Option<&std::path::Path> {
    use std::path::Component;
    let path = std::path::Path::new(relative);
    let plain = path.components().all(|c| matches!(c, Component::Normal(_)));
    (plain && !relative.is_empty()).then_some(path)
}

#[cfg(test)]
mod tests {
    use super::{frame_status, inside_output, saved_status};
    use crate::daemon::observe::SavedFrame;
    use crate::daemon::output::Saved;

    #[test]
    fn an_unsaved_frame_says_so_and_the_newest_saved_one_is_named() {
        // The fixture's record names a file: as a frame saved at once.
        let saved_now = crate::web::frames::tests::observed(3, 10, true);
        assert_eq!(frame_status(&saved_now)["file"], "f");
        let mut record = saved_now.record.clone();
        record.file = None;
        let waiting = crate::daemon::observe::Observed {
            record,
            wall_time: saved_now.wall_time,
            image: saved_now.image.clone(),
            raw: None,
            noise: None,
        };
        let v = frame_status(&waiting);
        assert!(v["file"].is_null(), "{v}");
        assert!(v["saved"].is_null(), "{v}");
        assert_eq!(v["id"], "c3-s6");
        let newest = SavedFrame {
            cycle: 2,
            sequence: 4,
            file: "2026-12-15/x-c000002-rotated.jpg".into(),
            time: "2026-12-15T05:00:00.000Z".into(),
            saved: Some(Saved::Keyframe),
        };
        let s = saved_status(&newest);
        assert_eq!(s["id"], "c2-s4");
        assert_eq!(s["file"], "2026-12-15/x-c000002-rotated.jpg");
        assert_eq!(s["saved"], "keyframe");
    }

    #[test]
    fn snapshot_paths_stay_inside_the_output_directory() {
        assert!(inside_output("events/2026-12-15/1.0-0-crop.jpg").is_some());
        for bad in ["", "/etc/passwd", "../x.jpg", "events/../../x", "a/./../b"] {
            assert!(inside_output(bad).is_none(), "{bad}");
        }
    }
}
