//! `wiperd replay` end to end: a simulated recording replays into every
//! frame's three images and a report, exactly as the stream restorer runs
//! in-process, and bad recordings are refused with one line naming the
//! manifest line, leaving no output.

use image::{GrayImage, RgbImage};
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use wiperd::pipeline::{CameraModel, Params};
use wiperd::replay::ReportLine;
use wiperd::stream::{StreamFrame, StreamRestorer};

const FRAMES: usize = 6;

pub(crate) fn wiperd(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_wiperd"))
        .args(args)
        .output()
        .expect("wiperd runs")
}

pub(crate) fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A small simulated recording (320x240, f 280, no lens) in `dir/rec`.
fn simulated(dir: &Path) -> PathBuf {
    let rec = dir.join("rec");
    let frames = FRAMES.to_string();
    let o = wiperd(&[
        "simulate-sequence",
        "--out",
        s(&rec),
        "--frames",
        &frames,
        "--width",
        "320",
        "--height",
        "240",
        "--focal-px",
        "280",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    rec
}

fn replay(rec: &Path, out: &Path) -> Output {
    wiperd(&["replay", s(rec), "--focal-px", "280", "--out", s(out)])
}

fn report(out: &Path) -> Vec<ReportLine> {
    fs::read_to_string(out.join("report.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn a_recording_replays_frame_for_frame_as_the_restorer_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = simulated(tmp.path());
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    for out in [&a, &b] {
        let o = replay(&rec, out);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let lines = report(&a);
    assert_eq!(lines.len(), FRAMES);
    // The same restorer in-process, fed the same frames.
    let model = CameraModel {
        width: 320,
        height: 240,
        focal_px: 280.0,
        k1: 0.0,
        shading: false,
    };
    let mut restorer = StreamRestorer::new(model, Params::default()).unwrap();
    let mut expected = Vec::new();
    for k in 0..FRAMES {
        let raw = image::open(rec.join(format!("{k:03}.png")))
            .unwrap()
            .to_rgb8();
        let position = if k % 2 == 0 { 0.0 } else { 5.0 };
        expected.extend(
            restorer
                .push(StreamFrame {
                    image: &raw,
                    position_deg: Some(position),
                })
                .unwrap(),
        );
    }
    expected.extend(restorer.flush());
    assert_eq!(expected.len(), FRAMES);
    for (k, (line, want)) in lines.iter().zip(&expected).enumerate() {
        let stem = format!("{k:03}");
        assert_eq!(line.file, format!("{stem}.png"));
        assert_eq!(line.line, k + 1);
        assert_eq!(line.restored_file, format!("{stem}.restored.png"));
        let restored: RgbImage = image::open(a.join(&line.restored_file)).unwrap().to_rgb8();
        let noise: GrayImage = image::open(a.join(&line.noise_file)).unwrap().to_luma8();
        let moving: GrayImage = image::open(a.join(&line.moving_file)).unwrap().to_luma8();
        assert_eq!(restored, want.restored, "frame {k}");
        assert_eq!(noise, want.noise, "frame {k}");
        assert_eq!(moving, want.moving, "frame {k}");
        assert_eq!(line.model_age, want.model_age);
        assert_eq!(line.movers.len(), want.movers.len());
        // Replaying again gives the same bytes.
        for name in [&line.restored_file, &line.noise_file, &line.moving_file] {
            assert_eq!(
                fs::read(a.join(name)).unwrap(),
                fs::read(b.join(name)).unwrap()
            );
        }
    }
    // Every frame was restored, the first pair's too, and glass was found.
    assert!(lines.iter().all(|l| l.status == "restored"), "{lines:?}");
    assert!(lines.iter().all(|l| l.noise_fraction > 0.0));
    assert!(lines[1..].iter().all(|l| l.estimated_pan_deg.is_some()));
    assert_eq!(
        fs::read(a.join("report.jsonl")).unwrap(),
        fs::read(b.join("report.jsonl")).unwrap()
    );
    // No staging folder is left behind.
    let names: Vec<String> = fs::read_dir(&a)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), 3 * FRAMES + 1, "{names:?}");
}

/// Rewrites the recording's manifest line `n` (1-based) with `edit`.
fn edit_line(rec: &Path, n: usize, edit: impl Fn(&str) -> String) {
    let p = rec.join("frames.jsonl");
    let text = fs::read_to_string(&p).unwrap();
    let lines: Vec<String> = text
        .lines()
        .enumerate()
        .map(|(i, l)| if i + 1 == n { edit(l) } else { l.to_string() })
        .collect();
    fs::write(&p, lines.join("\n") + "\n").unwrap();
}

fn copy_recording(from: &Path, to: &Path) {
    fs::create_dir_all(to).unwrap();
    for e in fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_file() {
            fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

#[test]
fn bad_recordings_are_refused_with_one_line_and_no_output() {
    let tmp = tempfile::tempdir().unwrap();
    let good = simulated(tmp.path());
    let outside = tmp.path().join("outside.png");
    fs::copy(good.join("000.png"), &outside).unwrap();
    type Breaker = Box<dyn Fn(&Path)>;
    let cases: Vec<(&str, usize, &str, Breaker)> = vec![
        (
            "missing frame",
            3,
            "cannot open",
            Box::new(|r| fs::remove_file(r.join("002.png")).unwrap()),
        ),
        (
            "unreadable frame",
            5,
            "004.png",
            // A PNG header that promises 320x240, then garbage: found only
            // when decoding, after earlier frames were restored.
            Box::new(|r| {
                let mut bytes = fs::read(r.join("004.png")).unwrap();
                let n = bytes.len();
                bytes[60..n].fill(0x55);
                fs::write(r.join("004.png"), bytes).unwrap();
            }),
        ),
        (
            "another size",
            4,
            "one frame size",
            Box::new(|r| RgbImage::new(160, 120).save(r.join("003.png")).unwrap()),
        ),
        (
            "non-finite position",
            2,
            "frames.jsonl line 2",
            Box::new(|r| edit_line(r, 2, |l| l.replace("5.0", "1e999"))),
        ),
        (
            "position not a number",
            2,
            "position_deg",
            Box::new(|r| edit_line(r, 2, |l| l.replace("5.0", "\"NaN\""))),
        ),
        (
            "empty manifest",
            1,
            "empty",
            Box::new(|r| fs::write(r.join("frames.jsonl"), "\n").unwrap()),
        ),
        (
            "path with ..",
            3,
            "leaves the recording directory",
            Box::new(|r| edit_line(r, 3, |l| l.replace("002.png", "../outside.png"))),
        ),
        (
            "absolute path",
            1,
            "leaves the recording directory",
            Box::new(|r| edit_line(r, 1, |l| l.replace("000.png", "/etc/hostname"))),
        ),
    ];
    for (what, line, needle, brk) in cases {
        let rec = tmp.path().join(what.replace(' ', "-"));
        copy_recording(&good, &rec);
        brk(&rec);
        let out = tmp.path().join(format!("{}-out", what.replace(' ', "-")));
        let o = replay(&rec, &out);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{what}: succeeded");
        assert_eq!(err.trim_end().lines().count(), 1, "{what}: {err}");
        assert!(
            err.contains(&format!("frames.jsonl line {line}:")),
            "{what}: {err}"
        );
        assert!(err.contains(needle), "{what}: {err}");
        let left = fs::read_dir(&out).map(|d| d.count()).unwrap_or(0);
        assert_eq!(left, 0, "{what}: partial output left in {}", out.display());
    }
}

#[cfg(unix)]
#[test]
fn a_symbolic_link_out_of_the_recording_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let good = simulated(tmp.path());
    let secret = tmp.path().join("secret.png");
    fs::copy(good.join("001.png"), &secret).unwrap();
    fs::remove_file(good.join("001.png")).unwrap();
    std::os::unix::fs::symlink(&secret, good.join("001.png")).unwrap();
    let out = tmp.path().join("out");
    let o = replay(&good, &out);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("frames.jsonl line 2:") && err.contains("symbolic link"),
        "{err}"
    );
    assert!(!out.exists() || fs::read_dir(&out).unwrap().count() == 0);
}

/// The daemon's own recording (`--simulate --cycles N`, `output.raw = true`)
/// replays to the frames the daemon wrote, pixel for pixel.
#[test]
fn replaying_the_daemons_recording_gives_what_the_daemon_wrote() {
    let tmp = tempfile::tempdir().unwrap();
    let (rec, out) = (tmp.path().join("rec"), tmp.path().join("replayed"));
    let config = tmp.path().join("wiperd.toml");
    fs::write(
        &config,
        "[output]\nraw = true\nsave = \"all\"\nformat = \"png\"\n\n[simulate.scene]\nwidth = 320\nheight = 240\nfocal_px = 280.0\nk1 = -0.06\nshading = true\n",
    )
    .unwrap();
    let o = wiperd(&[
        "--simulate",
        "--cycles",
        "4",
        "--config",
        s(&config),
        "--output",
        s(&rec),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = wiperd(&[
        "replay",
        s(&rec),
        "--focal-px",
        "280",
        "--k1",
        "-0.06",
        "--shading",
        "--out",
        s(&out),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let daemon: Vec<serde_json::Value> = fs::read_to_string(rec.join("frames.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let replayed = report(&out);
    assert_eq!(daemon.len(), 5, "4 cycles: home, then a frame per cycle");
    assert_eq!(replayed.len(), daemon.len());
    for (d, r) in daemon.iter().zip(&replayed) {
        let file = d["file"].as_str().unwrap();
        assert_eq!(r.file, file);
        assert!(d["raw_file"].is_string(), "{d}");
        assert_eq!(d["restored"], true, "the daemon dropped nothing: {d}");
        assert_eq!(r.status, "restored");
        let written = image::open(rec.join(file)).unwrap().to_rgb8();
        let again = image::open(out.join(&r.restored_file)).unwrap().to_rgb8();
        assert!(
            written == again,
            "{file}: the replay differs from the daemon"
        );
        assert_eq!(
            d["noise_fraction"].as_f64(),
            Some(r.noise_fraction),
            "{file}"
        );
        assert_eq!(
            d["movers"].as_array().unwrap().len(),
            r.movers.len(),
            "{file}"
        );
        assert_eq!(
            d["estimated_pan_deg"].as_f64(),
            r.estimated_pan_deg,
            "{file}"
        );
    }
}
