//! `flowret sql` without a query: the interactive prompt, a front end over the library's SQL
//! session (line editing and history come from rustyline, which only the binary uses).

use flowret::sql::{self, OutputFormat};
use flowret::store::Root;
use rustyline::error::ReadlineError;

/// `flowret sql` without a query: a prompt over one session (line editing and history on a
/// terminal, `~/.flowret_history`; SQL read line by line from a pipe otherwise). A statement
/// runs once a line ends with `;`; `\q` (or end of input) quits, `\d` lists the tables.
pub fn sql_prompt(root: &str, format: OutputFormat) -> anyhow::Result<()> {
    let rt = flowret::store::runtime();
    let (ctx, warnings) = sql::open_session(&Root::open_existing(root)?)?;
    for w in warnings {
        eprintln!("warning: {w}");
    }
    let mut rl = rustyline::DefaultEditor::new().map_err(|e| anyhow::anyhow!("sql prompt: {e}"))?;
    let history =
        std::env::var_os("HOME").map(|h| std::path::PathBuf::from(h).join(".flowret_history"));
    if let Some(h) = &history {
        let _ = rl.load_history(h);
    }
    let mut buffer = String::new();
    loop {
        let prompt = if buffer.is_empty() {
            "flowret> "
        } else {
            "     ..> "
        };
        match rl.readline(prompt) {
            Ok(line) => {
                let trimmed = line.trim();
                if buffer.is_empty() && (trimmed == "\\q" || trimmed == "quit" || trimmed == "exit")
                {
                    break;
                }
                if buffer.is_empty() && trimmed == "\\d" {
                    buffer.push_str("SHOW TABLES;");
                } else {
                    if trimmed.is_empty() && buffer.is_empty() {
                        continue;
                    }
                    buffer.push_str(&line);
                    buffer.push('\n');
                }
                if !buffer.trim_end().ends_with(';') {
                    continue;
                }
                let statement = std::mem::take(&mut buffer);
                let _ = rl.add_history_entry(statement.trim_end());
                let result =
                    rt.block_on(sql::query(&ctx, statement.trim_end().trim_end_matches(';')));
                match result.and_then(|b| sql::format(&b, format)) {
                    Ok(text) => print!("{text}"),
                    Err(e) => eprintln!("error: {e}"),
                }
            }
            Err(ReadlineError::Interrupted) => buffer.clear(),
            Err(ReadlineError::Eof) => break,
            Err(e) => anyhow::bail!("sql prompt: {e}"),
        }
    }
    if let Some(h) = &history {
        let _ = rl.save_history(h);
    }
    Ok(())
}
