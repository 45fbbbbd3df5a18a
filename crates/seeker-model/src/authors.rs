//! The authors' released checkpoint (`seeker_mimicgen_v1.0.pth`, github zheyu-zhuang/seeker,
//! MIT) as a Seeker checkpoint of ours: its coarse stage of one view becomes our readout with
//! the authors' settings ([`crate::config::TrainConfig::authors`]), its normaliser our
//! normalisers, so that `seeker extract` gives the ROIs their model gives.
//!
//! Their layout, per view and stage (`view_branches.<view>.<coarse|fine>.`), in PyTorch's
//! `[out, in]` weights, with our field in brackets:
//!
//! ```text
//! to_k, to_v                                     Linear(D_in, D)        [key, value]
//! query_composer.task_proj.{0,2}                 Linear(E, 2D), Linear(2D, D)   [task_hidden, task]
//! query_composer.proprio_film.{0,2}              Linear(S, 2D), Linear(2D, 2D)  [film_state]
//! refiner.norm_q, refiner.query_proj             LayerNorm(D), Linear(D, D)     [norm_query, query]
//! refiner.intent_proj                            Linear(D/H, D/H)               [gate]
//! refiner.norm_dh, refiner.film.{0,2}            LayerNorm(D/H), Linear(D/H, 4D/H), Linear(4D/H, 2D)
//!                                                                        [norm_context, film_context]
//! normalizer.by_robot.<id>.params_dict.<field>.{scale, offset, input_stats.{min, max, mean, std}}
//! ```
//! The file is read by burn's `pytorch-reader`, which parses the pickle and never executes
//! it. Every key of the stage is checked by name and shape before anything loads; a missing,
//! extra or misshapen key is refused in one line that names it.

use std::path::Path;

use burn::prelude::*;
use burn::store::pytorch_reader::PytorchReader;
use burn::store::ModuleSnapshot;
use burn::store::PytorchStore;
use seeker_data::normalize::MinMaxNormalizer;
use seeker_data::Normalizers;

use crate::config::TrainConfig;
use crate::error::{Result, SeekerError};
use crate::proprio::{EEF_POS, GRIPPER};
use crate::readout::{Readout, ReadoutConfig};

/// Our module path → their stage-relative prefix.
const MAP: [(&str, &str); 12] = [
    ("key.", "to_k."),
    ("value.", "to_v."),
    ("task_hidden.", "query_composer.task_proj.0."),
    ("task.", "query_composer.task_proj.2."),
    ("film_state.hidden.", "query_composer.proprio_film.0."),
    ("film_state.out.", "query_composer.proprio_film.2."),
    ("norm_query.", "refiner.norm_q."),
    ("query.", "refiner.query_proj."),
    ("gate.", "refiner.intent_proj."),
    ("norm_context.", "refiner.norm_dh."),
    ("film_context.hidden.", "refiner.film.0."),
    ("film_context.out.", "refiner.film.2."),
];

/// The widths an authors' stage was built with, read off its tensors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StageDims {
    pub token_dim: usize,
    pub dim: usize,
    pub heads: usize,
    pub task_dim: usize,
    /// The composer's proprioception: eef position 3, opening 1, embodiment one-hot.
    pub state_dim: usize,
}

impl StageDims {
    /// Their stage's tensors and PyTorch shapes, relative to the stage prefix.
    pub fn expected(&self) -> Vec<(String, Vec<usize>)> {
        let (d, dh, e, s, i) = (
            self.dim,
            self.dim / self.heads,
            self.task_dim,
            self.state_dim,
            self.token_dim,
        );
        let lin = |name: &str, o: usize, i: usize| {
            [
                (format!("{name}.weight"), vec![o, i]),
                (format!("{name}.bias"), vec![o]),
            ]
        };
        let norm = |name: &str, n: usize| {
            [
                (format!("{name}.weight"), vec![n]),
                (format!("{name}.bias"), vec![n]),
            ]
        };
        let mut out = Vec::new();
        out.extend(lin("to_k", d, i));
        out.extend(lin("to_v", d, i));
        out.extend(lin("query_composer.task_proj.0", 2 * d, e));
        out.extend(lin("query_composer.task_proj.2", d, 2 * d));
        out.extend(lin("query_composer.proprio_film.0", 2 * d, s));
        out.extend(lin("query_composer.proprio_film.2", 2 * d, 2 * d));
        out.extend(norm("refiner.norm_q", d));
        out.extend(lin("refiner.query_proj", d, d));
        out.extend(lin("refiner.intent_proj", dh, dh));
        out.extend(norm("refiner.norm_dh", dh));
        out.extend(lin("refiner.film.0", 4 * dh, dh));
        out.extend(lin("refiner.film.2", 2 * d, 4 * dh));
        out
    }
}

