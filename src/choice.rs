//! Closed sets of named values a user picks by name: a command-line flag's choices, a value in a
//! pipeline file. The library names its values here and knows no command-line parser; the
//! binary builds its flags' choices and their help from [`Choice`].

/// An enum whose values a user names.
pub trait Choice: Copy + Sized + Send + Sync + 'static {
    /// Every value, in the order help lists them.
    const ALL: &'static [Self];
    /// The name a user types.
    fn name(self) -> &'static str;
    /// What the value does, one sentence or two (shown beside the name in help).
    fn help(self) -> &'static str;
    /// The value named `name`, or an error listing the names.
    fn from_name(name: &str) -> Result<Self, String> {
        Self::ALL
            .iter()
            .copied()
            .find(|v| v.name() == name)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::ALL.iter().map(|v| v.name()).collect();
                format!("{name:?} is not one of {}", names.join(", "))
            })
    }
}

/// Declares an enum of named values: each variant's doc comment is its help, the string after
/// `=` its name, and an optional `default VARIANT;` after the enum its [`Default`]. Implements
/// [`Choice`], [`std::str::FromStr`] and [`std::fmt::Display`] (the name).
#[macro_export]
macro_rules! choice_enum {
    (
        $(#[$attr:meta])*
        $vis:vis enum $ty:ident {
            $(
                $(#[doc = $doc:literal])+
                $variant:ident = $name:literal
            ),+ $(,)?
        }
        $(default $default:ident;)?
    ) => {
        $(#[$attr])*
        $vis enum $ty {
            $(
                $(#[doc = $doc])+
                $variant,
            )+
        }

        impl $crate::choice::Choice for $ty {
            const ALL: &'static [Self] = &[$($ty::$variant),+];
            fn name(self) -> &'static str {
                match self {
                    $($ty::$variant => $name,)+
                }
            }
            fn help(self) -> &'static str {
                match self {
                    $($ty::$variant => concat!($($doc),+).trim_ascii(),)+
                }
            }
        }

        $(
            impl ::std::default::Default for $ty {
                fn default() -> Self {
                    $ty::$default
                }
            }
        )?

        impl ::std::str::FromStr for $ty {
            type Err = String;
            fn from_str(s: &str) -> Result<Self, String> {
                <$ty as $crate::choice::Choice>::from_name(s)
            }
        }

        impl ::std::fmt::Display for $ty {
            fn fmt(&self, f: &mut ::std::fmt::Formatter<'_>) -> ::std::fmt::Result {
                f.write_str($crate::choice::Choice::name(*self))
            }
        }
    };
}

#[cfg(test)]
mod tests {
    use super::Choice;

    crate::choice_enum! {
        #[derive(Debug, Clone, Copy, PartialEq, Eq)]
        enum Colour {
            /// The first
            /// of two.
            Red = "red",
            /// The second.
            DarkBlue = "dark-blue",
        }
        default Red;
    }

    #[test]
    fn names_help_and_parsing_come_from_one_declaration() {
        assert_eq!(Colour::ALL, &[Colour::Red, Colour::DarkBlue]);
        assert_eq!(Colour::DarkBlue.name(), "dark-blue");
        assert_eq!(Colour::Red.help(), "The first of two.");
        assert_eq!("dark-blue".parse::<Colour>(), Ok(Colour::DarkBlue));
        assert_eq!(
            "green".parse::<Colour>(),
            Err("\"green\" is not one of red, dark-blue".into())
        );
        assert_eq!(Colour::default().to_string(), "red");
        // Every name parses back to its value.
        for v in Colour::ALL {
            assert_eq!(Colour::from_name(v.name()), Ok(*v));
        }
    }
}
