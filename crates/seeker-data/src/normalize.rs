//! Min–max normalisation to [-1, 1], as Diffusion Policy's `LinearNormalizer` in its
//! default `range` mode: per dimension `y = scale * x + offset` with
//! `scale = 2 / (max - min)` and `offset = -1 - scale * min`. A dimension whose range is
//! below `1e-4` is only centred (`scale = 1`, its constant value maps to 0), exactly as DP
//! does, so constant dimensions (a fixed gripper, say) never blow up.
//!
//! Statistics are computed once per dataset, streaming over demos, and saved as JSON next
//! to anything trained on them.

use std::collections::BTreeMap;
use std::path::Path;

use crate::error::{DataError, Result};
use crate::robomimic::Dataset;

/// Range below which a dimension is treated as constant (DP's `range_eps`).
pub const RANGE_EPS: f32 = 1e-4;

/// One key's per-dimension statistics and the affine map they define.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MinMaxNormalizer {
    pub min: Vec<f32>,
    pub max: Vec<f32>,
    pub scale: Vec<f32>,
    pub offset: Vec<f32>,
}

impl MinMaxNormalizer {
    /// Builds the map from per-dimension minima and maxima.
    pub fn from_min_max(min: Vec<f32>, max: Vec<f32>) -> Result<Self> {
        if min.len() != max.len() || min.is_empty() {
            return Err(DataError::Invalid(format!(
                "normalizer: min has {} dims and max {}; expected the same, at least 1",
                min.len(),
                max.len()
            )));
        }
        let mut scale = Vec::with_capacity(min.len());
        let mut offset = Vec::with_capacity(min.len());
        for (d, (&lo, &hi)) in min.iter().zip(&max).enumerate() {
            if !lo.is_finite() || !hi.is_finite() || hi < lo {
                return Err(DataError::Invalid(format!(
                    "normalizer: dimension {d} has min {lo} and max {hi}; expected finite min <= max"
                )));
            }
            if hi - lo < RANGE_EPS {
                scale.push(1.0);
                offset.push(-lo);
            } else {
                let s = 2.0 / (hi - lo);
                scale.push(s);
                offset.push(-1.0 - s * lo);
            }
        }
        Ok(MinMaxNormalizer {
            min,
            max,
            scale,
            offset,
        })
    }

    /// Fits to rows of `dim` values (`data.len()` a multiple of `dim`).
    pub fn fit(data: &[f32], dim: usize) -> Result<Self> {
        let mut stats = RunningMinMax::new(dim);
        stats.update(data)?;
        stats.finish()
    }

    pub fn dim(&self) -> usize {
        self.min.len()
    }

    /// In place: `x ← scale ⊙ x + offset`, rows of `dim` values.
    pub fn normalize(&self, data: &mut [f32]) {
        for row in data.chunks_exact_mut(self.dim()) {
            for ((x, s), o) in row.iter_mut().zip(&self.scale).zip(&self.offset) {
                *x = *x * s + o;
            }
        }
    }

    /// In place: the inverse map, `x ← (x - offset) / scale`.
    pub fn unnormalize(&self, data: &mut [f32]) {
        for row in data.chunks_exact_mut(self.dim()) {
            for ((x, s), o) in row.iter_mut().zip(&self.scale).zip(&self.offset) {
                *x = (*x - o) / s;
            }
        }
    }
}

/// Streaming per-dimension min and max.
#[derive(Clone, Debug)]
pub struct RunningMinMax {
    min: Vec<f32>,
    max: Vec<f32>,
    rows: usize,
}

impl RunningMinMax {
    pub fn new(dim: usize) -> Self {
        RunningMinMax {
            min: vec![f32::INFINITY; dim],
            max: vec![f32::NEG_INFINITY; dim],
            rows: 0,
        }
    }

    pub fn update(&mut self, data: &[f32]) -> Result<()> {
        let dim = self.min.len();
        if dim == 0 || !data.len().is_multiple_of(dim) {
            return Err(DataError::Invalid(format!(
                "normalizer: {} values do not split into rows of {dim}",
                data.len()
            )));
        }
        for row in data.chunks_exact(dim) {
            for (d, &x) in row.iter().enumerate() {
                if !x.is_finite() {
                    return Err(DataError::Invalid(format!(
                        "normalizer: row {} dimension {d} is {x}; expected a finite value",
                        self.rows
                    )));
                }
                self.min[d] = self.min[d].min(x);
                self.max[d] = self.max[d].max(x);
            }
            self.rows += 1;
        }
        Ok(())
    }

    pub fn finish(self) -> Result<MinMaxNormalizer> {
        if self.rows == 0 {
            return Err(DataError::Invalid("normalizer: no data to fit".into()));
        }
        MinMaxNormalizer::from_min_max(self.min, self.max)
    }
}

