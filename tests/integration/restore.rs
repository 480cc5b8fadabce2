//! Integration tests: restore.
