//! How fast the simulator renders: the daemon's `--simulate` mode needs
//! 30 frames/s at 640x480 on one core. `render_image` is what the simulated
//! camera does per frame; `render` adds the ground truth.
//!
//! Times are this thread's CPU time (`CLOCK_THREAD_CPUTIME_ID`), not wall
//! time, so that a machine shared with other work still measures what one
//! core needs.

use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use std::time::Duration;
use wiperd_hal::sim::scene::{Photo, Scene, SceneConfig};

fn thread_cpu_time() -> Duration {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; the clock exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
}

/// Runs `f` `iters` times and returns the CPU time it took.
fn cpu_time(iters: u64, mut f: impl FnMut(u64)) -> Duration {
    let start = thread_cpu_time();
    for n in 0..iters {
        f(n);
    }
    thread_cpu_time() - start
}

fn scene(photo: Photo) -> Scene {
    Scene::new(SceneConfig {
        photo,
        drops: 8,
        mud: 4,
        ..SceneConfig::default()
    })
    .unwrap()
}

fn render(c: &mut Criterion) {
    let mut group = c.benchmark_group("simulator_cpu");
    group.sample_size(20);
    for photo in [Photo::China, Photo::FallenLeaf] {
        let scene = scene(photo);
        let pan = |n: u64| 5.0 * (n % 2) as f64;
        group.bench_function(format!("render_image_640x480_{photo}"), |b| {
            b.iter_custom(|iters| {
                cpu_time(iters, |n| {
                    black_box(scene.render_image(pan(n), n as f64 * 0.033, 1.0, n));
                })
            })
        });
        group.bench_function(format!("render_with_truth_640x480_{photo}"), |b| {
            b.iter_custom(|iters| {
                cpu_time(iters, |n| {
                    black_box(scene.render(pan(n), n as f64 * 0.033, 1.0, n));
                })
            })
        });
    }
    group.bench_function("scene_new_640x480", |b| {
        b.iter_custom(|iters| {
            cpu_time(iters, |_| {
                black_box(scene(Photo::China));
            })
        })
    });
    group.finish();
}

criterion_group!(benches, render);
criterion_main!(benches);
