//! `wiperd ptz` and `wiperd simulate-ptz`. TODO: owned by the hardware work.
use crate::Failure;

#[derive(Debug, clap::Args)]
pub struct PtzArgs {}

#[derive(Debug, clap::Args)]
pub struct SimulatePtzArgs {}

pub fn run_ptz(_args: PtzArgs) -> Result<(), Failure> {
    Err(Failure::generic("ptz is not built yet"))
}

pub fn run_simulate_ptz(_args: SimulatePtzArgs) -> Result<(), Failure> {
    Err(Failure::generic("simulate-ptz is not built yet"))
}
