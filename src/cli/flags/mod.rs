//! The command line's raw flags, apart from the settings the library validates: each struct
//! here is one command's flags as clap parses them, converted into the library's options
//! (which pipeline files also fill, and which check themselves).

pub mod dis;
pub mod eval_policy;
pub mod export;
pub mod retrieve;
pub mod train_policy;
pub mod train_vae;

use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};
use flowret::choice::Choice;

/// A flag whose value is one of `T`'s names, each listed in help with what it does (its last
/// full stop dropped, as clap drops it from a flag's own help).
pub fn choice<T: Choice + Clone>() -> impl TypedValueParser<Value = T> {
    PossibleValuesParser::new(T::ALL.iter().map(|v| {
        let help = v.help();
        PossibleValue::new(v.name()).help(help.strip_suffix('.').unwrap_or(help))
    }))
    .try_map(|name| T::from_name(&name))
}
