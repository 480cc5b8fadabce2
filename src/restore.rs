//! `wiperd restore`. TODO: owned by the pipeline work.
use crate::Failure;

#[derive(Debug, clap::Args)]
pub struct RestoreArgs {}

pub fn run(_args: RestoreArgs) -> Result<(), Failure> {
    Err(Failure::generic("restore is not built yet"))
}
