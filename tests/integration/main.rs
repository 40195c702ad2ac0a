//! The one integration-test binary.

mod prompt;
