//! Self-calibration (issue 18) end to end: `wiperd calibrate` on simulated
//! recordings (several angles, and the daemon's own two-position raw
//! recording), `wiperd --calibrate --simulate`, refusals, and the measured
//! table of lenses: f within 1 %, k1 within 0.01 of the truth, and the
//! restoration with the calibrated values within 0.5 dB of the restoration
//! with the true ones.

use image::RgbImage;
use std::fs;
use std::path::Path;
use std::process::Output;
use wiperd::calibrate::{self, CalibFrame};
use wiperd::eval::sequences::{self, RestorerKind, SeqSummary};
use wiperd::pipeline::CameraModel;
use wiperd_hal::sim::scene::{Photo, SceneConfig};
use wiperd_hal::sim::sequence::{Sequence, SequenceSpec};

use super::replay::{s, wiperd};

fn ok(o: &Output) -> String {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout.clone()).unwrap()
}

fn calibrate_json(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&ok(&wiperd(&["calibrate", s(dir), "--json"]))).unwrap()
}

fn assert_lens(v: &serde_json::Value, f: f64, k1: f64) {
    let got_f = v["focal_px"].as_f64().unwrap();
    let got_k1 = v["k1"].as_f64().unwrap();
    assert!((got_f - f).abs() <= 0.01 * f, "f {got_f} vs {f}: {v}");
    assert!((got_k1 - k1).abs() <= 0.01, "k1 {got_k1} vs {k1}: {v}");
    assert!(v["focal_px_sigma"].as_f64().unwrap() > 0.0, "{v}");
    assert!(v["residual"].as_f64().unwrap() < 0.5, "{v}");
}

#[test]
fn a_recording_of_several_angles_gives_the_simulators_lens() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("rec");
    ok(&wiperd(&[
        "simulate-sequence",
        "--out",
        s(&rec),
        "--sequence",
        "lens",
        "--frames",
        "7",
        "--positions",
        "0,3,-3,6,-6,10,-10",
        "--pan-error-deg",
        "0.3",
        "--focal-px",
        "620",
        "--k1",
        "-0.1",
    ]));
    let v = calibrate_json(&rec);
    assert_lens(&v, 620.0, -0.1);
    // Each pan is found, the unit's miss included: relative to the
    // reference frame, as the truth says.
    let truth: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(rec.join("truth.json")).unwrap()).unwrap();
    let true_pan = |file: &str| {
        truth["frames"]
            .as_array()
            .unwrap()
            .iter()
            .find(|f| f["file"] == file)
            .unwrap()["true_pan_deg"]
            .as_f64()
            .unwrap()
    };
    let pans = v["pans"].as_array().unwrap();
    assert_eq!(pans.len(), 7);
    let reference = pans.iter().find(|p| p["anchor"] == true).unwrap();
    let offset = true_pan(reference["file"].as_str().unwrap())
        - reference["commanded_deg"].as_f64().unwrap();
    for p in pans {
        let want = true_pan(p["file"].as_str().unwrap()) - offset;
        let got = p["estimated_deg"].as_f64().unwrap();
        assert!((got - want).abs() < 0.05, "{p}: want {want}");
    }
    // The text report ends with a [camera] section the daemon reads.
    let text = ok(&wiperd(&["calibrate", s(&rec)]));
    let snippet = &text[text.rfind("[camera]").expect("a [camera] section")..];
    let config = tmp.path().join("camera.toml");
    fs::write(&config, snippet).unwrap();
    let loaded = wiperd::daemon::config::load(&config).unwrap();
    assert!((loaded.camera.focal_px - v["focal_px"].as_f64().unwrap()).abs() < 0.06);
    assert!((loaded.camera.k1 - v["k1"].as_f64().unwrap()).abs() < 6e-5);
}

#[test]
fn the_daemons_raw_recording_of_two_positions_calibrates() {
    // `wiperd --simulate` with output.raw = true alternates home and home +
    // 5°: one pan angle pins f by the bending and k1 by what it leaves.
    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("wiperd.toml");
    fs::write(&config, "[output]\nraw = true\nsave = \"all\"\n").unwrap();
    let out = tmp.path().join("out");
    ok(&wiperd(&[
        "--simulate",
        "--config",
        s(&config),
        "--output",
        s(&out),
        "--cycles",
        "5",
    ]));
    let scene = SceneConfig::default();
    let v = calibrate_json(&out);
    assert_lens(&v, scene.focal_px, scene.k1);
}

