//! TODO: owned by the serial work.
