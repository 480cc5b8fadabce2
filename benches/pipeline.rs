//! How fast the whole restoration runs, angle search included, on one core:
//! issue 4 asks ≤ 15 ms for a 640x480 pair and ≤ 40 ms for 1280x720.
//!
//! Pairs come from the simulator (real photographs, drops, mud, a walker,
//! lens distortion and shading, sensor noise), rendered once. The pipeline
//! is built once per camera, as the daemon does, so the camera-dependent
//! tables are not timed, and it restores into one [`Restoration`] pair
//! after pair, as the daemon's restore stage does
//! ([`Pipeline::restore_into`]). Times are this thread's CPU time
//! (`CLOCK_THREAD_CPUTIME_ID`) so that a machine busy with other work still
//! measures what one core needs. The allocator keeps freed buffers, as in
//! the daemon (`wiperd::memory`). After the criterion runs, each stage's
//! share of the total is printed from the pipeline's own timings.

use criterion::Criterion;
use std::hint::black_box;
use std::time::Duration;
use wiperd::eval::suite::PairSpec;
use wiperd::pipeline::{Params, Pipeline, Restoration, StageTimings};
use wiperd_hal::sim::scene::{Photo, SceneConfig};

fn thread_cpu_time() -> Duration {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; the clock exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
}

/// A realistic pair at `width`×`height` (focal scaled with the width).
fn pair(width: u32, height: u32) -> (PairSpec, image::RgbImage, image::RgbImage) {
    let scale = width as f64 / 640.0;
    let scene = SceneConfig {
        photo: Photo::FallenLeaf,
        width,
        height,
        focal_px: 560.0 * scale,
        drops: 6,
        mud: 5,
        radius_px: (6.0 * scale as f32, 20.0 * scale as f32),
        walker_speed_px_s: 60.0 * scale as f32,
        max_pan_deg: 7.0,
        seed: 7,
        ..SceneConfig::default()
    };
    let spec = PairSpec::new(format!("{width}x{height}"), scene, 5.0, 1.08);
    let (a, b) = spec.render().expect("the benchmark scene renders");
    (spec, a.image, b.image)
}

fn add(acc: &mut StageTimings, t: &StageTimings) {
    acc.correction += t.correction;
    acc.angle += t.angle;
    acc.registration += t.registration;
    acc.extraction += t.extraction;
    acc.judgment += t.judgment;
    acc.removal += t.removal;
    acc.total += t.total;
}

fn main() {
    // As the daemon and `wiperd restore` do.
    wiperd::memory::keep_freed_buffers();
    let mut c = Criterion::default().configure_from_args();
    let mut shares = Vec::new();
    for (w, h) in [(640, 480), (1280, 720)] {
        let (spec, reference, rotated) = pair(w, h);
        let mut pipeline = Pipeline::new(spec.camera_model(), Params::default()).unwrap();
        let mut out = Restoration::default();
        c.bench_function(&format!("restore {w}x{h}"), |b| {
            b.iter_custom(|iters| {
                let start = thread_cpu_time();
                for _ in 0..iters {
                    pipeline
                        .restore_into(&reference, &rotated, spec.commanded_deg, &mut out)
                        .unwrap();
                    black_box(&out);
                }
                thread_cpu_time() - start
            })
        });
        let mut acc = StageTimings::default();
        let runs = 10;
        for _ in 0..runs {
            pipeline
                .restore_into(&reference, &rotated, spec.commanded_deg, &mut out)
                .unwrap();
            add(&mut acc, &out.timings);
        }
        shares.push((w, h, acc, runs));
    }
    c.final_summary();
    println!("\nstage shares (wall clock, mean of 10 restores):");
    for (w, h, t, runs) in shares {
        let pct = |v: f64| 100.0 * v / t.total;
        println!(
            "  {w}x{h}: total {:.1} ms = correction {:.0}%, angle {:.0}%, registration {:.0}%, \
             extraction {:.0}%, judgment {:.0}%, removal {:.0}%",
            t.total / runs as f64,
            pct(t.correction),
            pct(t.angle),
            pct(t.registration),
            pct(t.extraction),
            pct(t.judgment),
            pct(t.removal)
        );
    }
}
