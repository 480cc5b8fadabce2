//! TODO: owned by the pelco_d work.
