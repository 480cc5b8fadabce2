//! wiperd's integration tests: one binary, a module per area.

mod calibrate;
mod daemon;
mod events;
mod ptz;
mod ptz_net;
mod replay;
mod restore;
mod sequences;
mod sim;
mod web;
