//! TODO: owned by the sim work.