/// A released checkpoint, opened: its tensors' names and shapes (bytes are read on demand).
pub struct AuthorsCheckpoint {
    path: std::path::PathBuf,
    reader: PytorchReader,
    /// The wrapper prefix their loader strips (`module.`, `seeker.`, …), if every key has it.
    prefix: String,
    /// The top-level key the weights sit under (`state_dict`, `model`, …), if any.
    top: Option<&'static str>,
}

impl AuthorsCheckpoint {
    /// Opens a `.pth` (any `torch.save` container); a `state_dict`/`model` wrapper and the
    /// prefixes their loader accepts are seen through.
    pub fn open(path: &Path) -> Result<Self> {
        let (reader, top) = crate::pth::open_wrapped(path)?;
        let keys = reader.keys();
        let prefix = [
            "module.",
            "seeker.",
            "obs_encoder.seeker.",
            "policy.obs_encoder.seeker.",
        ]
        .into_iter()
        .find(|p| !keys.is_empty() && keys.iter().all(|k| k.starts_with(p)))
        .unwrap_or("")
        .to_string();
        Ok(AuthorsCheckpoint {
            path: path.to_path_buf(),
            reader,
            prefix,
            top,
        })
    }

    fn shape(&self, key: &str) -> Option<Vec<usize>> {
        self.reader
            .get(&format!("{}{key}", self.prefix))
            .map(|t| t.shape().to_vec())
    }

    /// The views the checkpoint has (`view_branches.<view>.…`).
    pub fn views(&self) -> Vec<String> {
        let mut v: Vec<String> = self
            .reader
            .keys()
            .iter()
            .filter_map(|k| {
                k.strip_prefix(&self.prefix)?
                    .strip_prefix("view_branches.")?
                    .split('.')
                    .next()
                    .map(str::to_string)
            })
            .collect();
        v.sort();
        v.dedup();
        v
    }

    fn stage_prefix(view: &str) -> String {
        format!("view_branches.{view}.coarse.")
    }

    /// The widths of `view`'s coarse stage, read off `to_k`, `task_proj.0`, `proprio_film.0`
    /// and `norm_dh`; then every key of the stage checked by name and shape.
    pub fn dims(&self, view: &str) -> Result<StageDims> {
        let p = Self::stage_prefix(view);
        let need = |k: &str| -> Result<Vec<usize>> {
            self.shape(&format!("{p}{k}")).ok_or_else(|| {
                SeekerError::file(
                    &self.path,
                    format!(
                        "missing key `{}{p}{k}` (views here: {})",
                        self.prefix,
                        self.views().join(", ")
                    ),
                )
            })
        };
        let k = need("to_k.weight")?;
        let t = need("query_composer.task_proj.0.weight")?;
        let s = need("query_composer.proprio_film.0.weight")?;
        let dh = need("refiner.norm_dh.weight")?;
        let bad = |what: &str| SeekerError::file(&self.path, format!("{p}{what}"));
        if k.len() != 2 || t.len() != 2 || s.len() != 2 || dh.len() != 1 || dh[0] == 0 {
            return Err(bad(
                "to_k / task_proj.0 / proprio_film.0 / norm_dh: not 2-D weights and a 1-D norm",
            ));
        }
        if k[0] % dh[0] != 0 {
            return Err(bad(&format!(
                "refiner.norm_dh.weight: width {} does not divide D = {}",
                dh[0], k[0]
            )));
        }
        let dims = StageDims {
            token_dim: k[1],
            dim: k[0],
            heads: k[0] / dh[0],
            task_dim: t[1],
            state_dim: s[1],
        };
        self.check(view, &dims)?;
        Ok(dims)
    }

    fn check(&self, view: &str, dims: &StageDims) -> Result<()> {
        let p = Self::stage_prefix(view);
        let expected = dims.expected();
        for (k, shape) in &expected {
            match self.shape(&format!("{p}{k}")) {
                None => {
                    return Err(SeekerError::file(
                        &self.path,
                        format!(
                            "missing key `{}{p}{k}` (expected shape {shape:?})",
                            self.prefix
                        ),
                    ))
                }
                Some(found) if &found != shape => {
                    return Err(SeekerError::file(
                        &self.path,
                        format!(
                            "key `{}{p}{k}` has shape {found:?}, expected {shape:?}",
                            self.prefix
                        ),
                    ))
                }
                Some(_) => {}
            }
        }
        let known: std::collections::BTreeSet<String> = expected
            .iter()
            .map(|(k, _)| format!("{}{p}{k}", self.prefix))
            .collect();
        let stage = format!("{}{p}", self.prefix);
        if let Some(extra) = self
            .reader
            .keys()
            .into_iter()
            .find(|k| k.starts_with(&stage) && !known.contains(k))
        {
            return Err(SeekerError::file(
                &self.path,
                format!(
                    "unexpected key `{extra}` in the stage: not part of the authors' Seeker v1.0"
                ),
            ));
        }
        Ok(())
    }

