//! `se3_tools`: the `se3` command's subcommands as a library, so the
//! cross-crate tests can call them directly.

pub mod run;
