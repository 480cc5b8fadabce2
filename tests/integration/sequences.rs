//! `wiperd eval --sequences --quick --json`: the sequence suite runs every
//! sequence with both restorers, scores every frame, and reproduces the pair
//! method's known failure (a person moving with the pan is erased).

use serde_json::Value;
use std::process::Command;

#[test]
fn the_quick_sequence_suite_scores_every_frame_of_both_restorers() {
    let o = Command::new(env!("CARGO_BIN_EXE_wiperd"))
        .args(["eval", "--sequences", "--quick", "--json"])
        .output()
        .expect("wiperd runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["failures"].as_array().unwrap().len(), 0);
    let runs = report["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 14, "seven sequences, two restorers");
    for run in runs {
        let frames = run["frames"].as_array().unwrap();
        assert_eq!(frames.len(), 8, "{}", run["sequence"]);
        for f in frames {
            for key in ["noise_iou", "harm", "noise_psnr_db", "common_psnr_db"] {
                assert!(
                    f[key].is_f64(),
                    "{} {} frame {}: {key}",
                    run["sequence"],
                    run["restorer"],
                    f["index"]
                );
            }
        }
        if run["sequence"] == "drop-lands" {
            assert!(run["summary"]["new_drop_frames"].is_u64(), "{run}");
        }
    }
    let pair_mover = runs
        .iter()
        .find(|r| r["sequence"] == "moves-with-pan" && r["restorer"] == "pair")
        .unwrap();
    let erased = pair_mover["summary"]["person_erased_max"].as_f64().unwrap();
    assert!(
        erased > 0.5,
        "the pair method erases a person moving with the pan: {erased}"
    );
    let overall = report["overall"].as_array().unwrap();
    let names: Vec<&str> = overall.iter().map(|o| o[0].as_str().unwrap()).collect();
    assert_eq!(names, ["stream", "pair"]);
    assert!(
        overall
            .iter()
            .all(|o| o[1]["targets"].as_array().unwrap().len() == 6)
    );
}
