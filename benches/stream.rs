//! How fast one frame goes through the stateful stream restorer at
//! 1280x720 on one core, models warmed up (issue 13 asks no more than 1.3x
//! today's pair restoration), beside the pair restoration of the same
//! frames; and how much memory the models hold.
//!
//! Frames come from the simulator's sequences (drops, mud, a walker, lens
//! distortion and shading, flicker, pan repeatability), rendered once and
//! pushed round and round (an even number, so the alternation holds).
//! Times are this thread's CPU time (`CLOCK_THREAD_CPUTIME_ID`), as in
//! benches/pipeline.rs.

mod common;

use common::thread_cpu_time;
use criterion::Criterion;
use std::hint::black_box;
use wiperd::pipeline::{CameraModel, Params, Pipeline, Restoration};
use wiperd::stream::{StreamFrame, StreamRestorer};
use wiperd_hal::sim::scene::{Photo, SceneConfig};
use wiperd_hal::sim::sequence::{Sequence, SequenceSpec};

fn main() {
    wiperd::memory::keep_freed_buffers();
    let mut c = Criterion::default().configure_from_args();
    let (w, h) = (1280u32, 720u32);
    let scale = w as f64 / 640.0;
    let scene = SceneConfig {
        photo: Photo::FallenLeaf,
        width: w,
        height: h,
        focal_px: 560.0 * scale,
        drops: 6,
        mud: 5,
        radius_px: (6.0 * scale as f32, 20.0 * scale as f32),
        walker_speed_px_s: 60.0 * scale as f32,
        seed: 7,
        ..SceneConfig::default()
    };
    let mut spec = SequenceSpec::new("bench", scene.clone(), 8, 5.0);
    spec.pan_error_deg = 0.15;
    spec.flicker = 0.08;
    let seq = Sequence::new(spec.clone()).expect("the benchmark sequence renders");
    let frames: Vec<(image::RgbImage, f64)> = (0..seq.len())
        .map(|k| (seq.image(k), spec.commanded_deg(k)))
        .collect();
    let model = CameraModel {
        width: w,
        height: h,
        focal_px: scene.focal_px,
        k1: scene.k1,
        shading: scene.shading,
    };
    let mut restorer = StreamRestorer::new(model, Params::default()).unwrap();
    let push = |r: &mut StreamRestorer, k: usize| {
        let (image, position) = &frames[k];
        r.push(StreamFrame {
            image,
            position_deg: Some(*position),
        })
        .unwrap()
    };
    // Warm the models up: the first pair, then a few frames.
    for k in 0..frames.len() {
        push(&mut restorer, k);
    }
    let mut next = 0;
    c.bench_function(&format!("stream frame {w}x{h}"), |b| {
        b.iter_custom(|iters| {
            let start = thread_cpu_time();
            for _ in 0..iters {
                black_box(push(&mut restorer, next));
                next = (next + 1) % frames.len();
            }
            thread_cpu_time() - start
        })
    });
    let mut pipeline = Pipeline::new(model, Params::default()).unwrap();
    let mut out = Restoration::default();
    let mut k = 0;
    c.bench_function(&format!("pair of the same frames {w}x{h}"), |b| {
        b.iter_custom(|iters| {
            let start = thread_cpu_time();
            for _ in 0..iters {
                let (a, b) = (&frames[k].0, &frames[k + 1].0);
                let pan = frames[k + 1].1 - frames[k].1;
                pipeline.restore_into(a, b, pan, &mut out).unwrap();
                black_box(&out);
                k = (k + 1) % (frames.len() - 1);
            }
            thread_cpu_time() - start
        })
    });
    c.final_summary();
    println!(
        "\nstream model memory at {w}x{h}: {:.1} MB (scene model per position, glass model, scratch)",
        restorer.model_bytes() as f64 / 1e6
    );
}
