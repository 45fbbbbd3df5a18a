//! The crate's modules are layers (docs/architecture.md): a module may name only modules of
//! its own layer or below. This reads every source file's code (its tests excluded) and
//! fails on an upward `crate::` path.

use std::collections::BTreeMap;
use std::path::Path;

/// Layer of each module, lowest first; the same table as `lib.rs` and docs/architecture.md.
const LAYERS: &[(usize, &[&str])] = &[
    (
        0,
        &[
            "nn",
            "backbone_device",
            "device",
            "error",
            "keyframes",
            "optim",
            "proprio",
            "pth",
            "roi",
            "roi_device",
            "roi_metrics",
            "scheduler",
            "trim",
        ],
    ),
    (1, &["readout", "rvt2", "unet"]),
    (2, &["diffusion_head"]),
    (3, &["seeker"]),
    (4, &["config"]),
    (5, &["run", "checkpoint", "authors"]),
    (6, &["extract", "rvt2_train", "samples"]),
    (7, &["train"]),
];

fn layer_of() -> BTreeMap<&'static str, usize> {
    LAYERS
        .iter()
        .flat_map(|(l, mods)| mods.iter().map(move |m| (*m, *l)))
        .collect()
}

/// The module names a source text refers to as `crate::name`, including grouped
/// `use crate::{a, b::c}` imports.
fn referenced(code: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = code;
    while let Some(i) = rest.find("crate::") {
        rest = &rest[i + "crate::".len()..];
        if let Some(group) = rest.strip_prefix('{') {
            let end = group.find('}').unwrap_or(group.len());
            for item in group[..end].split(',') {
                let name: String = item
                    .trim()
                    .chars()
                    .take_while(|c| c.is_alphanumeric() || *c == '_')
                    .collect();
                if !name.is_empty() {
                    out.push(name);
                }
            }
        } else {
            let name: String = rest
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_')
                .collect();
            out.push(name);
        }
    }
    out
}

#[test]
fn no_module_imports_from_a_layer_above_it() {
    let layers = layer_of();
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    for entry in std::fs::read_dir(&src).unwrap() {
        let p = entry.unwrap().path();
        if p.is_dir() {
            for e in std::fs::read_dir(&p).unwrap() {
                files.push((
                    p.file_name().unwrap().to_str().unwrap().to_string(),
                    e.unwrap().path(),
                ));
            }
        } else if p.extension().is_some_and(|e| e == "rs") {
            let stem = p.file_stem().unwrap().to_str().unwrap().to_string();
            files.push((stem, p));
        }
    }
    let mut seen = 0;
    let mut problems = Vec::new();
    for (module, path) in files {
        if module == "lib" {
            continue;
        }
        let Some(&own) = layers.get(module.as_str()) else {
            problems.push(format!(
                "{}: module `{module}` is in no layer",
                path.display()
            ));
            continue;
        };
        let text = std::fs::read_to_string(&path).unwrap();
        let code = text.split("#[cfg(test)]").next().unwrap_or("");
        for name in referenced(code) {
            match layers.get(name.as_str()) {
                Some(&l) if l > own => problems.push(format!(
                    "{}: `{module}` (layer {own}) names crate::{name} (layer {l})",
                    path.display()
                )),
                Some(_) => {}
                None => problems.push(format!("{}: crate::{name} is in no layer", path.display())),
            }
        }
        seen += 1;
    }
    assert!(seen >= 20, "read {seen} modules");
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

#[test]
fn the_reference_reader_sees_grouped_and_plain_paths() {
    let code = "use crate::{error::Result, roi};\nlet x = crate::train::adamw();";
    assert_eq!(referenced(code), ["error", "roi", "train"]);
}
