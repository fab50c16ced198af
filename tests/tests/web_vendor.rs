//! `web_client/vendor.txt` lists exactly the files of `web_client/node_modules/` the page
//! loads: the modules its import map names and every module they import (static, re-export
//! and dynamic imports, followed from `js/main.js`), and the `node_modules/…` files the page's
//! own scripts fetch. The Docker image copies only these (docker/Dockerfile), so a file missing
//! from the list would break the avatar view in the image alone.
//!
//! Needs `npm ci --prefix web_client`; without it the test prints a skip note and passes,
//! unless `MAMBATALK_REQUIRE_BROWSER=1` (CI), where it fails.

#![allow(clippy::unwrap_used)]

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Component, Path, PathBuf};

fn web_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../web_client")
}

/// `a/b/../c` -> `a/c` (paths inside the web root, `/`-separated).
fn normalise(p: &Path) -> String {
    let mut out: Vec<String> = Vec::new();
    for c in p.components() {
        match c {
            Component::ParentDir => {
                out.pop();
            }
            Component::Normal(s) => out.push(s.to_string_lossy().into_owned()),
            _ => {}
        }
    }
    out.join("/")
}

/// The page's import map: specifier (or `prefix/`) -> path from the web root.
fn import_map(html: &str) -> BTreeMap<String, String> {
    let start = html.find(r#"<script type="importmap">"#).unwrap() + 25;
    let end = start + html[start..].find("</script>").unwrap();
    let json: serde_json::Value = serde_json::from_str(&html[start..end]).unwrap();
    json["imports"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, v)| {
            let v = v.as_str().unwrap().trim_start_matches("./").to_owned();
            (k.clone(), v)
        })
        .collect()
}

/// Where `spec`, imported by the module at `from`, lives (a path from the web root).
fn resolve(spec: &str, from: &str, map: &BTreeMap<String, String>) -> String {
    if spec.starts_with("./") || spec.starts_with("../") {
        let base = Path::new(from).parent().unwrap_or(Path::new(""));
        return normalise(&base.join(spec));
    }
    if let Some(path) = map.get(spec) {
        return path.clone();
    }
    for (prefix, path) in map.iter().filter(|(k, _)| k.ends_with('/')) {
        if let Some(rest) = spec.strip_prefix(prefix.as_str()) {
            return format!("{path}{rest}");
        }
    }
    panic!("{from} imports {spec}, which the import map does not resolve");
}

#[test]
fn the_vendor_list_is_what_the_page_loads() {
    let root = web_root();
    if !root.join("node_modules/three/package.json").exists() {
        mambatalk_tests::skip_unless_required(
            "the vendor-list check",
            "web_client/node_modules is missing (npm ci --prefix web_client)",
        );
        return;
    }
    let html = std::fs::read_to_string(root.join("index.html")).unwrap();
    let map = import_map(&html);
    // `import … from "x"`, `export … from "x"`, `import "x"`, `import("x")`.
    let imports = regex::Regex::new(
        r#"(?:\b(?:import|export)\s[^'";]*?\bfrom\s*|\bimport\s*\(\s*|\bimport\s+)["']([^"']+)["']"#,
    )
    .unwrap();
    let fetched = regex::Regex::new(r#"["'](node_modules/[^"']+)["']"#).unwrap();
    let mut seen = BTreeSet::new();
    let mut todo = vec!["js/main.js".to_owned()];
    let mut vendor = BTreeSet::new();
    while let Some(module) = todo.pop() {
        if !seen.insert(module.clone()) {
            continue;
        }
        let src =
            std::fs::read_to_string(root.join(&module)).unwrap_or_else(|e| panic!("{module}: {e}"));
        for c in imports.captures_iter(&src) {
            todo.push(resolve(&c[1], &module, &map));
        }
        if module.starts_with("node_modules/") {
            vendor.insert(module);
        } else {
            for c in fetched.captures_iter(&src) {
                vendor.insert(c[1].to_owned());
            }
        }
    }
    let listed: BTreeSet<String> = std::fs::read_to_string(root.join("vendor.txt"))
        .unwrap()
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(str::to_owned)
        .collect();
    assert!(
        vendor.contains("node_modules/@pixiv/three-vrm/lib/three-vrm.module.js"),
        "the crawl did not reach the avatar view's modules: {vendor:?}"
    );
    assert_eq!(
        listed, vendor,
        "web_client/vendor.txt (left) against the files the page loads (right)"
    );
    for f in &listed {
        assert!(
            root.join(f).is_file(),
            "{f} is not in web_client/node_modules"
        );
    }
}
