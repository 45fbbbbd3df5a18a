//! Reads training windows (see [`crate::window`]) from a dataset: a few image and
//! low-dimensional observation frames and a chunk of actions, never the whole episode.

use crate::array::StoredArray;
use crate::error::{DataError, Result};
use crate::robomimic::Dataset;
use crate::window::WindowConfig;

/// The arrays of one demo that windows read, opened once.
#[derive(Clone, Debug)]
struct DemoArrays {
    len: usize,
    actions: StoredArray,
    images: Vec<StoredArray>,
    lowdim: Vec<StoredArray>,
}

/// One window's data.
#[derive(Clone, Debug, PartialEq)]
pub struct Window {
    /// Per image key: `[n_obs_steps, H, W, 3]` uint8.
    pub images: Vec<Vec<u8>>,
    /// Per image key: `(H, W)`.
    pub image_sizes: Vec<(usize, usize)>,
    /// Per low-dim key: `[n_obs_steps, k]` as f32.
    pub lowdim: Vec<Vec<f32>>,
    /// `[horizon, action_dim]` as f32.
    pub actions: Vec<f32>,
}

/// Reads windows of one dataset; shareable across threads.
#[derive(Clone, Debug)]
pub struct WindowReader {
    config: WindowConfig,
    demos: Vec<DemoArrays>,
    image_keys: Vec<String>,
    lowdim_keys: Vec<String>,
}

impl WindowReader {
    /// Opens `obs/<key>` for each image and low-dim key, and `actions`, in every demo.
    /// Keys are given without the `obs/` prefix (`agentview_image`, `robot0_eef_pos`).
    pub fn new(
        dataset: &Dataset,
        config: WindowConfig,
        image_keys: &[&str],
        lowdim_keys: &[&str],
    ) -> Result<Self> {
        config.validate()?;
        let mut demos = Vec::with_capacity(dataset.demos().len());
        for (i, info) in dataset.demos().iter().enumerate() {
            let open = |k: &str| dataset.array(i, &format!("obs/{k}"));
            let images = image_keys
                .iter()
                .map(|k| open(k))
                .collect::<Result<Vec<_>>>()?;
            for a in &images {
                if a.shape().len() != 4 || a.shape()[3] != 3 {
                    return Err(DataError::layout(
                        dataset.path(),
                        a.key(),
                        format!(
                            "expected an image [T, H, W, 3], found shape {:?}",
                            a.shape()
                        ),
                    ));
                }
            }
            let lowdim = lowdim_keys
                .iter()
                .map(|k| open(k))
                .collect::<Result<Vec<_>>>()?;
            demos.push(DemoArrays {
                len: info.len,
                actions: dataset.array(i, "actions")?,
                images,
                lowdim,
            });
        }
        Ok(WindowReader {
            config,
            demos,
            image_keys: image_keys.iter().map(|s| s.to_string()).collect(),
            lowdim_keys: lowdim_keys.iter().map(|s| s.to_string()).collect(),
        })
    }

    pub fn config(&self) -> &WindowConfig {
        &self.config
    }

    pub fn image_keys(&self) -> &[String] {
        &self.image_keys
    }

    pub fn lowdim_keys(&self) -> &[String] {
        &self.lowdim_keys
    }

    /// Episode lengths, in demo order (the input of [`crate::WindowSampler::new`]).
    pub fn episode_lengths(&self) -> Vec<usize> {
        self.demos.iter().map(|d| d.len).collect()
    }

    /// Reads the window at frame `t` of demo `demo`.
    pub fn read(&self, demo: usize, t: usize) -> Result<Window> {
        let d = self.demos.get(demo).ok_or_else(|| {
            DataError::Invalid(format!(
                "demo index {demo} is out of range ({} demos)",
                self.demos.len()
            ))
        })?;
        if t >= d.len {
            return Err(DataError::Invalid(format!(
                "frame {t} is outside demo {demo} of {} frames",
                d.len
            )));
        }
        let obs = self.config.obs_frames(t, d.len);
        let act = self.config.action_frames(t, d.len);
        let mut images = Vec::with_capacity(d.images.len());
        let mut image_sizes = Vec::with_capacity(d.images.len());
        for a in &d.images {
            images.push(gather::<u8>(a, &obs)?);
            image_sizes.push((a.shape()[1], a.shape()[2]));
        }
        let mut lowdim = Vec::with_capacity(d.lowdim.len());
        for a in &d.lowdim {
            lowdim.push(gather_f32(a, &obs)?);
        }
        let actions = gather_f32(&d.actions, &act)?;
        Ok(Window {
            images,
            image_sizes,
            lowdim,
            actions,
        })
    }
}

/// Reads the rows covering `frames` in one go, then picks them (repeats included).
fn gather<T: crate::Element>(a: &StoredArray, frames: &[usize]) -> Result<Vec<T>> {
    let (lo, hi) = span(frames);
    let block = a.read_rows::<T>(lo, hi + 1)?;
    Ok(pick(&block, a.row_len(), lo, frames))
}

fn gather_f32(a: &StoredArray, frames: &[usize]) -> Result<Vec<f32>> {
    let (lo, hi) = span(frames);
    let block = a.read_rows_f32(lo, hi + 1)?;
    Ok(pick(&block, a.row_len(), lo, frames))
}

fn span(frames: &[usize]) -> (usize, usize) {
    let lo = frames.iter().copied().min().unwrap_or(0);
    let hi = frames.iter().copied().max().unwrap_or(0);
    (lo, hi)
}

fn pick<T: Copy>(block: &[T], row: usize, lo: usize, frames: &[usize]) -> Vec<T> {
    let mut out = Vec::with_capacity(frames.len() * row);
    for &f in frames {
        let s = (f - lo) * row;
        out.extend_from_slice(&block[s..s + row]);
    }
    out
}
