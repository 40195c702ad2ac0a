//! The `harness` command line: argument structs and one function per subcommand.

pub mod forward;
