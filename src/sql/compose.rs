//! SQL text composed of parts: a line that holds only `{{include NAME}}` is replaced by the text
//! of the part `NAME`, so statements shared by several files exist once and each file keeps
//! only what differs. Composition is textual and happens before parameters are bound; the
//! composed text is what runs (and what `--print-sql` shows).

/// The word that opens an include directive: `{{include parts/flow_frames.sql}}`.
pub const INCLUDE_KEYWORD: &str = "include";

/// Parts may include parts, to this depth: deeper is taken for a cycle.
pub const MAX_INCLUDE_DEPTH: usize = 8;

/// A part's text and the name errors show for it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Part {
    /// The part's SQL text.
    pub text: String,
    /// Where it was found (a path, or the built-in file's name).
    pub source: String,
}

/// Errors composing a SQL file.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum ComposeError {
    /// An include names a part that cannot be found or read.
    #[error("{file}, line {line}: {{{{include {name}}}}}: {problem}")]
    Part {
        file: String,
        line: usize,
        name: String,
        problem: String,
    },
    /// Includes nested past [`MAX_INCLUDE_DEPTH`] (a part that includes itself, directly or not).
    #[error("{file}, line {line}: {{{{include {name}}}}}: includes nest more than {MAX_INCLUDE_DEPTH} deep (does a part include itself?)")]
    TooDeep {
        file: String,
        line: usize,
        name: String,
    },
}

/// The part named by a line, when the line is an include directive and nothing else (leading
/// and trailing blanks aside). A directive anywhere else, a comment mentioning one for
/// instance, is ordinary text.
pub fn included_name(line: &str) -> Option<&str> {
    let inner = line.trim().strip_prefix("{{")?.strip_suffix("}}")?.trim();
    let rest = inner.strip_prefix(INCLUDE_KEYWORD)?;
    // `{{includes}}` is a parameter, not a directive.
    if !rest.starts_with(char::is_whitespace) {
        return None;
    }
    let name = rest.trim();
    (!name.is_empty()).then_some(name)
}

/// True when `{{name}}` (its inside, trimmed) is an include directive's text, which parameter
/// binding leaves as it is.
pub fn is_include(name: &str) -> bool {
    name.strip_prefix(INCLUDE_KEYWORD)
        .is_some_and(|rest| rest.starts_with(char::is_whitespace))
}

/// `text` (read from `file`) with every include line replaced by its part, recursively;
/// `resolve` finds a part by the name the directive gives (an `Err` says why it cannot).
pub fn compose(
    text: &str,
    file: &str,
    resolve: &dyn Fn(&str) -> Result<Part, String>,
) -> Result<String, ComposeError> {
    compose_at(text, file, resolve, 0)
}

fn compose_at(
    text: &str,
    file: &str,
    resolve: &dyn Fn(&str) -> Result<Part, String>,
    depth: usize,
) -> Result<String, ComposeError> {
    let mut out = String::with_capacity(text.len());
    for (i, line) in text.split_inclusive('\n').enumerate() {
        let Some(name) = included_name(line) else {
            out.push_str(line);
            continue;
        };
        if depth >= MAX_INCLUDE_DEPTH {
            return Err(ComposeError::TooDeep {
                file: file.to_string(),
                line: i + 1,
                name: name.to_string(),
            });
        }
        let part = resolve(name).map_err(|problem| ComposeError::Part {
            file: file.to_string(),
            line: i + 1,
            name: name.to_string(),
            problem,
        })?;
        out.push_str(&compose_at(&part.text, &part.source, resolve, depth + 1)?);
        if !out.ends_with('\n') {
            out.push('\n');
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parts(name: &str) -> Result<Part, String> {
        let text = match name {
            "a.sql" => "SELECT 1;",
            "b.sql" => "-- b\n{{include a.sql}}\nSELECT 2;\n",
            "loop.sql" => "{{include loop.sql}}\n",
            _ => return Err("no such part".into()),
        };
        Ok(Part {
            text: text.into(),
            source: name.into(),
        })
    }

    #[test]
    fn a_directive_is_a_whole_line_and_nothing_else() {
        assert_eq!(included_name("{{include a.sql}}\n"), Some("a.sql"));
        assert_eq!(
            included_name("  {{ include  parts/x.sql }}  "),
            Some("parts/x.sql")
        );
        assert_eq!(included_name("-- see {{include a.sql}}"), None);
        assert_eq!(included_name("{{includes}}"), None);
        assert_eq!(included_name("{{include}}"), None);
        assert!(is_include("include a.sql"));
        assert!(!is_include("includes"));
    }

    #[test]
    fn parts_are_spliced_in_place_recursively() {
        let out = compose("x;\n{{include b.sql}}\ny;", "top.sql", &parts).unwrap();
        assert_eq!(out, "x;\n-- b\nSELECT 1;\nSELECT 2;\ny;");
        // A text without directives is unchanged, byte for byte.
        let plain = "SELECT 1; -- {{include a.sql}} mentioned\n";
        assert_eq!(compose(plain, "p.sql", &parts).unwrap(), plain);
    }

    #[test]
    fn a_missing_part_or_a_cycle_names_the_file_and_line() {
        let e = compose("\n{{include nope.sql}}\n", "top.sql", &parts).unwrap_err();
        assert_eq!(
            e.to_string(),
            "top.sql, line 2: {{include nope.sql}}: no such part"
        );
        let e = compose("{{include loop.sql}}", "top.sql", &parts).unwrap_err();
        assert!(matches!(e, ComposeError::TooDeep { .. }), "{e}");
        assert!(e.to_string().contains("loop.sql"), "{e}");
    }
}
