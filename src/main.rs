use clap::{Parser, Subcommand};
use std::process::ExitCode;
use wiperd::{calibrate_cmd, daemon, eval, ptz_cmd, replay, restore};

/// Removes rain drops and mud on a pan-tilt camera's glass (Virtual Wiper).
///
/// Without a subcommand, runs the daemon: capture, pan, capture, restore,
/// write. `wiperd --simulate --output ./wiperd-out` runs it on simulated
/// hardware.
#[derive(Debug, Parser)]
#[command(name = "wiperd", version, about, long_about = None, args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    daemon: daemon::DaemonArgs,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Restore a recorded pair: reference frame and frame after panning.
    Restore(restore::RestoreArgs),
    /// Restore a recorded stream (frames.jsonl and its frames) with the
    /// stream restorer, as the daemon does.
    Replay(replay::ReplayArgs),
    /// Estimate the lens (focal_px, k1) of a recording from its pans, and
    /// print the [camera] config section.
    Calibrate(calibrate_cmd::CalibrateArgs),
    /// Measure restoration quality on simulated pairs against ground truth.
    Eval(eval::EvalArgs),
    /// Write one simulated pair with its ground truth.
    SimulatePair(eval::SimulatePairArgs),
    /// Write a simulated stream (a sequence of the eval suite) that
    /// `wiperd replay` can replay, with its ground truth.
    SimulateSequence(eval::simulate_sequence::SimulateSequenceArgs),
    /// Run a simulated Pelco-D or VISCA pan unit on a pseudo-terminal or a
    /// loopback socket (VISCA over IP, raw VISCA over TCP/UDP, Pelco-D over TCP).
    SimulatePtz(ptz_cmd::SimulatePtzArgs),
    /// Talk to a pan unit over its serial port or the network, to check the
    /// wiring.
    Ptz(ptz_cmd::PtzArgs),
}

fn main() -> ExitCode {
    wiperd::memory::keep_freed_buffers();
    let cli = Cli::parse();
    let result = match cli.command {
        Some(Command::Restore(args)) => restore::run(args),
        Some(Command::Replay(args)) => replay::run(args),
        Some(Command::Calibrate(args)) => calibrate_cmd::run(args),
        Some(Command::SimulateSequence(args)) => eval::simulate_sequence::run(args),
        Some(Command::Eval(args)) => eval::run_eval(args),
        Some(Command::SimulatePair(args)) => eval::run_simulate_pair(args),
        Some(Command::SimulatePtz(args)) => ptz_cmd::run_simulate_ptz(args),
        Some(Command::Ptz(args)) => ptz_cmd::run_ptz(args),
        None => daemon::run(cli.daemon),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(failure) => {
            eprintln!("wiperd: {failure}");
            ExitCode::from(failure.code)
        }
    }
}
