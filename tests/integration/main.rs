//! wiperd's integration tests: one binary, a module per area.

mod calibrate;
mod daemon;
mod ptz;
mod replay;
mod restore;
mod sequences;
mod sim;
