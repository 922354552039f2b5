//! Code generator (in progress).