/// Normalizers by key (`actions`, `obs/robot0_eef_pos`, …), saved as one JSON file.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Normalizers {
    pub keys: BTreeMap<String, MinMaxNormalizer>,
}

impl Normalizers {
    /// Fits one normalizer per key over every demo of the given datasets, reading each key
    /// demo by demo (low-dimensional keys only; never whole images).
    pub fn fit(datasets: &[Dataset], keys: &[&str]) -> Result<Self> {
        let mut out = BTreeMap::new();
        for &key in keys {
            let mut stats: Option<RunningMinMax> = None;
            for ds in datasets {
                for demo in 0..ds.demos().len() {
                    let arr = ds.array(demo, key)?;
                    let dim = arr.row_len().max(1);
                    let s = stats.get_or_insert_with(|| RunningMinMax::new(dim));
                    if s.min.len() != dim {
                        return Err(DataError::layout(
                            ds.path(),
                            arr.key(),
                            format!("expected {} values per frame, found {dim}", s.min.len()),
                        ));
                    }
                    s.update(&arr.read_all_f32()?)
                        .map_err(|e| DataError::value(ds.path(), arr.key(), e.to_string()))?;
                }
            }
            let stats = stats.ok_or_else(|| {
                DataError::Invalid(format!("normalizer for {key}: no datasets given"))
            })?;
            out.insert(key.to_string(), stats.finish()?);
        }
        Ok(Normalizers { keys: out })
    }

    pub fn get(&self, key: &str) -> Result<&MinMaxNormalizer> {
        self.keys.get(key).ok_or_else(|| {
            DataError::Invalid(format!(
                "no normalizer for `{key}` (have: {})",
                self.keys.keys().cloned().collect::<Vec<_>>().join(", ")
            ))
        })
    }

    /// Writes the JSON atomically (temporary name, then rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self)
            .map_err(|e| DataError::Invalid(format!("normalizer JSON: {e}")))?;
        crate::atomic::write_bytes(path, text.as_bytes())
    }

    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
        let n: Normalizers = serde_json::from_str(&text).map_err(|e| {
            DataError::layout(
                path,
                "normalizer",
                format!("expected normalizer JSON ({e})"),
            )
        })?;
        for (key, norm) in &n.keys {
            let dims = [
                norm.min.len(),
                norm.max.len(),
                norm.scale.len(),
                norm.offset.len(),
            ];
            if dims.iter().any(|&d| d != dims[0]) || dims[0] == 0 {
                return Err(DataError::layout(
                    path,
                    key,
                    format!("min/max/scale/offset have lengths {dims:?}; expected equal"),
                ));
            }
        }
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maps_range_to_minus_one_one_and_back() {
        let data = [0.0f32, 10.0, 4.0, -10.0, 2.0, 0.0];
        let n = MinMaxNormalizer::fit(&data, 2).unwrap();
        assert_eq!(n.min, vec![0.0, -10.0]);
        assert_eq!(n.max, vec![4.0, 10.0]);
        let mut x = data;
        n.normalize(&mut x);
        assert_eq!(x, [-1.0, 1.0, 1.0, -1.0, 0.0, 0.0]);
        n.unnormalize(&mut x);
        for (a, b) in x.iter().zip(&data) {
            assert!((a - b).abs() < 1e-6);
        }
    }

    #[test]
    fn constant_dimension_maps_to_zero() {
        let n = MinMaxNormalizer::fit(&[3.0, 1.0, 3.0, 2.0], 2).unwrap();
        let mut x = [3.0, 1.5];
        n.normalize(&mut x);
        assert_eq!(x, [0.0, 0.0]);
    }

    #[test]
    fn rejects_nan_and_ragged_rows() {
        assert!(MinMaxNormalizer::fit(&[1.0, f32::NAN], 2).is_err());
        assert!(MinMaxNormalizer::fit(&[1.0, 2.0, 3.0], 2).is_err());
        assert!(MinMaxNormalizer::fit(&[], 2).is_err());
    }

    #[test]
    fn json_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let mut n = Normalizers::default();
        n.keys.insert(
            "actions".into(),
            MinMaxNormalizer::fit(&[0.0, 1.0, 2.0, 5.0], 2).unwrap(),
        );
        let p = dir.path().join("normalizer.json");
        n.save(&p).unwrap();
        assert_eq!(Normalizers::load(&p).unwrap(), n);
        std::fs::write(
            &p,
            "{\"keys\": {\"a\": {\"min\": [0], \"max\": [1, 2], \"scale\": [1], \"offset\": [0]}}}",
        )
        .unwrap();
        assert!(Normalizers::load(&p).is_err());
    }
}