    /// The readout config of `view`'s coarse stage on a `grid`: the authors' model
    /// ([`TrainConfig::authors`]) at the file's widths, the context FiLM hidden 4·D/H.
    pub fn readout_config(&self, view: &str, grid: (usize, usize)) -> Result<ReadoutConfig> {
        let d = self.dims(view)?;
        let cfg = TrainConfig::authors();
        let m = &cfg.model;
        Ok(
            ReadoutConfig::new(d.token_dim, grid.0, grid.1, d.state_dim, d.task_dim)
                .with_dim(d.dim)
                .with_heads(d.heads)
                .with_steps(m.steps)
                .with_position_embedding(false)
                .with_attention(m.attention)
                .with_entmax_alpha(m.entmax_alpha)
                .with_gating(m.gating)
                .with_context(m.context)
                .with_composer(m.composer),
        )
    }

    /// `view`'s coarse stage as our readout, every tensor loaded (PyTorch's `[out, in]`
    /// transposed to burn's by the store's adapter).
    pub fn readout(&self, view: &str, grid: (usize, usize), device: &Device) -> Result<Readout> {
        let cfg = self.readout_config(view, grid)?;
        let mut readout = cfg.init(device);
        let stage = format!("{}{}", self.prefix, Self::stage_prefix(view));
        // The remapping renames the stage's tensors to our paths; the rest of the file (the fine
        // stage, other views, the normaliser) stays unused.
        let mut store = PytorchStore::from_file(&self.path).allow_partial(false);
        if let Some(top) = self.top {
            store = store.with_top_level_key(top);
        }
        for (ours, theirs) in MAP {
            store = store.with_key_remapping(
                format!("^{}{}", regex_escape(&stage), regex_escape(theirs)),
                ours,
            );
        }
        let result = readout.load_from(&mut store).map_err(|e| {
            SeekerError::file(
                &self.path,
                format!("loading {stage}*: {e}").replace('\n', " "),
            )
        })?;
        if let Some((k, _)) = result.missing.first() {
            return Err(SeekerError::file(
                &self.path,
                format!("no tensor for our `{k}` under {stage}"),
            ));
        }
        if let Some(e) = result.errors.first() {
            return Err(SeekerError::file(
                &self.path,
                format!("{e:?}").replace('\n', " "),
            ));
        }
        let expected = self.dims(view)?.expected().len();
        if result.applied.len() != expected {
            return Err(SeekerError::file(
                &self.path,
                format!(
                    "{} of our readout's {expected} tensors were loaded from {stage}*",
                    result.applied.len()
                ),
            ));
        }
        Ok(readout)
    }

    /// One tensor as f32.
    pub fn tensor(&self, key: &str) -> Result<Vec<f32>> {
        let full = format!("{}{key}", self.prefix);
        let t = self
            .reader
            .get(&full)
            .ok_or_else(|| SeekerError::file(&self.path, format!("missing key `{full}`")))?;
        crate::pth::to_f32(&self.path, t)
    }

    /// The fields of robot `robot`'s normaliser (`normalizer.by_robot.<robot>.params_dict.*`).
    pub fn normalizer_fields(&self, robot: usize) -> Vec<String> {
        let p = format!("{}normalizer.by_robot.{robot}.params_dict.", self.prefix);
        let mut v: Vec<String> = self
            .reader
            .keys()
            .iter()
            .filter_map(|k| {
                k.strip_prefix(&p)?
                    .split_once(".input_stats.min")
                    .map(|(f, _)| f.to_string())
            })
            .collect();
        v.sort();
        v
    }

    /// The min–max normaliser of the field whose name contains `part` (their encoder finds
    /// its keys the same way), for robot `robot`.
    pub fn normalizer(&self, robot: usize, part: &str) -> Result<MinMaxNormalizer> {
        let fields = self.normalizer_fields(robot);
        let field = fields.iter().find(|f| f.contains(part)).ok_or_else(|| {
            SeekerError::file(
                &self.path,
                format!(
                    "no normaliser field containing `{part}` for robot {robot} (fields: {})",
                    fields.join(", ")
                ),
            )
        })?;
        let p = format!("normalizer.by_robot.{robot}.params_dict.{field}.input_stats.");
        let min = self.tensor(&format!("{p}min"))?;
        let max = self.tensor(&format!("{p}max"))?;
        MinMaxNormalizer::from_min_max(min, max)
            .map_err(|e| SeekerError::file(&self.path, format!("normaliser `{field}`: {e}")))
    }

