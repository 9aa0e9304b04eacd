//! `schemas/*.md` documents exactly the canonical columns the code writes.

use flowret::schema::{documented_columns, DocumentedColumn};

fn doc_table(table: &str) -> Vec<DocumentedColumn> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("schemas/{table}.md"));
    let text = std::fs::read_to_string(&path).unwrap();
    let start = text
        .find(&format!("<!-- columns:{table} -->"))
        .expect("columns marker");
    let end = start + text[start..].find("<!-- end -->").expect("end marker");
    text[start..end]
        .lines()
        .filter(|l| l.starts_with('|'))
        .skip(2) // header and separator
        .map(|l| {
            let cells: Vec<&str> = l.trim_matches('|').split('|').map(str::trim).collect();
            DocumentedColumn {
                name: cells[0].to_string(),
                ty: cells[1].to_string(),
                nullable: cells[2] == "yes",
            }
        })
        .collect()
}

#[test]
fn documented_columns_match_the_code() {
    for table in [
        "frames",
        "episodes",
        "flows",
        "embeddings",
        "vae_loss",
        "policy_loss",
        "manifest",
    ] {
        assert_eq!(
            doc_table(table),
            documented_columns(table),
            "schemas/{table}.md is out of date"
        );
    }
}
