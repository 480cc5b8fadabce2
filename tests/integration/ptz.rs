//! Integration tests: ptz.
