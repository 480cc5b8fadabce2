//! Integration tests: camera.
