//! The stream restorer's contract: one output per frame, in push order;
//! determinism; chain breaks and resets.

use super::*;
use wiperd_hal::sim::scene::{Scene, SceneConfig};

const W: u32 = 320;
const H: u32 = 240;

fn scene() -> Scene {
    Scene::new(SceneConfig {
        width: W,
        height: H,
        focal_px: 280.0,
        k1: -0.04,
        seed: 3,
        ..SceneConfig::default()
    })
    .unwrap()
}

fn model() -> CameraModel {
    CameraModel {
        width: W,
        height: H,
        focal_px: 280.0,
        k1: -0.04,
        shading: true,
    }
}

fn restorer() -> StreamRestorer {
    StreamRestorer::new(model(), Params::default()).unwrap()
}

/// Frames alternating between positions 0° and 5°, one every half second.
fn frames(scene: &Scene, n: usize) -> Vec<(RgbImage, f64)> {
    (0..n)
        .map(|i| {
            let pos = if i % 2 == 0 { 0.0 } else { 5.0 };
            (scene.render_image(pos, i as f64 * 0.5, 1.0, i as u64), pos)
        })
        .collect()
}

fn push_one(r: &mut StreamRestorer, image: &RgbImage, position: f64) -> Vec<FrameOutput> {
    r.push(StreamFrame {
        image,
        position_deg: Some(position),
    })
    .unwrap()
}

fn push_all(r: &mut StreamRestorer, frames: &[(RgbImage, f64)]) -> Vec<FrameOutput> {
    let mut out = Vec::new();
    for (img, pos) in frames {
        out.extend(
            r.push(StreamFrame {
                image: img,
                position_deg: Some(*pos),
            })
            .unwrap(),
        );
    }
    out.extend(r.flush());
    out
}

#[test]
fn every_frame_gets_one_output_in_push_order() {
    let s = scene();
    let fs = frames(&s, 5);
    let mut r = restorer();
    let first = r.push(StreamFrame {
        image: &fs[0].0,
        position_deg: Some(0.0),
    });
    assert!(
        first.unwrap().is_empty(),
        "the first frame waits for its partner"
    );
    let second = push_one(&mut r, &fs[1].0, 5.0);
    assert_eq!(second.iter().map(|o| o.index).collect::<Vec<_>>(), [0, 1]);
    for (k, (img, pos)) in fs.iter().enumerate().skip(2) {
        let got = r
            .push(StreamFrame {
                image: img,
                position_deg: Some(*pos),
            })
            .unwrap();
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].index, k as u64);
        assert_eq!(got[0].status, FrameStatus::Restored);
        let pan = got[0].estimated_pan_deg.unwrap();
        let want = if k % 2 == 0 { -5.0 } else { 5.0 };
        assert!((pan - want).abs() < 0.2, "frame {k}: pan {pan}");
    }
    assert!(r.flush().is_empty(), "nothing held after a pair");
}

#[test]
fn the_first_pair_reports_the_pipelines_noise_and_replaces_nothing() {
    let s = scene();
    let fs = frames(&s, 2);
    let out = push_all(&mut restorer(), &fs);
    let want = Pipeline::new(model(), Params::default())
        .unwrap()
        .restore(&fs[0].0, &fs[1].0, 5.0)
        .unwrap();
    for o in &out {
        assert_eq!(o.status, FrameStatus::Restored);
        assert_eq!(o.fills_withheld, Some(WithheldReason::ModelsYoung));
        assert!(o.restored == o.corrected, "frame {}: a fill", o.index);
        assert!(o.inpainted.iter().all(|&v| v == 0));
    }
    assert!(out[0].noise == want.noise_reference);
    assert!(out[1].noise == want.noise_rotated);
    assert!(
        want.restored_reference != want.corrected_reference,
        "the pair would fill"
    );
    assert!(out[0].corrected == want.corrected_reference);
    assert!(out[1].corrected == want.corrected_rotated);
    assert!(out[0].noise_fraction > 0.0, "the scene has drops");
}

