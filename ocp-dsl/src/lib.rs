//! Symbolic core (in progress).
