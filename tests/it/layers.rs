//! The one dependency rule of `src/lib.rs`, checked on the source: every `crate::…`
//! path in a module's non-test code names a module listed above it (or itself), so
//! there is no import cycle between modules.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The modules of `src/lib.rs`, lowest first: each may use only those before it.
const ORDER: &[&str] = &[
    "files",
    "geometry",
    "time",
    "msg",
    "settings",
    "world",
    "planning",
    "estimation",
    "control",
    "drive",
    "vision",
    "hw",
    "sim",
    "config",
    "calibration",
    "runlog",
    "metrics",
    "runtime",
    "report",
    "app",
];

fn tier_of(module: &str) -> Option<usize> {
    ORDER.iter().position(|m| *m == module)
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The file's text without its `#[cfg(test)]` items (unit tests may build on anything).
fn without_tests(text: &str) -> String {
    let mut out = String::new();
    let mut lines = text.lines();
    while let Some(line) = lines.next() {
        if line.trim_start().starts_with("#[cfg(test)]") {
            // Skip the item that follows: up to its closing brace at the same indent.
            let indent = line.len() - line.trim_start().len();
            for l in lines.by_ref() {
                let t = l.trim_start();
                if l.len() - t.len() == indent && (t.starts_with('}') || t.ends_with(';')) {
                    break;
                }
            }
            continue;
        }
        out.push_str(line);
        out.push('\n');
    }
    out
}

/// Every top-level module named after `crate::` in `text`.
fn crate_refs(text: &str) -> Vec<String> {
    let mut refs = Vec::new();
    for line in text.lines() {
        let code = line.split("//").next().unwrap_or("");
        let mut rest = code;
        while let Some(i) = rest.find("crate::") {
            let after = &rest[i + 7..];
            let name: String = after
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            if !name.is_empty() {
                refs.push(name);
            }
            rest = after;
        }
    }
    refs
}

#[test]
fn every_module_uses_only_modules_below_it() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut upward: BTreeMap<String, Vec<String>> = BTreeMap::new();
    let mut checked = 0;
    for f in &files {
        let rel = f.strip_prefix(&src).unwrap();
        let first = rel
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_string_lossy();
        let module = first.trim_end_matches(".rs").to_string();
        if module == "lib" || module == "main" {
            continue;
        }
        let own = tier_of(&module).unwrap_or_else(|| panic!("{module} is not in ORDER"));
        let text = without_tests(&std::fs::read_to_string(f).unwrap());
        for r in crate_refs(&text) {
            checked += 1;
            let Some(t) = tier_of(&r) else { continue };
            if r != module && t >= own {
                upward
                    .entry(format!("{} ({module})", rel.display()))
                    .or_default()
                    .push(r);
            }
        }
    }
    assert!(
        checked > 300,
        "only {checked} crate:: paths found: is the scan broken?"
    );
    assert!(
        upward.is_empty(),
        "imports against the dependency rule of src/lib.rs:\n{upward:#?}"
    );
}

#[test]
fn lib_rs_declares_the_modules_in_that_order() {
    let lib =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("src/lib.rs")).unwrap();
    let declared: Vec<&str> = lib
        .lines()
        .filter_map(|l| l.strip_prefix("pub mod "))
        .map(|l| l.trim_end_matches(';'))
        .collect();
    assert_eq!(declared, ORDER, "src/lib.rs");
}

#[test]
fn the_scan_sees_an_upward_import() {
    // Negative control: a library line naming the runtime is found.
    let text =
        "use crate::runtime::PipelineError;\n#[cfg(test)]\nmod tests {\n    use crate::app;\n}\n";
    let refs = crate_refs(&without_tests(text));
    assert_eq!(refs, vec!["runtime".to_string()]);
}