fn refusal(dir: &Path) -> String {
    let o = wiperd(&["calibrate", s(dir)]);
    assert_eq!(o.status.code(), Some(65), "{o:?}");
    assert!(o.stdout.is_empty(), "no guess printed: {o:?}");
    let err = String::from_utf8(o.stderr).unwrap();
    assert_eq!(err.lines().count(), 1, "{err}");
    err
}

#[test]
fn one_position_and_small_pans_are_refused_in_one_line() {
    let tmp = tempfile::tempdir().unwrap();
    for (name, positions, needle) in [
        ("one", "5", "several pan positions"),
        ("small", "0,0.5,-0.4", "at least 1°"),
    ] {
        let rec = tmp.path().join(name);
        ok(&wiperd(&[
            "simulate-sequence",
            "--out",
            s(&rec),
            "--frames",
            "3",
            "--positions",
            positions,
        ]));
        let err = refusal(&rec);
        assert!(err.contains(needle), "{err}");
        assert!(err.contains("wiperd --calibrate"), "{err}");
    }
}

#[test]
fn the_calibrate_flag_does_the_whole_loop_on_the_simulator() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let file = tmp.path().join("camera.toml");
    let text = ok(&wiperd(&[
        "--calibrate",
        "--simulate",
        "--output",
        s(&out),
        "--calibration-file",
        s(&file),
    ]));
    assert!(text.contains("[camera]"), "{text}");
    let loaded = wiperd::daemon::config::load(&file).unwrap();
    let scene = SceneConfig::default();
    assert!((loaded.camera.focal_px - scene.focal_px).abs() <= 0.01 * scene.focal_px);
    assert!((loaded.camera.k1 - scene.k1).abs() <= 0.01);
    // The sweep stays as a recording that `wiperd calibrate` redoes.
    let v = calibrate_json(&out.join("calibration"));
    assert_lens(&v, scene.focal_px, scene.k1);
    assert_eq!(v["pans"].as_array().unwrap().len(), 7);
}

/// One lens of the table.
#[derive(Debug)]
struct Row {
    focal_px: f64,
    k1: f64,
    got_f: f64,
    got_f_sigma: f64,
    got_k1: f64,
    residual: f64,
    /// Stream restoration, noise PSNR and shared-view PSNR (medians), with
    /// the true and with the calibrated lens.
    true_db: (f64, f64),
    calibrated_db: (f64, f64),
}

impl Row {
    fn f_error(&self) -> f64 {
        (self.got_f - self.focal_px).abs() / self.focal_px
    }
    fn k1_error(&self) -> f64 {
        (self.got_k1 - self.k1).abs()
    }
    fn db_gap(&self) -> f64 {
        (self.true_db.0 - self.calibrated_db.0)
            .abs()
            .max((self.true_db.1 - self.calibrated_db.1).abs())
    }
    fn met(&self) -> bool {
        self.f_error() <= 0.01 && self.k1_error() <= 0.01 && self.db_gap() <= 0.5
    }
}

/// A scene with everything that disturbs calibration: shading, exposure
/// changes, drops, mud, a walker, and a pan unit that misses.
fn scene(focal_px: f64, k1: f64, photo: Photo, seed: u64) -> SceneConfig {
    SceneConfig {
        photo,
        focal_px,
        k1,
        shading: true,
        drops: 6,
        mud: 3,
        walkers: 1,
        noise_sigma: 1.5,
        max_pan_deg: 11.0,
        seed,
        ..SceneConfig::default()
    }
}

fn restore_db(spec: &SequenceSpec, model: CameraModel) -> (f64, f64) {
    let filmed = sequences::film(spec).unwrap();
    let mut restorer = RestorerKind::Stream.build(model).unwrap();
    let (results, _) = sequences::run(&filmed, restorer.as_mut()).unwrap();
    let scores = sequences::score(&filmed, &results);
    let summary = SeqSummary::new([scores.as_slice()]);
    (
        summary.noise_psnr_db.unwrap(),
        summary.common_psnr_db.unwrap(),
    )
}

