//! `wiperd --calibrate`: pans the camera through a set of angles around
//! `pan.home_deg`, captures a frame at each, keeps them as a recording in
//! the `wiperd replay` format (so `wiperd calibrate DIR` can redo the
//! estimate), estimates the lens and prints the `[camera]` section.

use super::config::Config;
use super::hardware::{self, Rig};
use crate::Failure;
use crate::calibrate::CalibFrame;
use crate::calibrate_cmd::{self, Report};
use image::RgbImage;
use std::fs;
use std::path::{Path, PathBuf};
use wiperd_hal::Timestamp;

/// The pans, degrees from home: several angles either side, so f, k1 and
/// the pan unit's misses are each pinned down.
pub const ANGLES_DEG: [f64; 7] = [0.0, 3.0, -3.0, 6.0, -6.0, 10.0, -10.0];

/// The angles of [`ANGLES_DEG`] within ±`max_deg`.
pub fn angles_within(max_deg: f64) -> Vec<f64> {
    ANGLES_DEG
        .iter()
        .copied()
        .filter(|a| a.abs() <= max_deg)
        .collect()
}

/// The recording's folder inside the output directory.
pub const RECORDING_DIR: &str = "calibration";

fn device(e: &wiperd_hal::Error, what: &str) -> Failure {
    Failure::new(Failure::UNAVAILABLE, format!("{what}: {e}"))
}

/// Moves to each position in turn and captures a frame there.
fn film(rig: &mut Rig, positions: &[f64]) -> Result<Vec<RgbImage>, Failure> {
    let mut frames = Vec::with_capacity(positions.len());
    for (k, &deg) in positions.iter().enumerate() {
        rig.pan
            .move_to(deg)
            .map_err(|e| device(&e, &format!("moving the pan unit to {deg}°")))?;
        let wait = rig.pan.move_wait();
        rig.pan
            .wait_done(wait)
            .map_err(|e| device(&e, &format!("waiting for the pan unit at {deg}°")))?;
        // Frames buffered during the move were exposed while turning.
        rig.camera.discard_before(Timestamp::now());
        let frame = rig
            .camera
            .next_frame()
            .map_err(|e| device(&e, "capturing a frame"))?;
        eprintln!(
            "wiperd: calibration frame {}/{} at {deg}°",
            k + 1,
            positions.len()
        );
        frames.push(frame.image);
    }
    Ok(frames)
}

/// Writes the frames and their manifest into `dir` (created; earlier
/// calibration frames there are replaced).
fn keep(dir: &Path, frames: &[RgbImage], positions: &[f64]) -> Result<(), Failure> {
    let io = |p: &Path, e: &dyn std::fmt::Display| {
        Failure::new(Failure::IO, format!("{}: {e}", p.display()))
    };
    fs::create_dir_all(dir).map_err(|e| io(dir, &e))?;
    let mut manifest = String::new();
    for (k, (image, deg)) in frames.iter().zip(positions).enumerate() {
        let file = format!("{k:03}.png");
        let p = dir.join(&file);
        image.save(&p).map_err(|e| io(&p, &e))?;
        manifest += &serde_json::json!({ "file": file, "position_deg": deg }).to_string();
        manifest.push('\n');
    }
    let p = dir.join(crate::replay::MANIFEST);
    fs::write(&p, manifest).map_err(|e| io(&p, &e))
}

/// The whole loop; `snippet_file` also receives the `[camera]` section.
pub fn run(
    simulate: bool,
    mut config: Config,
    snippet_file: Option<PathBuf>,
) -> Result<(), Failure> {
    let home = config.pan.home_deg;
    let max_deg = if simulate {
        // The simulated photo must cover the widest pan.
        let scene = &mut config.simulate.scene;
        let wanted = scene.max_pan_deg.max(10.5);
        let mut wider = scene.clone();
        wider.max_pan_deg = wanted;
        if wider.validate().is_ok() {
            scene.max_pan_deg = wanted;
        }
        scene.max_pan_deg
    } else {
        f64::INFINITY
    };
    let positions: Vec<f64> = angles_within(max_deg).iter().map(|a| home + a).collect();
    let (mut rig, handles) = if simulate {
        let (rig, handles) = hardware::open_simulated(&config)?;
        (rig, Some(handles))
    } else {
        (hardware::open_real(&config)?.0, None)
    };
    let frames = film(&mut rig, &positions);
    // Home again whatever happened, then the sim's threads may stop.
    let _ = rig.pan.move_to(home);
    drop(rig);
    drop(handles);
    let frames = frames?;
    let dir = config.output.dir.join(RECORDING_DIR);
    keep(&dir, &frames, &positions)?;
    let calib: Vec<CalibFrame> = frames
        .iter()
        .zip(&positions)
        .map(|(image, &position_deg)| CalibFrame {
            image,
            position_deg,
        })
        .collect();
    let estimate = calibrate_cmd::estimate_with_progress(&calib)
        .map_err(|e| calibrate_cmd::refused(&dir, &e))?;
    let names: Vec<String> = (0..frames.len()).map(|k| format!("{k:03}.png")).collect();
    let report = Report::new(&estimate, &names);
    print!("{}", report.text());
    eprintln!(
        "wiperd: the frames are in {} (wiperd calibrate {} redoes the estimate)",
        dir.display(),
        dir.display()
    );
    if let Some(path) = snippet_file {
        fs::write(&path, &report.config)
            .map_err(|e| Failure::new(Failure::IO, format!("{}: {e}", path.display())))?;
        eprintln!("wiperd: wrote the [camera] section to {}", path.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_angles_stay_within_what_the_rig_covers() {
        assert_eq!(angles_within(f64::INFINITY), ANGLES_DEG.to_vec());
        assert_eq!(angles_within(6.5), vec![0.0, 3.0, -3.0, 6.0, -6.0]);
    }
}
