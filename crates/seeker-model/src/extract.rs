//! ROIs for every frame of a demo with a trained readout (paper §5: "ROIs are precomputed
//! offline for every frame of a dataset"). Per frame: the top-p patch mask, the tight box
//! in stored-image pixels, the fused map after head dropping, the per-head maps and weights,
//! the context vector and the keyframe score.

use std::path::Path;

use burn::prelude::*;
use seeker_data::image::BoxPx;
use seeker_data::Dataset;
use seeker_vision::cache::FeatureCache;

use crate::checkpoint::Checkpoint;
use crate::error::{tensor_vec, Result, SeekerError};
use crate::keyframes;
use crate::proprio;
use crate::readout::{Readout, ReadoutOutput};
use crate::roi::{self, CellGeometry, RoiConfig, ViewCrop};

/// Frames per readout call.
const CHUNK: usize = 64;

/// A demo's ROIs, frame-major.
#[derive(Debug, Clone, Default)]
pub struct DemoRois {
    pub frames: usize,
    pub patches: usize,
    pub heads: usize,
    pub dim: usize,
    /// `[T, Np]`, 1 = kept by top-p.
    pub mask: Vec<u8>,
    /// `[T, 4]` (x_min, y_min, x_max, y_max) in stored-frame pixels.
    pub box_px: Vec<f32>,
    /// `[T, 3]` (top, left, side): the crop of the stored frame the tokens came from.
    pub view: Vec<f32>,
    /// `[T, Np]`, after dropping the lowest heads.
    pub fused: Vec<f32>,
    /// `[T, H, Np]`, the last step's head maps.
    pub head_maps: Vec<f32>,
    /// `[T, H]`
    pub head_weights: Vec<f32>,
    /// `[T, D]`
    pub context: Vec<f32>,
    /// `[T]`: 1 − cos(C̃_{t−1}, C̃_t).
    pub keyframe: Vec<f32>,
}

impl DemoRois {
    pub fn box_at(&self, t: usize) -> BoxPx {
        let b = &self.box_px[4 * t..4 * t + 4];
        BoxPx::new(b[0], b[1], b[2], b[3])
    }
}

/// Where token cells sit in the 224 input for a backbone of the given name.
pub fn geometry(backbone: &str, grid: [usize; 2], stride_px: usize) -> CellGeometry {
    if backbone.starts_with("efficientnet") {
        CellGeometry::efficientnet_lite0()
    } else {
        CellGeometry::vit((grid[0], grid[1]), stride_px)
    }
}

/// A trained readout ready to run on one task's frames.
pub struct Extractor {
    readout: Readout,
    pub geometry: CellGeometry,
    roi: RoiConfig,
    task: Vec<f32>,
    state_dim: usize,
    token_dim: usize,
    device: Device,
}

impl Extractor {
    pub fn new(ckpt: &Checkpoint, task_embedding: Vec<f32>) -> Result<Self> {
        let device = crate::device::inference();
        let t = &ckpt.meta.tokens;
        if task_embedding.len() != ckpt.meta.task_dim {
            return Err(SeekerError::Invalid(format!(
                "task embedding has {} values, the checkpoint expects {}",
                task_embedding.len(),
                ckpt.meta.task_dim
            )));
        }
        Ok(Extractor {
            readout: ckpt.readout(&device)?,
            geometry: geometry(&t.backbone, t.grid, t.stride_px),
            roi: ckpt.config.roi.config(),
            task: task_embedding,
            state_dim: ckpt.meta.state_dim,
            token_dim: t.dim,
            device,
        })
    }

    /// The readout over a demo's frames in chunks: `tokens(t)` gives frame t's tokens
    /// `[Np·D]`, `state` is `[T, S]` normalised; `each(t0, n, outputs)` sees frames
    /// `t0..t0+n` (outputs `[n, …]`).
    fn run(
        &self,
        frames: usize,
        tokens: &mut dyn FnMut(usize) -> Result<Vec<f32>>,
        state: &[f32],
        each: &mut dyn FnMut(usize, usize, ReadoutOutput) -> Result<()>,
    ) -> Result<()> {
        let np = self.geometry.grid.0 * self.geometry.grid.1;
        let (s, d_in) = (self.state_dim, self.token_dim);
        if state.len() != frames * s {
            return Err(SeekerError::Invalid(format!(
                "extract: {frames} frames but {} state values (x{s})",
                state.len(),
            )));
        }
        for t0 in (0..frames).step_by(CHUNK) {
            let n = CHUNK.min(frames - t0);
            let mut tok = Vec::with_capacity(n * np * d_in);
            for t in t0..t0 + n {
                let v = tokens(t)?;
                if v.len() != np * d_in {
                    return Err(SeekerError::Invalid(format!(
                        "frame {t}: {} token values, expected {np} x {d_in}",
                        v.len()
                    )));
                }
                tok.extend_from_slice(&v);
            }
            let task: Vec<f32> = self
                .task
                .iter()
                .copied()
                .cycle()
                .take(n * self.task.len())
                .collect();
            let o = self.readout.forward(
                Tensor::<1>::from_floats(tok.as_slice(), &self.device).reshape([n, np, d_in]),
                Tensor::<1>::from_floats(task.as_slice(), &self.device)
                    .reshape([n, self.task.len()]),
                Tensor::<1>::from_floats(&state[t0 * s..(t0 + n) * s], &self.device)
                    .reshape([n, s]),
                None,
            )?;
            each(t0, n, o)?;
        }
        Ok(())
    }

