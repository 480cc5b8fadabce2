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

/// The standard flags of [`write_pair`]'s pair.
const OK: [&str; 4] = ["--pan-deg", "5", "--focal-px", "560"];

fn restore_into(a: &str, b: &str, out: &Path) -> Output {
    restore_with(a, b, &OK, out)
}

fn restore_with(a: &str, b: &str, flags: &[&str], out: &Path) -> Output {
    let mut all = vec!["restore", a, b];
    all.extend_from_slice(flags);
    all.extend_from_slice(&["--out", out.to_str().unwrap()]);
    wiperd(&all)
}

fn read_report(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap()
}

#[test]
fn impossible_calibrations_are_refused_as_the_config_refuses_them() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = write_pair(tmp.path());
    let out = tmp.path().join("out");
    for focal in ["1", "0.001", "5e-324", "1e9"] {
        refused(
            &[&a, &b, "--pan-deg", "5", "--focal-px", focal],
            &out,
            "--focal-px: must be 85.7 to 36668 pixels",
        );
    }
    for (flag, value, needle) in [
        ("--k1", "1e308", "--k1: must be between -1 and 1, got 1e308"),
        // A lens curve that folds inside the frame (the corner at r = 0.71).
        ("--k1", "-0.5", "--k1: must be above -0.29"),
        ("--t1", "1000", "--t1:"),
    ] {
        let mut args = vec![a.as_str(), b.as_str()];
        args.extend_from_slice(&OK);
        args.extend_from_slice(&[flag, value]);
        refused(&args, &out, needle);
    }
}

#[test]
fn the_reported_angle_is_inside_its_search_window() {
    // The pair was panned 5.3°; commanded 0 ± 1 cannot reach it.
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = write_pair(tmp.path());
    let out = tmp.path().join("out");
    let o = restore_with(&a, &b, &["--pan-deg", "0", "--focal-px", "560"], &out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let pan = read_report(&out)["pan_deg"].as_f64().unwrap();
    assert!((-1.0..=1.0).contains(&pan), "pan {pan} outside 0 ± 1");
}

/// `bytes` cut right after the header of its first scan (SOS).
fn cut_after_scan_header(bytes: &[u8]) -> &[u8] {
    let sos = bytes
        .windows(2)
        .position(|w| w == [0xFF, 0xDA])
        .expect("a scan");
    let len = u16::from_be_bytes([bytes[sos + 2], bytes[sos + 3]]) as usize;
    &bytes[..sos + 2 + len]
}

#[test]
fn a_truncated_jpeg_is_refused_naming_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = pair(Photo::China, 5.0, 3);
    let (a, b) = spec.render().unwrap();
    let (ja, jb) = (tmp.path().join("a.jpg"), tmp.path().join("b.jpg"));
    a.image.save(&ja).unwrap();
    b.image.save(&jb).unwrap();
    let (ja, jb) = (ja.to_str().unwrap(), jb.to_str().unwrap());
    // The whole files restore.
    let whole = tmp.path().join("whole");
    let o = restore_into(ja, jb, &whole);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let bytes = std::fs::read(jb).unwrap();
    let out = tmp.path().join("out");
    for (name, cut) in [
        ("scan.jpg", cut_after_scan_header(&bytes)),
        ("tenth.jpg", &bytes[..bytes.len() / 10]),
        ("half.jpg", &bytes[..bytes.len() / 2]),
        ("no-eoi.jpg", &bytes[..bytes.len() - 2]),
    ] {
        let p = tmp.path().join(name);
        std::fs::write(&p, cut).unwrap();
        let mut args = vec![ja, p.to_str().unwrap()];
        args.extend_from_slice(&OK);
        refused(&args, &out, name);
        let mut args = vec![ja, p.to_str().unwrap()];
        args.extend_from_slice(&OK);
        refused(&args, &out, "truncated JPEG");
    }
}

/// A PNG whose header claims `w`×`h` 16-bit RGBA and whose image data is
/// a few bytes of a zlib stream: only a decoder that trusts the header
/// before reading the data allocates for it.
fn png_claiming(w: u32, h: u32) -> Vec<u8> {
    fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        let start = out.len();
        out.extend_from_slice(kind);
        out.extend_from_slice(data);
        // CRC-32 (ISO 3309) of the type and data.
        let mut crc = !0u32;
        for &byte in &out[start..] {
            crc ^= byte as u32;
            for _ in 0..8 {
                crc = if crc & 1 != 0 {
                    (crc >> 1) ^ 0xEDB8_8320
                } else {
                    crc >> 1
                };
            }
        }
        out.extend_from_slice(&(!crc).to_be_bytes());
    }
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[16, 6, 0, 0, 0]); // 16-bit RGBA
    chunk(&mut png, b"IHDR", &ihdr);
    chunk(&mut png, b"IDAT", &[0x78, 0x01, 0x00, 0x00]);
    chunk(&mut png, b"IEND", &[]);
    png
}