#[test]
fn the_same_frames_give_byte_identical_outputs() {
    let s = scene();
    let fs = frames(&s, 6);
    let a = push_all(&mut restorer(), &fs);
    // A restorer that saw another stream first, then was reset.
    let mut used = restorer();
    push_all(&mut used, &frames(&s, 3)[1..]);
    used.reset(ResetReason::CameraReopened);
    let b = push_all(&mut used, &fs);
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.status, y.status);
        assert!(x.restored == y.restored, "frame {}", x.index);
        assert!(x.noise == y.noise && x.moving == y.moving && x.inpainted == y.inpainted);
        assert_eq!(x.movers, y.movers);
        assert_eq!(x.estimated_pan_deg, y.estimated_pan_deg);
        assert_eq!(x.model_age, y.model_age);
    }
}

#[test]
fn chain_breaks_pass_frames_through_and_say_why() {
    let s = scene();
    let fs = frames(&s, 4);
    let mut r = restorer();
    let push = |r: &mut StreamRestorer, k: usize, pos: Option<f64>| {
        r.push(StreamFrame {
            image: &fs[k].0,
            position_deg: pos,
        })
        .unwrap()
    };
    assert!(push(&mut r, 0, Some(0.0)).is_empty());
    // The pan unit did not move: the held frame goes out unrestored, the
    // models reset, and this frame starts a new chain.
    let out = push(&mut r, 1, Some(0.0));
    assert_eq!(out.len(), 1);
    assert_eq!(out[0].index, 0);
    assert_eq!(out[0].status, FrameStatus::PassedThrough(PassReason::NoPan));
    assert_eq!(out[0].reset, Some(ResetReason::PanDidNotMove));
    assert!(out[0].restored == out[0].corrected);
    assert!(out[0].noise.iter().all(|&v| v == 0));
    // An unknown position: passed through at once.
    let out = push(&mut r, 2, None);
    assert_eq!(
        out.iter().map(|o| (o.index, o.status)).collect::<Vec<_>>(),
        [
            (1, FrameStatus::PassedThrough(PassReason::Alone)),
            (2, FrameStatus::PassedThrough(PassReason::UnknownPosition))
        ]
    );
    assert!(push(&mut r, 3, Some(5.0)).is_empty());
    let out = r.flush();
    assert_eq!(out.len(), 1);
    assert_eq!(out[0].status, FrameStatus::PassedThrough(PassReason::Alone));
    assert_eq!(out[0].index, 3);
}

#[test]
fn a_frame_held_over_a_reset_is_never_paired_with_the_next_stream() {
    let s = scene();
    let fs = frames(&s, 3);
    let mut r = restorer();
    assert!(push_one(&mut r, &fs[0].0, 0.0).is_empty());
    r.reset(ResetReason::CameraReopened);
    let out = push_one(&mut r, &fs[1].0, 5.0);
    assert_eq!(out.len(), 1);
    assert_eq!(out[0].status, FrameStatus::PassedThrough(PassReason::Alone));
    assert_eq!(out[0].reset, Some(ResetReason::CameraReopened));
    let out = push_one(&mut r, &fs[2].0, 0.0);
    assert_eq!(out.iter().map(|o| o.index).collect::<Vec<_>>(), [1, 2]);
    assert!(
        out.iter()
            .all(|o| o.status == FrameStatus::Restored && o.reset.is_none())
    );
}

#[test]
fn refused_frames_leave_the_restorer_as_it_was() {
    let s = scene();
    let fs = frames(&s, 2);
    let mut r = restorer();
    assert!(push_one(&mut r, &fs[0].0, 0.0).is_empty());
    let small = RgbImage::new(W / 2, H / 2);
    let e = r
        .push(StreamFrame {
            image: &small,
            position_deg: Some(5.0),
        })
        .unwrap_err();
    assert_eq!(e.kind(), StreamErrorKind::WrongFormat);
    let e = r
        .push(StreamFrame {
            image: &fs[1].0,
            position_deg: Some(f64::NAN),
        })
        .unwrap_err();
    assert_eq!(e.kind(), StreamErrorKind::BadInput);
    let out = push_one(&mut r, &fs[1].0, 5.0);
    // Refused frames take no index.
    assert_eq!(out.iter().map(|o| o.index).collect::<Vec<_>>(), [0, 1]);
}

