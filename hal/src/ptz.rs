//! Protocol-independent pan-unit settings and driver selection. TODO: owned by the PTZ work.
