//! TODO: owned by the v4l2 work.
