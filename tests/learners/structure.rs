//! The learners' structure (issue 22): their modules import each other in one direction
//! only, and one module maps an algorithm's name to its struct.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// Module name → the crate modules it names (`crate::x`, and `super::x` inside `discrete`),
/// from the source with comments removed.
fn imports(src: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let mut out = BTreeMap::new();
    let mut files = Vec::new();
    for dir in [src.to_path_buf(), src.join("discrete")] {
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "rs") {
                files.push(p);
            }
        }
    }
    for p in files {
        let stem = p.file_stem().unwrap().to_string_lossy().into_owned();
        let in_discrete = p.parent().unwrap().ends_with("discrete");
        let name = match (in_discrete, stem.as_str()) {
            (_, "lib") => continue,
            (true, "mod") => "discrete".to_string(),
            (true, s) => format!("discrete::{s}"),
            (false, s) => s.to_string(),
        };
        let text: String = std::fs::read_to_string(&p)
            .unwrap()
            .lines()
            .map(|l| l.split("//").next().unwrap_or(""))
            .collect::<Vec<_>>()
            .join("\n");
        let mut deps = BTreeSet::new();
        for (prefix, scope) in [("crate::", ""), ("super::", "discrete::")] {
            if prefix == "super::" && !in_discrete {
                continue;
            }
            for (i, _) in text.match_indices(prefix) {
                let rest = &text[i + prefix.len()..];
                let word: String = rest
                    .chars()
                    .take_while(|c| c.is_ascii_lowercase() || *c == '_')
                    .collect();
                if word.is_empty() {
                    continue; // crate::LearnerError and the like: lib.rs
                }
                let dep = if scope.is_empty() && word == "discrete" {
                    let sub: String = rest[word.len()..]
                        .trim_start_matches("::")
                        .chars()
                        .take_while(|c| c.is_ascii_lowercase() || *c == '_')
                        .collect();
                    if sub.is_empty() {
                        "discrete".into()
                    } else {
                        format!("discrete::{sub}")
                    }
                } else {
                    format!("{scope}{word}")
                };
                if dep != name {
                    deps.insert(dep);
                }
            }
        }
        out.insert(name, deps);
    }
    out
}

#[test]
fn the_learners_modules_import_each_other_in_one_direction() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("crates/learners/src");
    let g = imports(&src);
    assert!(g.contains_key("continuation") && g.contains_key("discrete::policy"));
    assert!(g["registry"].contains("continuation") && g["run"].contains("registry"));
    // A depth-first search for a back edge.
    fn visit<'a>(
        g: &'a BTreeMap<String, BTreeSet<String>>,
        n: &'a str,
        path: &mut Vec<&'a str>,
        done: &mut BTreeSet<&'a str>,
    ) {
        if done.contains(n) {
            return;
        }
        if let Some(i) = path.iter().position(|p| *p == n) {
            panic!("import cycle: {} -> {n}", path[i..].join(" -> "));
        }
        path.push(n);
        for d in g.get(n).into_iter().flatten() {
            if g.contains_key(d.as_str()) {
                visit(g, d, path, done);
            }
        }
        path.pop();
        done.insert(n);
    }
    let mut done = BTreeSet::new();
    for n in g.keys() {
        visit(&g, n, &mut Vec::new(), &mut done);
    }
    // The shared parts know no algorithm.
    for parts in ["parts", "algorithm", "discrete::nets"] {
        for alg in ["continuation", "cql", "bcq", "bear", "crr", "abm", "brac"] {
            assert!(!g[parts].contains(alg), "{parts} imports {alg}");
        }
    }
}

#[test]
fn one_module_maps_an_algorithms_name_to_its_struct() {
    // `Algo::Bcq =>` (a match arm on the continuous algorithm) appears in the registry and the
    // config's name table only.
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("crates/learners/src");
    let mut found = Vec::new();
    for e in std::fs::read_dir(&src).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "rs") {
            let text = std::fs::read_to_string(&p).unwrap();
            if text.contains("Algo::Bcq =>") || text.contains("Algo::Cql =>") {
                found.push(p.file_name().unwrap().to_string_lossy().into_owned());
            }
        }
    }
    found.sort();
    assert_eq!(
        found,
        ["config.rs", "registry.rs"],
        "matches on the algorithm's name"
    );
}
