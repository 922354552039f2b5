//! Benchmarks and side-by-side solver comparisons on the reference instances.
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::panic))]
#![forbid(unsafe_code)]

pub mod instances;