#[test]
fn the_rotated_frames_moving_mask_is_in_its_own_pixels() {
    // Glass without drops, one walker: the rotated frame's moving mask must
    // cover the walker where the rotated frame shows it.
    let s = Scene::new(SceneConfig {
        width: W,
        height: H,
        focal_px: 280.0,
        k1: -0.04,
        drops: 0,
        mud: 0,
        seed: 3,
        ..SceneConfig::default()
    })
    .unwrap();
    let fs = frames(&s, 2);
    let out = push_all(&mut restorer(), &fs);
    let truth = s.truth(5.0, 0.5, 1.0);
    let on_walker = truth.moving.iter().filter(|&&t| t != 0).count();
    let hits = out[1]
        .moving
        .iter()
        .zip(truth.moving.iter())
        .filter(|(m, t)| **m != 0 && **t != 0)
        .count();
    assert!(on_walker > 100, "the walker is in view");
    assert!(
        hits * 2 >= on_walker,
        "{hits} of the walker's {on_walker} pixels reported"
    );
    assert_eq!(out[1].movers.len(), 1, "{:?}", out[1].movers);
}

#[test]
fn the_models_fit_in_64_mb_at_1280x720() {
    let model = CameraModel {
        width: 1280,
        height: 720,
        focal_px: 1120.0,
        k1: 0.0,
        shading: false,
    };
    let r = StreamRestorer::new(model, Params::default()).unwrap();
    let mb = r.model_bytes() as f64 / 1e6;
    eprintln!("stream model memory at 1280x720: {mb:.1} MB");
    // 2 positions × (12 B model + 1 B foreground + 3 B last frame) per
    // pixel, plus the glass model and scratch: about 69 B a pixel.
    assert!(mb <= 64.0, "{mb:.1} MB");
    assert!(
        mb >= 16.0 * 2.0 * 0.92,
        "the two scene models alone are bigger: {mb:.1} MB"
    );
}

/// Every frame of `spec` (a W×H scene, f = 280 px, no lens) through a
/// stream restorer, with its truth.
fn run_sequence(
    spec: wiperd_hal::sim::sequence::SequenceSpec,
) -> Vec<(FrameOutput, wiperd_hal::sim::scene::Truth)> {
    let seq = wiperd_hal::sim::sequence::Sequence::new(spec).unwrap();
    let camera = CameraModel {
        width: W,
        height: H,
        focal_px: 280.0,
        k1: 0.0,
        shading: false,
    };
    let mut r = StreamRestorer::new(camera, Params::default()).unwrap();
    let mut outs = Vec::new();
    let mut truths = Vec::new();
    for k in 0..seq.len() {
        let f = seq.frame(k);
        outs.extend(push_one(&mut r, &f.frame.image, f.commanded_deg));
        truths.push(f.frame.truth);
    }
    outs.extend(r.flush());
    outs.into_iter().zip(truths).collect()
}

/// The sequence tests' scene: the test frame size, an ideal lens (no
/// distortion, no shading) and a quiet sensor; each test sets its noise.
fn sequence_scene(seed: u64) -> SceneConfig {
    SceneConfig {
        width: W,
        height: H,
        focal_px: 280.0,
        k1: 0.0,
        shading: false,
        noise_sigma: 1.0,
        seed,
        ..SceneConfig::default()
    }
}

/// The outputs of a short sequence with one slow walker and a few drops,
/// with each frame's truth: (output, walker mask, noise mask).
fn slow_walker_sequence() -> Vec<(FrameOutput, image::GrayImage, image::GrayImage)> {
    use wiperd_hal::sim::scene::WalkerPath;
    use wiperd_hal::sim::sequence::SequenceSpec;
    let scene = SceneConfig {
        drops: 3,
        mud: 1,
        radius_px: (6.0, 10.0),
        ..sequence_scene(41)
    };
    let mut spec = SequenceSpec::new("slow", scene, 10, 5.0);
    spec.walkers = vec![WalkerPath {
        x_px: -40.0,
        feet_px: 60.0,
        height_px: 70.0,
        velocity_px_s: 8.0,
    }];
    run_sequence(spec)
        .into_iter()
        .map(|(o, truth)| (o, truth.moving, truth.noise))
        .collect()
}

