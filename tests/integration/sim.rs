//! `wiperd simulate-pair` and `wiperd eval` end to end (the simulated rig
//! itself is tested in the HAL's own tests, hal/tests/).

#[test]
fn simulate_pair_writes_its_files() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pair");
    let run = |extra: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_wiperd"))
            .args([
                "simulate-pair",
                "--seed",
                "7",
                "--pan-deg",
                "-5",
                "--width",
                "320",
                "--height",
                "240",
            ])
            .args(["--focal-px", "280", "--out"])
            .arg(&out)
            .args(extra)
            .output()
            .unwrap()
    };
    let status = run(&[]);
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    for name in wiperd::eval::PAIR_FILES {
        assert!(out.join(name).is_file(), "{name} missing");
    }
    let truth: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("truth.json")).unwrap()).unwrap();
    assert_eq!(truth["commanded_pan_deg"], -5.0);
    let true_deg = truth["true_pan_deg"].as_f64().unwrap();
    assert!((true_deg + 5.0).abs() <= 0.25 && true_deg != -5.0);
    assert_eq!(truth["focal_px"], 280.0);
    assert!(
        truth["restore_command"]
            .as_str()
            .unwrap()
            .starts_with("wiperd restore ")
    );
    let noise = image::open(out.join("noise.png")).unwrap().to_luma8();
    assert_eq!(noise.dimensions(), (320, 240));
    assert!(noise.pixels().any(|p| p[0] == 255));
    let reference = image::open(out.join("reference.png")).unwrap().to_rgb8();
    let rotated = image::open(out.join("rotated.png")).unwrap().to_rgb8();
    assert_ne!(reference, rotated);
    // A second run refuses the non-empty directory and leaves it as it was.
    let again = run(&[]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("not empty"));
    assert_eq!(
        image::open(out.join("reference.png")).unwrap().to_rgb8(),
        reference
    );
    // Bad input fails with a message and writes nothing.
    let bad = dir.path().join("bad");
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_wiperd"))
        .args(["simulate-pair", "--pan-deg", "40", "--out"])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!status.status.success());
    assert!(!bad.exists());
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        1,
        "no temporary left behind"
    );
}
#[test]
fn eval_quick_prints_json_and_writes_a_sheet() {
    let dir = tempfile::tempdir().unwrap();
    let sheet = dir.path().join("sheet.png");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_wiperd"))
        .args(["eval", "--quick", "--json", "--sheet", "2", "--sheet-out"])
        .arg(&sheet)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let pairs = report["pairs"].as_array().unwrap();
    assert_eq!(pairs.len(), 8);
    for p in pairs {
        let err = p["angle_error_deg"].as_f64().unwrap();
        assert!(err.is_finite() && err >= 0.0);
        assert!(
            (p["true_deg"].as_f64().unwrap() - p["commanded_deg"].as_f64().unwrap()).abs() <= 0.25
        );
    }
    assert_eq!(report["summary"]["targets"].as_array().unwrap().len(), 7);
    // Eight 640x480 panels, four to a row, 4 px apart.
    let img = image::open(&sheet).unwrap();
    assert_eq!(
        (img.width(), img.height()),
        (4 * 640 + 5 * 4, 2 * 480 + 3 * 4)
    );
    // A pair index outside the suite is a usage error.
    let bad = std::process::Command::new(env!("CARGO_BIN_EXE_wiperd"))
        .args(["eval", "--quick", "--sheet", "99", "--sheet-out"])
        .arg(dir.path().join("x.png"))
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(64));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("not a pair"));
}
