//! How a foreign file names what our readers look for (`--keys MAP.toml`): a robomimic or
//! MimicGen file whose ground truth carries names of its own. Every reader asks for our key
//! (`obs/oracle_bbox_agentview`); a [`Dataset`](crate::Dataset) opened with a map reads the
//! file's key instead.
//!
//! ```toml
//! # {camera} and {object} stand for a name (no `/`); a key may use either or both.
//! [keys]
//! "obs/oracle_bbox_{camera}" = "obs/{camera}_target_box"
//! "obs/{camera}_bbox_{object}" = "obs/boxes/{object}/{camera}"
//! "obs/stage_object" = "obs/grasped_index"        # object indices, as ours are
//! "obs/{camera}_world_from_camera" = "obs/{camera}_extrinsics"   # [T,16] or [T,4,4]
//! "obs/robot0_eef_pos" = "obs/ee_pos"
//!
//! # The object names the indices refer to, when the demos carry no `objects` attribute.
//! objects = ["red_cube", "green_cube"]
//! # A constant row-major 3×3 K per camera, as an attribute of the file's `data` group, when
//! # the file has no per-frame `obs/<camera>_intrinsics`.
//! intrinsics_attr = "{camera}_K"
//! ```

use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;

use crate::error::{DataError, Result};

#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KeyMap {
    /// Our key (a pattern) → the file's key (a pattern with the same placeholders).
    #[serde(default)]
    pub keys: BTreeMap<String, String>,
    /// The names `obs/stage_object` and `obs/stage_target` index, in order.
    #[serde(default)]
    pub objects: Option<Vec<String>>,
    /// The `data` group attribute holding a camera's 3×3 K (`{camera}` replaced).
    #[serde(default)]
    pub intrinsics_attr: Option<String>,
}

const PLACEHOLDERS: [&str; 2] = ["{camera}", "{object}"];

/// A pattern as literal pieces and the placeholders between them.
fn pieces(pattern: &str) -> (Vec<&str>, Vec<&str>) {
    let (mut lits, mut names) = (Vec::new(), Vec::new());
    let mut rest = pattern;
    loop {
        let next = PLACEHOLDERS
            .iter()
            .filter_map(|p| rest.find(p).map(|i| (i, *p)))
            .min();
        match next {
            Some((i, p)) => {
                lits.push(&rest[..i]);
                names.push(p);
                rest = &rest[i + p.len()..];
            }
            None => {
                lits.push(rest);
                return (lits, names);
            }
        }
    }
}

/// The placeholders' values if `key` matches `pattern` (each value a non-empty name without
/// `/`, the shortest that lets the rest match).
fn capture(pattern: &str, key: &str) -> Option<Vec<(&'static str, String)>> {
    let (lits, names) = pieces(pattern);
    let mut rest = key.strip_prefix(lits[0])?;
    let mut values = Vec::new();
    for (k, name) in names.iter().enumerate() {
        let lit = lits[k + 1];
        let last = k + 1 == names.len();
        let end = if last && lit.is_empty() {
            rest.len()
        } else if last {
            rest.len()
                .checked_sub(lit.len())
                .filter(|_| rest.ends_with(lit))?
        } else {
            rest.get(1..)?.find(lit)? + 1
        };
        let value = &rest[..end];
        if value.is_empty() || value.contains('/') {
            return None;
        }
        let name = PLACEHOLDERS.iter().find(|p| **p == *name)?;
        values.push((*name, value.to_string()));
        rest = &rest[end + lit.len()..];
    }
    rest.is_empty().then_some(values)
}