/// A small JPEG whose frame header (SOF0) claims `w`×`h`.
fn jpeg_claiming(w: u16, h: u16) -> Vec<u8> {
    let mut bytes = Vec::new();
    RgbImage::from_pixel(64, 64, image::Rgb([90, 120, 40]))
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Jpeg,
        )
        .unwrap();
    let sof = bytes
        .windows(2)
        .position(|p| p == [0xFF, 0xC0])
        .expect("a baseline frame header");
    bytes[sof + 5..sof + 7].copy_from_slice(&h.to_be_bytes());
    bytes[sof + 7..sof + 9].copy_from_slice(&w.to_be_bytes());
    bytes
}

#[test]
fn frames_too_large_are_refused_from_the_header_within_a_small_address_space() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, _) = write_pair(tmp.path());
    let out = tmp.path().join("out");
    let files = [
        ("wide.png", png_claiming(8192, 8192)),
        ("tall.jpg", jpeg_claiming(8000, 8000)),
    ];
    for (name, bytes) in files {
        let p = tmp.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        // Under a 1 GiB address space: refused from the header, no abort.
        let o = Command::new("prlimit")
            .arg("--as=1073741824")
            .arg(env!("CARGO_BIN_EXE_wiperd"))
            .args(["restore", p.to_str().unwrap(), &a])
            .args(OK)
            .args(["--out", out.to_str().unwrap()])
            .output()
            .expect("prlimit runs");
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(65), "{name}: {err}");
        assert_eq!(err.trim_end().lines().count(), 1, "not one line: {err}");
        assert!(err.contains(name) && err.contains("too large"), "{err}");
        assert!(!out.exists());
    }
}

#[test]
fn a_250_character_out_name_works() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = write_pair(tmp.path());
    let out = tmp.path().join("o".repeat(250));
    let o = restore_into(&a, &b, &out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in wiperd::restore::OUTPUT_FILES {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    assert_eq!(std::fs::read_dir(&out).unwrap().count(), 6, "leftovers");
}

/// Runs `wiperd restore` as user `nobody` when the tests run as root (who
/// ignores permission bits), as the current user otherwise.
fn restore_unprivileged(a: &str, b: &str, out: &Path) -> Output {
    use std::os::unix::process::CommandExt;
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_wiperd"));
    cmd.args(["restore", a, b]).args(OK).arg("--out").arg(out);
    if is_root() {
        cmd.uid(65534).gid(65534);
    }
    cmd.output().expect("wiperd runs")
}

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() == 0 }
}

fn chmod(p: &Path, mode: u32) {
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(p, std::fs::Permissions::from_mode(mode)).unwrap();
}

#[test]
fn a_writable_out_in_an_unwritable_parent_works() {
    let tmp = tempfile::tempdir().unwrap();
    chmod(tmp.path(), 0o755);
    let (a, b) = write_pair(tmp.path());
    let parent = tmp.path().join("locked");
    let out = parent.join("out");
    std::fs::create_dir_all(&out).unwrap();
    chmod(&out, 0o777);
    chmod(&parent, 0o555);
    let o = restore_unprivileged(&a, &b, &out);
    chmod(&parent, 0o755);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in wiperd::restore::OUTPUT_FILES {
        assert!(out.join(f).is_file(), "{f} missing");
    }
}

/// The outputs' bytes, by file.
fn contents(out: &Path) -> Vec<Vec<u8>> {
    wiperd::restore::OUTPUT_FILES
        .iter()
        .map(|f| std::fs::read(out.join(f)).unwrap())
        .collect()
}

#[test]
fn a_failure_midway_leaves_the_old_outputs_intact() {
    let tmp = tempfile::tempdir().unwrap();
    chmod(tmp.path(), 0o755);
    let (a, b) = write_pair(tmp.path());
    let out = tmp.path().join("out");
    let old: Vec<Vec<u8>> = (0..6).map(|k| format!("old {k}").into_bytes()).collect();
    std::fs::create_dir(&out).unwrap();
    for (f, bytes) in wiperd::restore::OUTPUT_FILES.iter().zip(&old) {
        std::fs::write(out.join(f), bytes).unwrap();
    }

    // Something not a file where an output goes: refused, nothing touched.
    let in_the_way = out.join(wiperd::restore::OUTPUT_FILES[4]);
    std::fs::remove_file(&in_the_way).unwrap();
    std::fs::create_dir(&in_the_way).unwrap();
    let o = restore_into(&a, &b, &out);
    assert_eq!(o.status.code(), Some(74));
    assert!(String::from_utf8_lossy(&o.stderr).contains("moving.png"));
    std::fs::remove_dir(&in_the_way).unwrap();
    std::fs::write(&in_the_way, &old[4]).unwrap();
    assert_eq!(contents(&out), old);

    if !is_root() {
        eprintln!("skipped the sticky-directory case: it needs root to own a file");
        return;
    }
    // A sticky --out that `nobody` may write in, whose second output belongs
    // to root: `nobody` may replace the first but not the second, midway.
    chmod(&out, 0o1777);
    for f in wiperd::restore::OUTPUT_FILES {
        if f != wiperd::restore::OUTPUT_FILES[1] {
            std::os::unix::fs::chown(out.join(f), Some(65534), Some(65534)).unwrap();
        }
    }
    let o = restore_unprivileged(&a, &b, &out);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(74), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "not one line: {err}");
    assert_eq!(contents(&out), old, "old outputs changed: {err}");
    let names: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 6, "leftovers: {names:?}");
}
