//! How fast the simulator renders: the daemon's `--simulate` mode needs
//! 30 frames/s at 640x480 on one core, truth included.

use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use wiperd_hal::sim::scene::{Photo, Scene, SceneConfig};

fn render(c: &mut Criterion) {
    let mut group = c.benchmark_group("simulator");
    group.sample_size(30);
    for photo in [Photo::China, Photo::FallenLeaf] {
        let scene = Scene::new(SceneConfig {
            photo,
            drops: 8,
            mud: 4,
            ..SceneConfig::default()
        })
        .unwrap();
        let mut n = 0u64;
        group.bench_function(format!("render_640x480_{photo}"), |b| {
            b.iter(|| {
                n += 1;
                black_box(scene.render(5.0 * (n % 2) as f64, n as f64 * 0.033, 1.0, n))
            })
        });
    }
    group.bench_function("scene_new_640x480", |b| {
        b.iter(|| {
            black_box(
                Scene::new(SceneConfig {
                    drops: 8,
                    mud: 4,
                    ..SceneConfig::default()
                })
                .unwrap(),
            )
        })
    });
    group.finish();
}

criterion_group!(benches, render);
criterion_main!(benches);