    /// The context vectors `C̃` of a demo's frames, `[T·D]` (what a later view's Seeker
    /// conditions on); arguments as in [`Extractor::demo`].
    pub fn contexts(
        &self,
        frames: usize,
        tokens: &mut dyn FnMut(usize) -> Result<Vec<f32>>,
        state: &[f32],
    ) -> Result<Vec<f32>> {
        let mut out = Vec::new();
        self.run(frames, tokens, state, &mut |_, _, o| {
            out.extend(tensor_vec(o.context)?);
            Ok(())
        })?;
        Ok(out)
    }

    /// One demo: `tokens(t)` gives frame t's tokens `[Np·D]`, `state` is `[T, S]` normalised,
    /// `views[t]` the crop the tokens were taken from.
    pub fn demo(
        &self,
        frames: usize,
        tokens: &mut dyn FnMut(usize) -> Result<Vec<f32>>,
        state: &[f32],
        views: &[ViewCrop],
    ) -> Result<DemoRois> {
        let np = self.geometry.grid.0 * self.geometry.grid.1;
        if views.len() != frames {
            return Err(SeekerError::Invalid(format!(
                "extract: {frames} frames but {} views",
                views.len()
            )));
        }
        let mut out = DemoRois {
            frames,
            patches: np,
            ..DemoRois::default()
        };
        let mut contexts = Vec::with_capacity(frames);
        self.run(frames, tokens, state, &mut |t0, n, o| {
            let h = o.head_weights.dims()[1];
            let d = o.context.dims()[1];
            out.heads = h;
            out.dim = d;
            let maps = tensor_vec(o.head_maps.reshape([n, h * np]))?;
            let weights = tensor_vec(o.head_weights)?;
            let ctx = tensor_vec(o.context)?;
            for i in 0..n {
                let r = roi::extract(
                    &maps[i * h * np..(i + 1) * h * np],
                    &weights[i * h..(i + 1) * h],
                    &self.geometry,
                    &views[t0 + i],
                    &self.roi,
                )?;
                out.mask.extend(r.mask.iter().map(|&m| u8::from(m)));
                out.box_px.extend([
                    r.box_px.x_min,
                    r.box_px.y_min,
                    r.box_px.x_max,
                    r.box_px.y_max,
                ]);
                out.fused.extend_from_slice(&r.fused);
                let v = &views[t0 + i];
                out.view.extend([v.top, v.left, v.side]);
                contexts.push(ctx[i * d..(i + 1) * d].to_vec());
            }
            out.head_maps.extend_from_slice(&maps);
            out.head_weights.extend_from_slice(&weights);
            out.context.extend_from_slice(&ctx);
            Ok(())
        })?;
        out.keyframe = keyframes::scores(&contexts);
        Ok(out)
    }
}

/// A frozen Seeker's context of every frame of every demo of `ds` (`[T·D]` each), from the
/// centre view of the dataset's cache `features` of that Seeker's camera: what a second view's
/// Seeker conditions on (§4), computed once before training, which keeps the first view
/// frozen and cheap.
pub fn first_view_contexts(
    ckpt: &Checkpoint,
    features: &Path,
    task: &str,
    ds: &Dataset,
) -> Result<Vec<Vec<f32>>> {
    let cache = FeatureCache::open(features)?;
    ckpt.check_features(&cache, ds)?;
    let entry = ckpt.task(Some(task), ds.env_name())?;
    let extractor = Extractor::new(ckpt, entry.embedding.clone())?;
    let mut out = Vec::with_capacity(ds.demos().len());
    for (i, d) in ds.demos().iter().enumerate() {
        let m = &ckpt.config.model;
        let (state, _) = proprio::states(ds, i, &ckpt.normalizers, m.proprio, m.rotation)?;
        let tokens = cache.demo(&d.name)?;
        out.push(extractor.contexts(
            d.len,
            &mut |f| {
                tokens.tokens(f, 0).ok_or_else(|| {
                    SeekerError::file(features, format!("{}: no tokens for frame {f}", d.name))
                })
            },
            &state,
        )?);
    }
    Ok(out)
}