fn overlap(a: &image::GrayImage, b: &image::GrayImage) -> (usize, usize, usize) {
    let both = a
        .iter()
        .zip(b.iter())
        .filter(|(x, y)| **x != 0 && **y != 0)
        .count();
    let na = a.iter().filter(|&&x| x != 0).count();
    let nb = b.iter().filter(|&&x| x != 0).count();
    (both, na, nb)
}

#[test]
fn a_slow_walkers_silhouette_is_recalled_and_the_drops_judged_glass() {
    let frames = slow_walker_sequence();
    for (k, (out, walker, noise)) in frames.iter().enumerate().skip(4) {
        assert!(out.model_age > 0, "frame {k} is restored from the models");
        let (hits, _, on_walker) = overlap(&out.moving, walker);
        assert!(on_walker > 200, "frame {k}: the walker is in view");
        let recall = hits as f64 / on_walker as f64;
        let (tp, found, truth) = overlap(&out.noise, noise);
        let iou = tp as f64 / (found + truth - tp) as f64;
        eprintln!("frame {k}: walker recall {recall:.2}, noise IoU {iou:.2}");
        // Crescents (the edges a pair sees) are well under half of him.
        assert!(recall >= 0.6, "frame {k}: walker recall {recall:.2}");
        assert!(iou >= 0.6, "frame {k}: noise IoU {iou:.2}");
        // The walker is never called glass.
        let (on_glass, _, _) = overlap(&out.noise, walker);
        assert!(
            on_glass * 20 < on_walker,
            "frame {k}: {on_glass} walker pixels called glass"
        );
    }
}

/// A walker on a clean glass, `velocity_px_s` across the view: the noise
/// mask of each restored frame (frames 4+), and the walker's truth.
fn walker_on_clean_glass(velocity_px_s: f64) -> Vec<(FrameOutput, image::GrayImage)> {
    use wiperd_hal::sim::scene::WalkerPath;
    use wiperd_hal::sim::sequence::SequenceSpec;
    let scene = SceneConfig {
        drops: 0,
        mud: 0,
        ..sequence_scene(43)
    };
    let mut spec = SequenceSpec::new("walker", scene, 12, 5.0);
    spec.walkers = vec![WalkerPath {
        x_px: -100.0,
        feet_px: 70.0,
        height_px: 70.0,
        velocity_px_s,
    }];
    run_sequence(spec)
        .into_iter()
        .map(|(o, truth)| (o, truth.moving))
        .skip(4)
        .collect()
}

#[test]
fn where_a_walker_stood_one_pan_away_no_glass_is_found() {
    // The previous frame saw him at this frame's pixels' scene points: the
    // registered views differ there, while the sky behind him agrees at
    // the same sensor pixels, as at glass. Two such pairs in a row made a
    // ghost of him glass (hundreds of pixels in this sequence). A slower
    // walker overlaps his old place, which the previous frame saw as him.
    for velocity in [40.0] {
        for (k, (out, walker)) in walker_on_clean_glass(velocity).iter().enumerate() {
            let (_, called, walker_px) = overlap(&out.noise, walker);
            eprintln!(
                "{velocity} px/s, frame {}: {called} glass pixels, walker {walker_px}",
                k + 4
            );
            assert!(walker_px > 300, "frame {}: the walker is in view", k + 4);
            assert!(
                called * 20 < walker_px,
                "{velocity} px/s, frame {}: {called} pixels called glass on clean glass",
                k + 4
            );
        }
    }
}

/// Found glass pixels farther than 3 px from the true noise, per restored
/// frame (4+) of a textured scene with drops and no walker.
fn false_glass_per_frame(seed: u64) -> Vec<usize> {
    use wiperd_hal::sim::sequence::SequenceSpec;
    let scene = SceneConfig {
        drops: 6,
        mud: 2,
        radius_px: (6.0, 12.0),
        walkers: 0,
        ..sequence_scene(seed)
    };
    let mut spec = SequenceSpec::new("drops", scene, 12, 5.0);
    spec.walkers = Vec::new();
    run_sequence(spec)
        .into_iter()
        .skip(4)
        .map(|(out, truth)| {
            let mut near: Vec<u8> = truth.noise.iter().map(|&v| u8::from(v != 0)).collect();
            crate::pipeline::morphology::dilate(&mut near, W as usize, H as usize, 3);
            out.noise
                .iter()
                .zip(&near)
                .filter(|&(&n, &t)| n != 0 && t == 0)
                .count()
        })
        .collect()
}

