//! `wiperd restore` end to end: on simulated pairs against their ground
//! truth, and refusing bad input with one line and no output.

use image::{GrayImage, RgbImage};
use std::path::Path;
use std::process::{Command, Output};
use wiperd::eval::suite::PairSpec;
use wiperd::pipeline::{Params, Pipeline, RegionKind};
use wiperd_hal::sim::scene::{Photo, SceneConfig};

fn wiperd(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_wiperd"))
        .args(args)
        .output()
        .expect("wiperd runs")
}

fn pair(photo: Photo, commanded: f64, seed: u64) -> PairSpec {
    let scene = SceneConfig {
        photo,
        drops: 6,
        mud: 4,
        seed,
        max_pan_deg: 7.0,
        ..SceneConfig::default()
    };
    PairSpec::new(format!("{photo}"), scene, commanded, 1.06)
}

/// Pixels set in both masks, and in either.
fn overlap(a: &GrayImage, b: &GrayImage) -> (usize, usize) {
    let both = a
        .pixels()
        .zip(b.pixels())
        .filter(|(p, q)| p[0] != 0 && q[0] != 0)
        .count();
    let either = a
        .pixels()
        .zip(b.pixels())
        .filter(|(p, q)| p[0] != 0 || q[0] != 0)
        .count();
    (both, either)
}

fn mse_over(a: &RgbImage, b: &RgbImage, mask: &GrayImage) -> f64 {
    let (mut sum, mut n) = (0.0, 0usize);
    for ((p, q), m) in a.pixels().zip(b.pixels()).zip(mask.pixels()) {
        if m[0] != 0 {
            for c in 0..3 {
                sum += (p[c] as f64 - q[c] as f64).powi(2);
            }
            n += 3;
        }
    }
    sum / n.max(1) as f64
}

/// Typical pairs. (A drop lying on a moving object in both frames is a known
/// hard case, left out here: see the eval suite for the whole spread.)
#[test]
fn simulated_pairs_are_restored_against_their_truth() {
    for (photo, commanded, seed) in [(Photo::Rocket, 5.0, 13), (Photo::FallenLeaf, -5.5, 12)] {
        let spec = pair(photo, commanded, seed);
        let (reference, rotated) = spec.render().unwrap();
        let mut pipeline = Pipeline::new(spec.camera_model(), Params::default()).unwrap();
        let r = pipeline
            .restore(&reference.image, &rotated.image, commanded)
            .unwrap();
        let err = (r.pan_deg - spec.true_deg).abs();
        assert!(
            err < 0.02,
            "{photo}: angle {} vs true {}",
            r.pan_deg,
            spec.true_deg
        );

        let truth = &reference.truth;
        let (both, either) = overlap(&r.noise_reference, &truth.noise);
        let iou = both as f64 / either as f64;
        assert!(iou > 0.6, "{photo}: noise IoU {iou:.2}");

        // Inside the true noise, the restored frame is far closer to the
        // clean scene than the corrected input was.
        let before = mse_over(&r.corrected_reference, &truth.clean, &truth.noise);
        let after = mse_over(&r.restored_reference, &truth.clean, &truth.noise);
        let gain_db = 10.0 * (before / after).log10();
        assert!(gain_db > 8.0, "{photo}: noise PSNR gain {gain_db:.1} dB");

        // The walker is reported where it was, and little noise is called moving.
        let (on_walker, _) = overlap(&r.moving, &truth.moving);
        let walker = truth.moving.pixels().filter(|p| p[0] != 0).count();
        assert!(
            on_walker as f64 > 0.6 * walker as f64,
            "{photo}: {on_walker} of {walker} walker pixels"
        );
        let (noise_moving, _) = overlap(&r.moving, &truth.noise);
        let noise = truth.noise.pixels().filter(|p| p[0] != 0).count();
        assert!(
            (noise_moving as f64) < 0.1 * noise as f64,
            "{photo}: {noise_moving} noise pixels called moving"
        );
        assert!(r.regions.iter().any(|g| g.kind == RegionKind::Moving));
    }
}

fn write_pair(dir: &Path) -> (String, String) {
    let spec = pair(Photo::China, 5.0, 3);
    let (a, b) = spec.render().unwrap();
    let (ra, rb) = (dir.join("reference.png"), dir.join("rotated.png"));
    a.image.save(&ra).unwrap();
    b.image.save(&rb).unwrap();
    (ra.display().to_string(), rb.display().to_string())
}

