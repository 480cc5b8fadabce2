//! A small sequence harness against the simulator's ground truth (until
//! `wiperd eval --sequences` measures the same): the sequences,
//! alternating two positions, and its metrics per frame.

use super::*;
use wiperd_hal::sim::scene::{Photo, SceneConfig, WalkerPath};
use wiperd_hal::sim::sequence::{LateDrop, Sequence, SequenceFrame, SequenceSpec};

/// A pixel is wrong when a channel is off by more than this.
const WRONG: i32 = 40;

#[derive(Debug, Clone, Copy, Default)]
pub struct FrameMetrics {
    pub noise_iou: f64,
    pub moving_recall: f64,
    pub noise_called_moving: f64,
    pub psnr_noise: f64,
    pub harm: f64,
    pub person_erased: f64,
    /// Whether the late drop (if landed) is in the noise mask (≥ half its pixels).
    pub new_drop_found: Option<bool>,
}

fn off(a: &[u8], b: &[u8]) -> i32 {
    (0..3)
        .map(|c| (a[c] as i32 - b[c] as i32).abs())
        .max()
        .unwrap()
}

pub fn metrics(out: &FrameOutput, f: &SequenceFrame) -> FrameMetrics {
    let t = &f.frame.truth;
    let clean = t.clean.as_raw();
    let (cor, res) = (out.corrected.as_raw(), out.restored.as_raw());
    let n = t.noise.len();
    let (mut inter, mut union, mut mv_hit, mut mv_all, mut nm, mut noise_n) = (0, 0, 0, 0, 0, 0);
    let (mut se, mut outside, mut harmed) = (0.0f64, 0usize, 0usize);
    for i in 0..n {
        let tn = t.noise.as_raw()[i] != 0;
        let on = out.noise.as_raw()[i] != 0;
        inter += usize::from(tn && on);
        union += usize::from(tn || on);
        let tm = t.moving.as_raw()[i] != 0;
        let om = out.moving.as_raw()[i] != 0;
        mv_all += usize::from(tm);
        mv_hit += usize::from(tm && om);
        if tn {
            noise_n += 1;
            nm += usize::from(om);
            for c in 0..3 {
                let d = res[3 * i + c] as f64 - clean[3 * i + c] as f64;
                se += d * d;
            }
        } else {
            let p = 3 * i..3 * i + 3;
            if off(&cor[p.clone()], &clean[p.clone()]) <= WRONG {
                outside += 1;
                harmed += usize::from(off(&res[p.clone()], &clean[p]) > WRONG);
            }
        }
    }
    let person_erased = f
        .people
        .iter()
        .map(|m| {
            let (mut all, mut wrong) = (0usize, 0usize);
            for (i, &v) in m.as_raw().iter().enumerate() {
                if v == 0 {
                    continue;
                }
                let p = 3 * i..3 * i + 3;
                all += 1;
                wrong += usize::from(
                    off(&cor[p.clone()], &clean[p.clone()]) <= WRONG
                        && off(&res[p.clone()], &clean[p]) > WRONG,
                );
            }
            if all == 0 {
                0.0
            } else {
                wrong as f64 / all as f64
            }
        })
        .fold(0.0, f64::max);
    let new_pixels = f.new_noise.iter().filter(|&&v| v != 0).count();
    let new_found = f
        .new_noise
        .iter()
        .zip(out.noise.iter())
        .filter(|&(&a, &b)| a != 0 && b != 0)
        .count();
    let mse = se / (3 * noise_n.max(1)) as f64;
    FrameMetrics {
        noise_iou: if union == 0 {
            1.0
        } else {
            inter as f64 / union as f64
        },
        moving_recall: if mv_all == 0 {
            1.0
        } else {
            mv_hit as f64 / mv_all as f64
        },
        noise_called_moving: nm as f64 / noise_n.max(1) as f64,
        psnr_noise: 10.0 * (255.0f64 * 255.0 / mse.max(1e-6)).log10(),
        harm: harmed as f64 / outside.max(1) as f64,
        person_erased,
        new_drop_found: (new_pixels > 0).then_some(new_found * 2 >= new_pixels),
    }
}

/// The sequences at `w`×`h` (640×480 scale; 12 frames each).
pub fn suite(w: u32, h: u32) -> Vec<SequenceSpec> {
    let s = w as f64 / 640.0;
    let scene = |seed: u64| SceneConfig {
        width: w,
        height: h,
        focal_px: 560.0 * s,
        radius_px: (6.0 * s as f32, 20.0 * s as f32),
        walkers: 1,
        seed,
        ..SceneConfig::default()
    };
    let base = |name: &str, seed: u64| {
        let mut spec = SequenceSpec::new(name, scene(seed), 12, 5.0);
        spec.pan_error_deg = 0.15;
        spec.flicker = 0.08;
        spec
    };
    // The pan moves the scene by f·tan 5° per frame: a walker at that speed
    // against it stands still in sensor pixels over every other pair.
    let cancel = 560.0 * s * 5f64.to_radians().tan() / 0.5;
    let mut slow = base("slow-walker", 11);
    slow.walkers = vec![WalkerPath {
        x_px: -60.0 * s,
        feet_px: 150.0 * s,
        height_px: 150.0 * s,
        velocity_px_s: 20.0 * s,
    }];
    let mut with_pan = base("moves-with-pan", 12);
    with_pan.walkers = vec![WalkerPath {
        x_px: 150.0 * s,
        feet_px: 160.0 * s,
        height_px: 160.0 * s,
        velocity_px_s: -cancel,
    }];
    let mut late = base("late-drop", 13);
    late.late_drop = Some(LateDrop {
        frame: 6,
        x: 0.45 * w as f64,
        y: 0.4 * h as f64,
        radius: 16.0 * s,
    });
    let mut dark = base("dark-transparent", 14);
    dark.scene.photo = Photo::FallenLeaf;
    dark.drop_strength = 0.35;
    vec![slow, with_pan, late, dark]
}

