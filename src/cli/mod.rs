//! The binary's own modules: what the command line needs and the library does not.

pub mod flags;
pub mod output;
pub mod prompt;
