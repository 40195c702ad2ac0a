//! The library's modules form layers along the data path: each may use only the modules
//! below it. A `crate::` path in non-test code that reaches up (or sideways into a module
//! listed later) fails here, naming the file and the path.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Bottom to top. `common` is the ground floor (files, hashes, TOML diagnostics, episode
/// names, exit codes); then the prompt and the model; episodes in the env; defences and
/// attacks on the prompt; the agents that act in episodes; the suite that plans a gate; the
/// report that counts it; training; the gate engine; the command line.
const LAYERS: [&str; 13] = [
    "common", "stats", "prompt", "model", "env", "defense", "attack", "agent", "suite", "report",
    "train", "gate", "cli",
];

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

/// The code of a file without comments and without its `#[cfg(test)] mod tests { ... }`
/// (unit tests may use any module for their fixtures).
fn code(src: &str) -> String {
    let src = match src.find("#[cfg(test)]\nmod tests {") {
        Some(i) => &src[..i],
        None => src,
    };
    src.lines()
        .map(|l| match l.find("//") {
            Some(i) if !l[..i].contains('"') => &l[..i],
            _ => l,
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// The top-level modules a piece of code names through `crate::`.
fn used_modules(code: &str) -> BTreeSet<String> {
    let ident = |s: &str| -> String {
        s.chars()
            .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
            .collect()
    };
    let mut out = BTreeSet::new();
    for (i, _) in code.match_indices("crate::") {
        let rest = &code[i + "crate::".len()..];
        if let Some(group) = rest.strip_prefix('{') {
            // use crate::{a::x, b::{y, z}}: the first segment of each top-level item
            let mut depth = 0;
            let mut item_start = true;
            for (k, c) in group.char_indices() {
                match c {
                    '{' => depth += 1,
                    '}' if depth == 0 => break,
                    '}' => depth -= 1,
                    ',' if depth == 0 => item_start = true,
                    c if item_start && !c.is_whitespace() => {
                        out.insert(ident(&group[k..]));
                        item_start = false;
                    }
                    _ => {}
                }
            }
        } else {
            out.insert(ident(rest));
        }
    }
    out
}

#[test]
fn modules_only_use_the_layers_below_them() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let rank: BTreeMap<&str, usize> = LAYERS.iter().enumerate().map(|(i, m)| (*m, i)).collect();
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    files.sort();
    let mut seen = BTreeSet::new();
    let mut wrong = Vec::new();
    for f in &files {
        let rel = f.strip_prefix(&src).unwrap();
        let top = rel
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_string_lossy();
        let top = top.trim_end_matches(".rs").to_string();
        if top == "lib" || top == "main" || rel.file_name().is_some_and(|n| n == "tests.rs") {
            continue;
        }
        let Some(&me) = rank.get(top.as_str()) else {
            panic!("src/{top} is in no layer: add it to LAYERS");
        };
        seen.insert(top.clone());
        for m in used_modules(&code(&std::fs::read_to_string(f).unwrap())) {
            match rank.get(m.as_str()) {
                Some(&r) if r > me => wrong.push(format!(
                    "src/{}: crate::{m} ({top} is below {m})",
                    rel.display()
                )),
                Some(_) => {}
                None => panic!("src/{}: crate::{m} is in no layer", rel.display()),
            }
        }
    }
    assert!(wrong.is_empty(), "upward imports:\n{}", wrong.join("\n"));
    let unused: Vec<_> = LAYERS.iter().filter(|m| !seen.contains(**m)).collect();
    assert!(unused.is_empty(), "layers without a module: {unused:?}");
}

#[test]
fn the_scanner_reads_paths_groups_and_skips_comments_and_tests() {
    let m = used_modules(&code(
        "use crate::a::x;\nuse crate::{b::y, c::{d, e}};\n// crate::f\nlet s = \"crate::g\";\n\
         fn h() { crate::h::z() }\n#[cfg(test)]\nmod tests {\n    use crate::i;\n}\n",
    ));
    let want: BTreeSet<String> = ["a", "b", "c", "g", "h"].map(String::from).into();
    assert_eq!(m, want);
}

#[test]
fn cli_commands_do_not_call_each_other() {
    // Shared argument types and their resolution live in cli/mod.rs; engine code in the
    // library. `check_args` is `check`'s (and `merge`'s) own argument file.
    let cli = Path::new(env!("CARGO_MANIFEST_DIR")).join("src/cli");
    let mut files = Vec::new();
    rust_files(&cli, &mut files);
    let commands: BTreeSet<String> = files
        .iter()
        .map(|f| f.file_stem().unwrap().to_string_lossy().into_owned())
        .filter(|n| n != "mod")
        .collect();
    let mut wrong = Vec::new();
    for f in &files {
        let me = f.file_stem().unwrap().to_string_lossy().into_owned();
        if me == "mod" {
            continue;
        }
        let code = code(&std::fs::read_to_string(f).unwrap());
        for (i, _) in code.match_indices("super::") {
            let other: String = code[i + "super::".len()..]
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            let own_args = me == "check" && other == "check_args";
            if other != me && commands.contains(&other) && !own_args {
                wrong.push(format!("src/cli/{me}.rs uses super::{other}"));
            }
        }
    }
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
}
