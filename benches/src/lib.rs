//! Benchmarks and side-by-side solver comparisons on the reference instances.
