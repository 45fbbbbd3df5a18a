//! Training windows as Diffusion Policy samples them, and a seeded epoch sampler.
//!
//! For a frame `t` of an episode of length `L`, a window holds the `n_obs_steps`
//! observations ending at `t` and the `horizon` actions starting at `t - (n_obs_steps - 1)`
//! (for the defaults, frames `t-1, t` and actions `t-1 .. t+14`). Indices that fall outside
//! the episode repeat its first or last frame, as Diffusion Policy's `SequenceSampler` pads.
//!
//! Which `t` are sampled follows Diffusion Policy too: a window may run `pad_after` steps
//! past the episode's end (default `n_action_steps - 1 = 7`), so `t` ranges over
//! `0 ..= L - horizon + pad_after + n_obs_steps - 1` (at most `L - 1`; none when that is
//! negative, as in DP, e.g. episodes under 8 frames with the defaults). Set
//! `pad_after = horizon - n_obs_steps` to sample every frame of every episode.

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::error::{DataError, Result};

/// Window geometry; defaults are Diffusion Policy's (and the paper's).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WindowConfig {
    /// Observations per window, ending at `t` (paper: 2).
    pub n_obs_steps: usize,
    /// Actions per window, starting at `t - (n_obs_steps - 1)` (paper: 16).
    pub horizon: usize,
    /// How many action steps a window may run past the episode's end (DP: n_action_steps - 1).
    pub pad_after: usize,
}

impl Default for WindowConfig {
    fn default() -> Self {
        WindowConfig {
            n_obs_steps: 2,
            horizon: 16,
            pad_after: 7,
        }
    }
}

impl WindowConfig {
    pub fn validate(&self) -> Result<()> {
        if self.n_obs_steps == 0 || self.horizon == 0 {
            return Err(DataError::Invalid(format!(
                "window: n_obs_steps ({}) and horizon ({}) must be at least 1",
                self.n_obs_steps, self.horizon
            )));
        }
        if self.n_obs_steps > self.horizon {
            return Err(DataError::Invalid(format!(
                "window: n_obs_steps ({}) cannot exceed horizon ({})",
                self.n_obs_steps, self.horizon
            )));
        }
        Ok(())
    }

    /// Frame indices of the observations of the window at `t` in an episode of `len`
    /// frames: `[n_obs_steps]`, oldest first, clamped into the episode.
    pub fn obs_frames(&self, t: usize, len: usize) -> Vec<usize> {
        let start = t as isize - (self.n_obs_steps as isize - 1);
        (0..self.n_obs_steps)
            .map(|k| clamp_frame(start + k as isize, len))
            .collect()
    }

    /// Frame indices of the actions of the window at `t`: `[horizon]`, clamped.
    pub fn action_frames(&self, t: usize, len: usize) -> Vec<usize> {
        let start = t as isize - (self.n_obs_steps as isize - 1);
        (0..self.horizon)
            .map(|k| clamp_frame(start + k as isize, len))
            .collect()
    }

    /// Number of window positions `t` in an episode of `len` frames (see the module docs).
    pub fn positions(&self, len: usize) -> usize {
        if len == 0 {
            return 0;
        }
        let last = len as isize - self.horizon as isize
            + self.pad_after as isize
            + self.n_obs_steps as isize
            - 1;
        if last < 0 {
            return 0;
        }
        (last.min(len as isize - 1) + 1) as usize
    }
}

fn clamp_frame(i: isize, len: usize) -> usize {
    i.clamp(0, len as isize - 1) as usize
}

/// One window: which source (dataset), which episode in it, which frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub struct WindowIndex {
    pub source: usize,
    pub demo: usize,
    pub t: usize,
}

/// Every window position of one or several datasets, visited in a seeded shuffled order
/// per epoch. The order of epoch `e` depends only on `(seed, e)`, so a resumed run sees
/// the same sequence as one that never stopped.
#[derive(Clone, Debug)]
pub struct WindowSampler {
    windows: Vec<WindowIndex>,
    seed: u64,
    /// Task-balanced sampling: the windows of each source, sample `i` drawn from source
    /// `i mod S` (the authors' `task_balanced` sampler, in a fixed interleave).
    by_source: Option<Vec<Vec<WindowIndex>>>,
}

impl WindowSampler {
    /// `episodes[source]` lists the lengths of that source's episodes (in demo order).
    pub fn new(config: &WindowConfig, episodes: &[Vec<usize>], seed: u64) -> Result<Self> {
        config.validate()?;
        let mut windows = Vec::new();
        for (source, lens) in episodes.iter().enumerate() {
            for (demo, &len) in lens.iter().enumerate() {
                for t in 0..config.positions(len) {
                    windows.push(WindowIndex { source, demo, t });
                }
            }
        }
        if windows.is_empty() {
            return Err(DataError::Invalid(
                "window sampler: the datasets hold no frames to sample".into(),
            ));
        }
        Ok(WindowSampler {
            windows,
            seed,
            by_source: None,
        })
    }

    /// The same windows, sampled task-balanced: sample `i` comes from source `i mod S`, each
    /// source's windows in their own shuffled epochs, so every source is drawn equally often
    /// whatever its number of frames.
    pub fn balanced(mut self) -> Result<Self> {
        let sources = self
            .windows
            .iter()
            .map(|w| w.source)
            .max()
            .map_or(0, |m| m + 1);
        let mut by: Vec<Vec<WindowIndex>> = vec![Vec::new(); sources];
        for w in &self.windows {
            by[w.source].push(*w);
        }
        if let Some(s) = by.iter().position(|v| v.is_empty()) {
            return Err(DataError::Invalid(format!(
                "window sampler: source {s} holds no frames to sample"
            )));
        }
        self.by_source = Some(by);
        Ok(self)
    }

