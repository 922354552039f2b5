//! Cross-crate integration tests; the tests live in `tests/tests/`.
