//! The daemon. TODO: owned by the daemon work.
pub mod config;
pub mod cycle;
pub mod notify;
pub mod output;
pub mod retention;

use crate::Failure;

#[derive(Debug, clap::Args)]
pub struct DaemonArgs {
    /// Run on simulated camera and pan unit.
    #[arg(long)]
    pub simulate: bool,
}

pub fn run(_args: DaemonArgs) -> Result<(), Failure> {
    Err(Failure::generic("the daemon is not built yet"))
}
