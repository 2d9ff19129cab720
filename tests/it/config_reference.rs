//! `docs/config.md` stays in sync with the code: every documented default, written into
//! a config file, gives exactly the config the code's own defaults give (so no default
//! is misquoted and no documented key is unknown: `deny_unknown_fields`), and every key
//! the shipped `config.toml` sets is documented.

use roomba::config::Config;
use std::path::Path;

/// The config.toml sections the reference documents with full dotted keys.
const SECTIONS: &[&str] = &[
    "robot", "planner", "coverage", "ekf", "vision", "drive", "control", "sim", "pipeline",
];

/// `(key, default)` of every row of every table in `docs/config.md`.
fn rows() -> Vec<(String, String)> {
    let text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/config.md"))
            .unwrap();
    text.lines()
        .filter(|l| l.starts_with("| `"))
        .map(|l| {
            let cells: Vec<&str> = l.split('|').map(str::trim).collect();
            (cells[1].trim_matches('`').to_string(), cells[3].to_string())
        })
        .collect()
}

/// Insert `value` at the dotted `key` of `table`.
fn insert(table: &mut toml::Table, key: &str, value: toml::Value) {
    let mut parts: Vec<&str> = key.split('.').collect();
    let last = parts.pop().unwrap();
    let mut t = table;
    for p in parts {
        t = t
            .entry(p)
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .unwrap_or_else(|| panic!("{key}: {p} is documented as a value and a table"));
    }
    assert!(
        t.insert(last.into(), value).is_none(),
        "{key} documented twice"
    );
}

const WORLD: &str = "[world]\nwidth = 3.0\nheight = 2.0\n";

#[test]
fn documented_defaults_are_the_code_defaults() {
    let mut doc = toml::Table::new();
    let mut n = 0;
    for (key, default) in rows() {
        let section = key.split('.').next().unwrap();
        // Required keys (—), optional keys with no value (unset) and whole tables written
        // inline (their keys have rows of their own) carry no default to check.
        if !SECTIONS.contains(&section)
            || default == "—"
            || default == "unset"
            || default.starts_with('{')
        {
            continue;
        }
        let value: toml::Table = toml::from_str(&format!("v = {default}"))
            .unwrap_or_else(|e| panic!("{key}: default {default} is not TOML: {e}"));
        insert(&mut doc, &key, value["v"].clone());
        n += 1;
    }
    assert!(
        n > 80,
        "only {n} documented defaults found: is the table format broken?"
    );
    let text = format!("{WORLD}{}", toml::to_string(&doc).unwrap());
    let documented = Config::parse(&text, Path::new("docs/config.md"))
        .unwrap_or_else(|e| panic!("the documented defaults do not load: {e}\n{text}"));
    let defaults = Config::parse(WORLD, Path::new("docs/config.md")).unwrap();
    assert_eq!(
        format!("{documented:?}"),
        format!("{defaults:?}"),
        "a default in docs/config.md differs from the code's"
    );
}

#[test]
fn every_key_of_the_shipped_config_is_documented() {
    let documented: Vec<String> = rows().into_iter().map(|r| r.0).collect();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let shipped: toml::Table =
        toml::from_str(&std::fs::read_to_string(root.join("config.toml")).unwrap()).unwrap();
    fn walk(prefix: &str, v: &toml::Value, out: &mut Vec<String>) {
        match v {
            toml::Value::Table(t) => {
                for (k, v) in t {
                    walk(&format!("{prefix}.{k}"), v, out);
                }
            }
            toml::Value::Array(a) if a.iter().all(|x| x.is_table()) && !a.is_empty() => {
                for x in a {
                    walk(&format!("{prefix}[]"), x, out);
                }
            }
            _ => out.push(prefix.to_string()),
        }
    }
    let mut keys = Vec::new();
    for (k, v) in &shipped {
        walk(k, v, &mut keys);
    }
    let missing: Vec<&String> = keys.iter().filter(|k| !documented.contains(k)).collect();
    assert!(
        missing.is_empty(),
        "config.toml keys missing from docs/config.md: {missing:?}"
    );
}
