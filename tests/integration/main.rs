//! wiperd's integration tests: one binary, a module per area.

mod daemon;
mod events;
mod ptz;
mod replay;
mod restore;
mod sequences;
mod sim;
mod web;
