//! wiperd's integration tests: one binary, a module per area.

mod daemon;
mod ptz;
mod restore;
mod sim;