#[test]
fn no_glass_is_found_one_pan_away_from_a_drop() {
    // Where the previous frame saw a pixel's scene point through a drop,
    // the registered views differ as at glass; the drop's own evidence is
    // speckled inside (its refracted view changes with the pan), so its
    // twins are judged by the glass mask, or a false drop grows one pan
    // away from the real one.
    // With the raw evidence, these two scenes grew 57–59 and 68–69 false
    // pixels a frame.
    for seed in [52, 55] {
        let counts = false_glass_per_frame(seed);
        assert!(
            counts.iter().all(|&c| c == 0),
            "seed {seed}: false glass pixels per frame {counts:?}"
        );
    }
}

/// Per frame of a sequence whose slow walker overlaps himself from one
/// frame of the first pair to the other (so that both models hold him where
/// he started), with mud on the glass: the pixels called moving where he
/// stood in the first pair and no longer is (farther than 3 px from him),
/// and his size.
fn ghost_pixels_per_frame(seed: u64) -> Vec<(usize, usize)> {
    use wiperd_hal::sim::scene::WalkerPath;
    use wiperd_hal::sim::sequence::SequenceSpec;
    let scene = SceneConfig {
        drops: 3,
        mud: 3,
        radius_px: (6.0, 12.0),
        ..sequence_scene(seed)
    };
    let mut spec = SequenceSpec::new("ghost", scene, 14, 5.0);
    spec.interval_s = 0.1;
    spec.walkers = vec![WalkerPath {
        x_px: 40.0,
        feet_px: 60.0,
        height_px: 70.0,
        velocity_px_s: 40.0,
    }];
    let (w, h) = (W as usize, H as usize);
    let set = |m: &image::GrayImage| -> Vec<u8> { m.iter().map(|&v| u8::from(v != 0)).collect() };
    let frames = run_sequence(spec);
    // Where he stood in the first pair, each frame's pixels of it (the
    // pan moves the scene by f·tan 5° between the two positions).
    let shift = (280.0 * 5f64.to_radians().tan()).round() as usize;
    let mut stood = [set(&frames[0].1.moving), vec![0u8; w * h]];
    let second = set(&frames[1].1.moving);
    for y in 0..h {
        for x in 0..w {
            if x >= shift {
                stood[0][y * w + x - shift] |= second[y * w + x];
            }
            if x + shift < w {
                stood[1][y * w + x + shift] |= stood[0][y * w + x];
            }
        }
    }
    frames
        .iter()
        .enumerate()
        .map(|(k, (out, truth))| {
            let mut near = set(&truth.moving);
            let size = near.iter().filter(|&&v| v != 0).count();
            crate::pipeline::morphology::dilate(&mut near, w, h, 3);
            let ghost = out
                .moving
                .iter()
                .zip(&near)
                .zip(&stood[k % 2])
                .filter(|&((&m, &t), &s)| m != 0 && t == 0 && s != 0)
                .count();
            (ghost, size)
        })
        .collect()
}

#[test]
fn a_walker_the_first_pair_saw_twice_leaves_no_ghost() {
    // Each position's ghost test deferred to the other's objects, which
    // were the same ghost, and counted the witness behind the mud against
    // it: before, a ghost of 330-1060 pixels stood there to the end (the
    // walker is 680-950). Now it goes once he has walked off it (a ghost
    // joined to him is judged with him), by frame 9 to 12 in these scenes.
    for seed in [61, 62, 63] {
        let counts = ghost_pixels_per_frame(seed);
        eprintln!("seed {seed}: (ghost, walker) pixels per frame {counts:?}");
        for (k, &(ghost, walker)) in counts.iter().enumerate().skip(12) {
            assert!(
                walker > 500,
                "seed {seed}, frame {k}: the walker is in view"
            );
            assert!(
                ghost * 20 < walker,
                "seed {seed}, frame {k}: {ghost} pixels called moving where he stood"
            );
        }
    }
}
