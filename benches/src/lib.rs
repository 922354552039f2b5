//! Benchmarks and side-by-side solver comparisons on the reference instances (the instance
//! files are read with `robot::instances`).
#![forbid(unsafe_code)]