fn measure(focal_px: f64, k1: f64, photo: Photo, seed: u64, frames: u32) -> Row {
    let mut sweep = SequenceSpec::new("sweep", scene(focal_px, k1, photo, seed), 7, 0.0);
    sweep.positions = vec![0.0, 3.0, -3.0, 6.0, -6.0, 10.0, -10.0];
    sweep.pan_error_deg = 0.3;
    sweep.flicker = 0.08;
    let seq = Sequence::new(sweep).unwrap();
    let images: Vec<RgbImage> = (0..seq.len()).map(|k| seq.image(k)).collect();
    let frames_in: Vec<CalibFrame> = images
        .iter()
        .enumerate()
        .map(|(k, image)| CalibFrame {
            image,
            position_deg: seq.spec().commanded_deg(k as u32),
        })
        .collect();
    let e = calibrate::estimate(&frames_in, &mut |_| {}).unwrap().lens;
    // The daemon's alternation on the same lens, restored both ways.
    let mut daily = SequenceSpec::new("daily", scene(focal_px, k1, photo, seed + 1), frames, 5.0);
    daily.pan_error_deg = 0.15;
    daily.flicker = 0.05;
    let truth = sequences::camera_model(&daily);
    let calibrated = CameraModel {
        focal_px: e.focal_px,
        k1: e.k1,
        ..truth
    };
    Row {
        focal_px,
        k1,
        got_f: e.focal_px,
        got_f_sigma: e.focal_px_sigma,
        got_k1: e.k1,
        residual: e.residual,
        true_db: restore_db(&daily, truth),
        calibrated_db: restore_db(&daily, calibrated),
    }
}

fn table(rows: &[Row]) -> String {
    let mut t = format!(
        "{:>6} {:>6} | {:>8} {:>5} {:>6} | {:>8} {:>6} | {:>5} | {:>14} {:>14} {:>5} | targets\n",
        "f",
        "k1",
        "f est",
        "±",
        "f err",
        "k1 est",
        "k1 err",
        "res",
        "dB true n/v",
        "dB calib n/v",
        "gap"
    );
    for r in rows {
        t += &format!(
            "{:>6.0} {:>6.2} | {:>8.1} {:>5.2} {:>5.2}% | {:>8.4} {:>6.4} | {:>5.2} | {:>6.2} {:>7.2} {:>6.2} {:>7.2} {:>5.2} | {}\n",
            r.focal_px,
            r.k1,
            r.got_f,
            r.got_f_sigma,
            100.0 * r.f_error(),
            r.got_k1,
            r.k1_error(),
            r.residual,
            r.true_db.0,
            r.true_db.1,
            r.calibrated_db.0,
            r.calibrated_db.1,
            r.db_gap(),
            if r.met() { "met" } else { "MISSED" }
        );
    }
    t
}

#[test]
fn two_lenses_meet_the_targets() {
    let rows = [
        measure(450.0, -0.12, Photo::China, 11, 6),
        measure(800.0, 0.0, Photo::Rocket, 12, 6),
    ];
    let t = table(&rows);
    eprintln!("{t}");
    for r in &rows {
        assert!(r.met(), "{t}");
    }
}

/// The measured table of the issue: `cargo test --test integration
/// calibrate::lens_table -- --ignored --nocapture`.
#[test]
#[ignore]
fn lens_table() {
    let lenses = [
        (450.0, -0.12, Photo::China),
        (500.0, -0.08, Photo::Rocket),
        (560.0, -0.06, Photo::China),
        (620.0, -0.1, Photo::FallenLeaf),
        (700.0, -0.03, Photo::Rocket),
        (800.0, 0.0, Photo::China),
        (800.0, -0.12, Photo::FallenLeaf),
    ];
    let rows: Vec<Row> = lenses
        .iter()
        .enumerate()
        .map(|(i, &(f, k1, photo))| measure(f, k1, photo, 100 + 2 * i as u64, 12))
        .collect();
    let t = table(&rows);
    println!("{t}");
    assert!(rows.iter().all(Row::met), "{t}");
}