    /// Windows per epoch.
    pub fn len(&self) -> usize {
        self.windows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.windows.is_empty()
    }

    /// All windows in the order of epoch `epoch`.
    pub fn epoch(&self, epoch: u64) -> Vec<WindowIndex> {
        let mut order = self.windows.clone();
        let mut rng =
            ChaCha8Rng::seed_from_u64(self.seed ^ epoch.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        order.shuffle(&mut rng);
        order
    }

    /// The `i`-th window of an endless stream of epochs (`i / len` is the epoch).
    /// Convenient for step-based training loops; computes the epoch's order each call, so
    /// iterate [`WindowSampler::epoch`] in hot loops.
    pub fn nth(&self, i: u64) -> WindowIndex {
        if let Some(by) = &self.by_source {
            let s = (i % by.len() as u64) as usize;
            let j = i / by.len() as u64;
            let mut order = by[s].clone();
            let n = order.len() as u64;
            let mut rng = ChaCha8Rng::seed_from_u64(
                self.seed
                    ^ (j / n).wrapping_mul(0x9E37_79B9_7F4A_7C15)
                    ^ (s as u64 + 1).wrapping_mul(0xD6E8_FEB8_6659_FD93),
            );
            order.shuffle(&mut rng);
            return order[(j % n) as usize];
        }
        let n = self.windows.len() as u64;
        self.epoch(i / n)[(i % n) as usize]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn balanced_sampling_draws_every_source_equally() {
        let c = WindowConfig::default();
        // Source 0 has 3 × more frames than source 1.
        let s = WindowSampler::new(&c, &[vec![60, 60, 60], vec![60]], 4).unwrap();
        let plain: usize = (0..4000).filter(|&i| s.nth(i).source == 1).count();
        assert!(
            (800..1200).contains(&plain),
            "uniform over windows: {plain} of 4000"
        );
        let b = WindowSampler::new(&c, &[vec![60, 60, 60], vec![60]], 4)
            .unwrap()
            .balanced()
            .unwrap();
        let ones: Vec<WindowIndex> = (0..4000)
            .map(|i| b.nth(i))
            .filter(|w| w.source == 1)
            .collect();
        assert_eq!(ones.len(), 2000);
        // each source's epochs still visit every one of its windows once
        let n = c.positions(60);
        let mut first: Vec<usize> = ones[..n].iter().map(|w| w.t).collect();
        first.sort();
        first.dedup();
        assert_eq!(first.len(), n);
        assert_eq!(b.nth(17), b.nth(17), "deterministic");
    }

    #[test]
    fn windows_pad_by_repeating_edge_frames() {
        let c = WindowConfig::default();
        // First frame: the observation before it repeats frame 0, actions start at "-1".
        assert_eq!(c.obs_frames(0, 20), vec![0, 0]);
        assert_eq!(c.action_frames(0, 20)[..3], [0, 0, 1]);
        assert_eq!(c.action_frames(0, 20)[15], 14);
        // Middle: observations t-1, t; actions t-1 .. t+14.
        assert_eq!(c.obs_frames(5, 20), vec![4, 5]);
        assert_eq!(c.action_frames(5, 20), (4..20).collect::<Vec<_>>());
        // Near the end the last action repeats.
        let a = c.action_frames(12, 20);
        assert_eq!(a[..8], [11, 12, 13, 14, 15, 16, 17, 18]);
        assert!(a[8..].iter().all(|&f| f == 19));
    }

    #[test]
    fn positions_follow_diffusion_policy() {
        let c = WindowConfig::default();
        // DP: starts from -1 to L-16+7, i.e. t from 0 to L-8.
        assert_eq!(c.positions(20), 13);
        // As in DP, an episode needs L - 16 + 7 >= -1 to give any window.
        assert_eq!(c.positions(9), 2);
        assert_eq!(c.positions(8), 1);
        assert_eq!(c.positions(7), 0);
        assert_eq!(c.positions(0), 0);
        let every = WindowConfig { pad_after: 14, ..c };
        assert_eq!(every.positions(20), 20);
    }

    #[test]
    fn sampler_is_seeded_per_epoch_and_covers_everything() {
        let c = WindowConfig::default();
        let s = WindowSampler::new(&c, &[vec![20, 9], vec![30]], 3).unwrap();
        assert_eq!(s.len(), 13 + 2 + 23);
        let e0 = s.epoch(0);
        assert_eq!(e0, s.epoch(0));
        assert_ne!(e0, s.epoch(1));
        let mut sorted = e0.clone();
        sorted.sort_by_key(|w| (w.source, w.demo, w.t));
        sorted.dedup();
        assert_eq!(sorted.len(), s.len());
        assert_eq!(s.nth(s.len() as u64 + 4), s.epoch(1)[4]);
        let other = WindowSampler::new(&c, &[vec![20, 9], vec![30]], 4).unwrap();
        assert_ne!(e0, other.epoch(0));
    }

    #[test]
    fn bad_configs_and_empty_data_are_errors() {
        let bad = WindowConfig {
            n_obs_steps: 3,
            horizon: 2,
            pad_after: 0,
        };
        assert!(bad.validate().is_err());
        assert!(WindowSampler::new(&WindowConfig::default(), &[vec![]], 0).is_err());
    }
}
