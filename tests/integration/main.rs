//! wiperd's integration tests: one binary, a module per area.