impl KeyMap {
    /// Reads and checks a map: every file key uses only the placeholders of its key.
    pub fn load(path: &Path) -> Result<KeyMap> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| DataError::Invalid(format!("{}: {e}", path.display())))?;
        let map: KeyMap = toml::from_str(&text).map_err(|e| {
            DataError::Invalid(format!(
                "{}: {}",
                path.display(),
                e.to_string().replace('\n', " ")
            ))
        })?;
        for (ours, theirs) in &map.keys {
            let (_, a) = pieces(ours);
            let (_, b) = pieces(theirs);
            if let Some(p) = b.iter().find(|p| !a.contains(p)) {
                return Err(DataError::Invalid(format!(
                    "{}: keys.\"{ours}\" = \"{theirs}\" uses {p}, which \"{ours}\" does not bind",
                    path.display()
                )));
            }
            if ours.is_empty() || theirs.is_empty() {
                return Err(DataError::Invalid(format!(
                    "{}: an empty key in [keys]",
                    path.display()
                )));
            }
        }
        Ok(map)
    }

    /// The file's key for our `key`, or `key` itself: an exact key first, else the matching
    /// pattern with the most literal characters (the most specific).
    pub fn resolve(&self, key: &str) -> String {
        if let Some(k) = self.keys.get(key) {
            return k.clone();
        }
        let literal = |p: &str| pieces(p).0.iter().map(|l| l.len()).sum::<usize>();
        let best = self
            .keys
            .iter()
            .filter_map(|(ours, theirs)| Some((literal(ours), theirs, capture(ours, key)?)))
            .max_by_key(|(n, _, _)| *n);
        match best {
            Some((_, theirs, values)) => {
                let mut out = theirs.clone();
                for (p, v) in values {
                    out = out.replace(p, &v);
                }
                out
            }
            None => key.to_string(),
        }
    }

    /// The attribute holding `camera`'s K, if the map names one.
    pub fn intrinsics_attr(&self, camera: &str) -> Option<String> {
        self.intrinsics_attr
            .as_ref()
            .map(|a| a.replace("{camera}", camera))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map(pairs: &[(&str, &str)]) -> KeyMap {
        KeyMap {
            keys: pairs
                .iter()
                .map(|(a, b)| (a.to_string(), b.to_string()))
                .collect(),
            ..KeyMap::default()
        }
    }

    #[test]
    fn patterns_bind_cameras_and_objects_and_exact_keys_come_first() {
        let m = map(&[
            ("obs/oracle_bbox_{camera}", "obs/{camera}_target_box"),
            ("obs/{camera}_bbox_{object}", "obs/boxes/{object}/{camera}"),
            ("obs/stage", "obs/phase"),
            ("obs/oracle_bbox_agentview", "obs/gt"),
        ]);
        assert_eq!(m.resolve("obs/oracle_bbox_agentview"), "obs/gt");
        assert_eq!(
            m.resolve("obs/oracle_bbox_robot0_eye_in_hand"),
            "obs/robot0_eye_in_hand_target_box"
        );
        assert_eq!(
            m.resolve("obs/agentview_bbox_cubeA"),
            "obs/boxes/cubeA/agentview"
        );
        assert_eq!(
            m.resolve("obs/robot0_eye_in_hand_bbox_square_nut"),
            "obs/boxes/square_nut/robot0_eye_in_hand"
        );
        assert_eq!(m.resolve("obs/stage"), "obs/phase");
        assert_eq!(
            m.resolve("obs/stage_object"),
            "obs/stage_object",
            "an exact key is not a prefix"
        );
        assert_eq!(m.resolve("actions"), "actions");
        assert_eq!(
            capture("obs/{camera}_x", "obs/a/b_x"),
            None,
            "no `/` in a name"
        );
        assert_eq!(
            capture("obs/{camera}_x", "obs/_x"),
            None,
            "names are not empty"
        );
    }

    #[test]
    fn a_map_that_uses_an_unbound_placeholder_or_an_unknown_key_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("keys.toml");
        std::fs::write(&p, "[keys]\n\"obs/stage\" = \"obs/{camera}_stage\"\n").unwrap();
        let e = KeyMap::load(&p).unwrap_err().to_string();
        assert!(e.contains("keys.toml") && e.contains("{camera}"), "{e}");
        std::fs::write(&p, "objectz = [\"a\"]\n").unwrap();
        let e = KeyMap::load(&p).unwrap_err().to_string();
        assert!(e.contains("objectz"), "{e}");
        std::fs::write(
            &p,
            "objects = [\"a\", \"b\"]\nintrinsics_attr = \"{camera}_K\"\n[keys]\n\"obs/stage\" = \"obs/phase\"\n",
        )
        .unwrap();
        let m = KeyMap::load(&p).unwrap();
        assert_eq!(
            m.objects.as_deref(),
            Some(&["a".to_string(), "b".into()][..])
        );
        assert_eq!(
            m.intrinsics_attr("agentview").as_deref(),
            Some("agentview_K")
        );
    }

    #[test]
    fn the_shipped_example_loads_and_the_more_specific_pattern_wins() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/keys/example.toml");
        let m = KeyMap::load(&p).unwrap();
        assert_eq!(
            m.resolve("obs/agentview_bbox_red_cube_visible"),
            "obs/boxes/red_cube/agentview_valid"
        );
        assert_eq!(
            m.resolve("obs/agentview_bbox_red_cube"),
            "obs/boxes/red_cube/agentview"
        );
        assert_eq!(
            m.resolve("obs/oracle_bbox_agentview"),
            "obs/agentview_target_box"
        );
    }
}