/// Runs one sequence through a fresh restorer: each frame's output and truth.
pub fn run(spec: &SequenceSpec) -> Vec<(FrameOutput, SequenceFrame)> {
    let seq = Sequence::new(spec.clone()).unwrap();
    let c = &spec.scene;
    let model = CameraModel {
        width: c.width,
        height: c.height,
        focal_px: c.focal_px,
        k1: c.k1,
        shading: c.shading,
    };
    let mut r = StreamRestorer::new(model, Params::default()).unwrap();
    let frames: Vec<SequenceFrame> = (0..seq.len()).map(|k| seq.frame(k)).collect();
    let mut outs = Vec::new();
    for f in &frames {
        outs.extend(
            r.push(StreamFrame {
                image: &f.frame.image,
                position_deg: Some(f.commanded_deg),
            })
            .unwrap(),
        );
    }
    outs.extend(r.flush());
    assert_eq!(outs.len(), frames.len());
    outs.into_iter().zip(frames).collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

/// Per sequence: medians over frames from the fifth on, the worst person
/// erased over all frames, frames until the late drop is found.
#[derive(Debug, Clone)]
pub struct Summary {
    pub name: String,
    pub noise_iou: f64,
    pub moving_recall: f64,
    pub noise_called_moving: f64,
    pub psnr_noise: f64,
    pub harm: f64,
    pub person_erased_max: f64,
    /// The same from the third frame on (the models' frames).
    pub person_erased_later: f64,
    pub drop_found_after: Option<u32>,
}

pub fn summarise(spec: &SequenceSpec, frames: &[(FrameOutput, SequenceFrame)]) -> Summary {
    let m: Vec<FrameMetrics> = frames.iter().map(|(o, f)| metrics(o, f)).collect();
    let late = |get: fn(&FrameMetrics) -> f64| median(m.iter().skip(4).map(get).collect());
    let drop_found_after = spec.late_drop.map(|d| {
        m.iter()
            .enumerate()
            .skip(d.frame as usize)
            .find(|(_, x)| x.new_drop_found == Some(true))
            .map(|(k, _)| k as u32 - d.frame)
            .unwrap_or(u32::MAX)
    });
    Summary {
        name: spec.name.clone(),
        noise_iou: late(|x| x.noise_iou),
        moving_recall: late(|x| x.moving_recall),
        noise_called_moving: late(|x| x.noise_called_moving),
        psnr_noise: late(|x| x.psnr_noise),
        harm: late(|x| x.harm),
        person_erased_max: m.iter().map(|x| x.person_erased).fold(0.0, f64::max),
        person_erased_later: m
            .iter()
            .skip(2)
            .map(|x| x.person_erased)
            .fold(0.0, f64::max),
        drop_found_after,
    }
}

pub fn table(rows: &[Summary]) -> String {
    let mut s = format!(
        "{:<18} {:>6} {:>7} {:>7} {:>7} {:>9} {:>7} {:>7} {:>5}\n",
        "sequence", "iou", "recall", "n→mov", "psnr", "harm", "erased", "er.≥2", "drop"
    );
    for r in rows {
        s += &format!(
            "{:<18} {:>6.3} {:>7.3} {:>7.3} {:>7.2} {:>9.2e} {:>7.3} {:>7.3} {:>5}\n",
            r.name,
            r.noise_iou,
            r.moving_recall,
            r.noise_called_moving,
            r.psnr_noise,
            r.harm,
            r.person_erased_max,
            r.person_erased_later,
            r.drop_found_after
                .map(|d| d.to_string())
                .unwrap_or("-".into())
        );
    }
    s
}

/// Writes each frame's corrected, restored, noise and moving images as
/// `DIR/NAME-K-*.png`, for looking at.
pub fn write_pngs(dir: &std::path::Path, name: &str, frames: &[(FrameOutput, SequenceFrame)]) {
    std::fs::create_dir_all(dir).unwrap();
    for (o, f) in frames {
        let k = f.index;
        o.corrected
            .save(dir.join(format!("{name}-{k:02}-corrected.png")))
            .unwrap();
        o.restored
            .save(dir.join(format!("{name}-{k:02}-restored.png")))
            .unwrap();
        o.noise
            .save(dir.join(format!("{name}-{k:02}-noise.png")))
            .unwrap();
        o.moving
            .save(dir.join(format!("{name}-{k:02}-moving.png")))
            .unwrap();
        f.frame
            .truth
            .noise
            .save(dir.join(format!("{name}-{k:02}-truth-noise.png")))
            .unwrap();
    }
}

#[test]
#[ignore = "the full sequence table at 640x480: cargo test --release --lib stream::harness -- --ignored --nocapture"]
fn sequence_table() {
    let mut rows = Vec::new();
    for spec in suite(640, 480) {
        let frames = run(&spec);
        if let Some(dir) = std::env::var_os("STREAM_PNG") {
            write_pngs(std::path::Path::new(&dir), &spec.name, &frames);
        }
        for (o, f) in &frames {
            let m = metrics(o, f);
            eprintln!(
                "{} {:2} age {} {:?} {:?}",
                spec.name, f.index, o.model_age, o.status, m
            );
        }
        rows.push(summarise(&spec, &frames));
    }
    eprintln!("{}", table(&rows));
}
