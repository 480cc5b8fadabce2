//! TODO: owned by the visca work.
