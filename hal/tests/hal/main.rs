//! The HAL's integration tests: one binary, a module per area. Drivers run
//! against simulated units on real ptys and against device files.

mod camera;
mod ptz;
mod ptz_net;
mod sim;