#[test]
fn restore_writes_every_output_and_a_report() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = write_pair(tmp.path());
    let out = tmp.path().join("out");
    let o = wiperd(&[
        "restore",
        &a,
        &b,
        "--pan-deg",
        "5",
        "--focal-px",
        "560",
        "--k1",
        "-0.06",
        "--shading",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in wiperd::restore::OUTPUT_FILES {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let img = image::open(out.join("restored_reference.png")).unwrap();
    assert_eq!((img.width(), img.height()), (640, 480));
    let mask = image::open(out.join("noise_reference.png"))
        .unwrap()
        .to_luma8();
    assert!(mask.pixels().all(|p| p[0] == 0 || p[0] == 255));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let pan = report["pan_deg"].as_f64().unwrap();
    assert!((pan - 5.0).abs() < 0.3, "pan {pan}");
    let regions = report["regions"].as_array().unwrap();
    assert!(!regions.is_empty());
    for r in regions {
        let kind = r["kind"].as_str().unwrap();
        assert!(
            ["noise_reference", "noise_rotated", "moving"].contains(&kind),
            "{kind}"
        );
        assert_eq!(r["bbox"].as_array().unwrap().len(), 4);
        assert!(r["pixels"].as_u64().unwrap() > 0);
        assert!(r["e_reference"].is_number() && r["e_rotated"].is_number());
    }
    for stage in [
        "correction",
        "angle",
        "registration",
        "extraction",
        "judgment",
        "removal",
        "total",
    ] {
        assert!(report["timings_ms"][stage].is_number(), "timing {stage}");
    }
    // No staging directory is left behind.
    let leftovers: Vec<_> = std::fs::read_dir(tmp.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains("wiperd-tmp"))
        .collect();
    assert!(leftovers.is_empty());
}

/// Runs a restore that must fail: non-zero exit, one line on stderr that
/// contains `needle`, and no output directory.
fn refused(args: &[&str], out: &Path, needle: &str) {
    let mut all: Vec<&str> = vec!["restore"];
    all.extend_from_slice(args);
    all.extend_from_slice(&["--out", out.to_str().unwrap()]);
    let o = wiperd(&all);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "accepted {args:?}");
    assert_eq!(err.trim_end().lines().count(), 1, "not one line: {err}");
    assert!(err.contains(needle), "{err:?} does not name {needle:?}");
    assert!(!out.exists(), "partial output for {args:?}");
}

#[test]
fn bad_input_is_refused_with_one_line_and_no_output() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = write_pair(tmp.path());
    let out = tmp.path().join("out");
    let small = tmp.path().join("small.png");
    RgbImage::new(320, 240).save(&small).unwrap();
    let text = tmp.path().join("notes.png");
    std::fs::write(&text, "not an image").unwrap();
    let huge = tmp.path().join("huge.png");
    GrayImage::new(9000, 16).save(&huge).unwrap();
    let (small, text, huge) = (
        small.to_str().unwrap(),
        text.to_str().unwrap(),
        huge.to_str().unwrap(),
    );
    let ok = ["--pan-deg", "5", "--focal-px", "560"];

    refused(&[&a, small, ok[0], ok[1], ok[2], ok[3]], &out, "small.png");
    refused(&[&a, text, ok[0], ok[1], ok[2], ok[3]], &out, "notes.png");
    refused(&[huge, &b, ok[0], ok[1], ok[2], ok[3]], &out, "too large");
    refused(
        &[&a, "missing.png", ok[0], ok[1], ok[2], ok[3]],
        &out,
        "missing.png",
    );
    refused(
        &[&a, &b, "--pan-deg", "5", "--focal-px", "0"],
        &out,
        "--focal-px",
    );
    refused(
        &[&a, &b, "--pan-deg", "5", "--focal-px", "-3"],
        &out,
        "--focal-px",
    );
    refused(
        &[&a, &b, "--pan-deg", "45", "--focal-px", "560"],
        &out,
        "--pan-deg",
    );
    refused(
        &[&a, &b, "--pan-deg", "-50", "--focal-px", "560"],
        &out,
        "--pan-deg",
    );
    refused(
        &[&a, &b, "--pan-deg", "NaN", "--focal-px", "560"],
        &out,
        "--pan-deg",
    );
    refused(
        &[&a, &b, "--pan-deg", "5", "--focal-px", "inf"],
        &out,
        "--focal-px",
    );
    refused(
        &[&a, &b, "--pan-deg", "5", "--focal-px", "560", "--k1", "nan"],
        &out,
        "--k1",
    );
    refused(
        &[&a, &b, "--pan-deg", "5", "--focal-px", "560", "--t2", "1.5"],
        &out,
        "--t2",
    );
}