    /// Our normalisers from theirs: eef position and fingers (what the query reads).
    pub fn normalizers(&self, robot: usize) -> Result<Normalizers> {
        let mut n = Normalizers::default();
        n.keys
            .insert(EEF_POS.into(), self.normalizer(robot, "eef_pos")?);
        n.keys
            .insert(GRIPPER.into(), self.normalizer(robot, "gripper")?);
        Ok(n)
    }

    /// A task embedding as their encoder feeds it: normalised by the `task_embedding`
    /// field, after a width check against the composer.
    pub fn task_embedding(&self, view: &str, robot: usize, raw: &[f32]) -> Result<Vec<f32>> {
        let d = self.dims(view)?;
        if raw.len() != d.task_dim {
            return Err(SeekerError::Invalid(format!(
                "task embedding of {} values; the checkpoint's composer reads {} (their CLIP ViT-B/32 text embedding)",
                raw.len(),
                d.task_dim
            )));
        }
        let mut v = raw.to_vec();
        self.normalizer(robot, "task_embedding")?.normalize(&mut v);
        Ok(v)
    }
}

fn regex_escape(s: &str) -> String {
    s.chars()
        .flat_map(|c| {
            if "\\.+*?()|[]{}^$".contains(c) {
                vec!['\\', c]
            } else {
                vec![c]
            }
        })
        .collect()
}

/// What [`import`] needs besides the `.pth`.
pub struct ImportSpec<'a> {
    pub view: &'a str,
    /// The authors' embodiment index of the robot (0 Franka/Panda, 1 Sawyer).
    pub robot: usize,
    /// The tokens the stage reads: their DINOv3 ViT-S+/16, as our backbone records it.
    pub tokens: crate::checkpoint::TokenInfo,
    /// Task string → the raw embedding it was trained with (their CLIP ViT-B/32 text
    /// embedding), each with the dataset `env_name` it belongs to, if known.
    pub tasks: Vec<(String, Option<String>, Vec<f32>)>,
}

/// Writes `view`'s coarse stage as step 0 of a Seeker run folder `run_dir` that
/// `seeker extract` reads: `readout.safetensors`, `meta.json` (the tokens, the tasks'
/// embeddings normalised as their encoder normalises them), `normalizers.json` and a
/// `config.toml` of [`TrainConfig::authors`] at the file's widths. Returns the checkpoint dir.
pub fn import(
    ckpt: &AuthorsCheckpoint,
    spec: &ImportSpec<'_>,
    run_dir: &Path,
) -> Result<std::path::PathBuf> {
    let dims = ckpt.dims(spec.view)?;
    let t = &spec.tokens;
    if t.dim != dims.token_dim {
        return Err(SeekerError::file(
            &ckpt.path,
            format!(
                "its stage reads {}-d tokens; {} gives {}-d tokens",
                dims.token_dim, t.backbone, t.dim
            ),
        ));
    }
    let device = Device::flex();
    let readout = ckpt.readout(spec.view, (t.grid[0], t.grid[1]), &device)?;
    let normalizers = ckpt.normalizers(spec.robot)?;
    let mut tasks = Vec::with_capacity(spec.tasks.len());
    for (task, env_name, raw) in &spec.tasks {
        tasks.push(crate::checkpoint::TaskEntry {
            task: task.clone(),
            env_name: env_name.clone(),
            embedding: ckpt
                .task_embedding(spec.view, spec.robot, raw)
                .map_err(|e| SeekerError::Invalid(format!("task `{task}`: {e}")))?,
        });
    }
    if tasks.is_empty() {
        return Err(SeekerError::Invalid(
            "no task embeddings: give the embeddings the checkpoint was trained with".into(),
        ));
    }
    let mut config = TrainConfig::authors();
    config.run_dir = run_dir.to_path_buf();
    config.model.dim = dims.dim;
    config.model.heads = dims.heads;
    let meta = crate::checkpoint::CheckpointMeta {
        format: crate::checkpoint::FORMAT,
        step: 0,
        tokens: t.clone(),
        state_dim: config.state_dim(),
        action_dim: crate::proprio::action_dim(config.model.actions),
        task_dim: dims.task_dim,
        tasks,
        first_view: None,
    };
    if meta.state_dim != dims.state_dim {
        return Err(SeekerError::file(
            &ckpt.path,
            format!(
                "its composer reads {} proprioception values; the authors' layout is 3 + 1 + 2 = {}",
                dims.state_dim, meta.state_dim
            ),
        ));
    }
    crate::checkpoint::write_readout(
        &crate::run::RunDir::new(run_dir),
        &meta,
        &config,
        &normalizers,
        &readout,
    )
}
