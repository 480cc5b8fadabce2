//! Simulated pan units over a pty. TODO: owned by the PTZ work.
