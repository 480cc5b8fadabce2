//! `wiperd eval` and `wiperd simulate-pair`. TODO: owned by the simulator work.
use crate::Failure;

#[derive(Debug, clap::Args)]
pub struct EvalArgs {}

#[derive(Debug, clap::Args)]
pub struct SimulatePairArgs {}

pub fn run_eval(_args: EvalArgs) -> Result<(), Failure> {
    Err(Failure::generic("eval is not built yet"))
}

pub fn run_simulate_pair(_args: SimulatePairArgs) -> Result<(), Failure> {
    Err(Failure::generic("simulate-pair is not built yet"))
}
