//! The one integration-test binary.

mod env;
