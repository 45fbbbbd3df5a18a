//! `seeker import-authors`: the authors' released checkpoint (`seeker_mimicgen_v1.0.pth`) as
//! a Seeker run folder that `seeker extract` reads (`seeker_model::authors`).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::Args;
use seeker_model::authors::{import, AuthorsCheckpoint, ImportSpec};
use seeker_model::checkpoint::TokenInfo;
use seeker_vision::{Backbone, BackboneKind};

#[derive(Args, Debug)]
pub struct ImportArgs {
    /// Their checkpoint (`.weights/seeker_mimicgen_v1.0.pth` after their `seeker setup`);
    /// read without executing its pickle.
    #[arg(long)]
    pub pth: PathBuf,
    /// Their DINOv3 ViT-S+/16 weights as safetensors, in the HF or the official layout
    /// (convert the official `.pth` first); recorded so that `seeker extract` embeds frames
    /// with exactly these weights.
    #[arg(long)]
    pub weights: PathBuf,
    /// The task embeddings the checkpoint was trained with: a `.npz` with one float32 array
    /// per task string, named by the string (their CLIP ViT-B/32 text embeddings, 512-d).
    #[arg(long)]
    pub task_embeddings: PathBuf,
    /// The view branch to import (`view_branches.<view>`).
    #[arg(long, default_value = "agentview")]
    pub view: String,
    /// The dataset camera of that view.
    #[arg(long, default_value = "agentview")]
    pub camera: String,
    /// Their embodiment index of the robot (0 Franka/Panda, 1 Sawyer): which normaliser.
    #[arg(long, default_value_t = 0)]
    pub robot: usize,
    /// Side of the stored frames the 224 crop is taken from.
    #[arg(long, default_value_t = 240)]
    pub frame_px: usize,
    /// The run folder to write (its `checkpoint-000000`).
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: ImportArgs) -> Result<ExitCode> {
    let ckpt = AuthorsCheckpoint::open(&args.pth)?;
    let kind = BackboneKind::Dinov3Vits16Plus;
    let backbone = Backbone::load(kind, &args.weights).with_context(|| {
        format!(
            "{}: their backbone, dinov3-vits16plus",
            args.weights.display()
        )
    })?;
    let grid = kind.grid();
    let tasks = seeker_vision::npz::read_npz(&args.task_embeddings)?;
    if tasks.is_empty() {
        bail!(
            "{}: no arrays; expected one per task string",
            args.task_embeddings.display()
        );
    }
    let mut entries = Vec::with_capacity(tasks.len());
    for (name, array) in tasks {
        if array.shape.len() != 1 && !(array.shape.len() == 2 && array.shape[0] == 1) {
            bail!(
                "{}: `{name}` has shape {:?}, expected one embedding vector per task string",
                args.task_embeddings.display(),
                array.shape
            );
        }
        entries.push((name, None, array.data));
    }
    let spec = ImportSpec {
        view: &args.view,
        robot: args.robot,
        tokens: TokenInfo {
            backbone: kind.name().to_string(),
            weights_sha256: backbone.weights_sha256().to_string(),
            camera: args.camera.clone(),
            grid: [grid.0, grid.1],
            dim: kind.dim(),
            stride_px: kind.stride(),
            frame_px: [args.frame_px, args.frame_px],
        },
        tasks: entries,
    };
    let dir = import(&ckpt, &spec, &args.out)?;
    let d = ckpt.dims(&args.view)?;
    println!(
        "imported {} ({} view, coarse stage: D {}, {} heads, task {}-d) into {}",
        args.pth.display(),
        args.view,
        d.dim,
        d.heads,
        d.task_dim,
        dir.display()
    );
    println!(
        "ROIs: seeker extract --checkpoint {} --dataset F.hdf5 --weights {}",
        args.out.display(),
        args.weights.display()
    );
    Ok(ExitCode::SUCCESS)
}

#[derive(Args, Debug)]
pub struct ConvertArgs {
    /// A PyTorch checkpoint (`.pth`/`.pt`, any torch.save container), read without executing
    /// its pickle.
    #[arg(long)]
    pub pth: PathBuf,
    /// The safetensors file to write.
    #[arg(long)]
    pub out: PathBuf,
    /// The file is an official `facebookresearch/dinov3` ViT (e.g. `dinov3_vits16plus.pth`):
    /// write it in the HF layout the backbones load (fused qkv split, keys renamed).
    #[arg(long)]
    pub dinov3_official: bool,
}

/// `seeker convert-weights`: a `.pth` as safetensors, optionally mapped to the HF DINOv3 layout.
pub fn convert(args: ConvertArgs) -> Result<ExitCode> {
    let tensors = seeker_model::pth::read_all(&args.pth)?;
    let n = tensors.len();
    let out = if args.dinov3_official {
        let tmp = tempfile::NamedTempFile::new_in(
            args.out
                .parent()
                .filter(|p| !p.as_os_str().is_empty())
                .unwrap_or(std::path::Path::new(".")),
        )?;
        seeker_vision::weights::write_f32(tmp.path(), &tensors)?;
        seeker_vision::vit::convert_dinov3_official(&seeker_vision::weights::Weights::open(
            tmp.path(),
        )?)?
    } else {
        tensors
    };
    seeker_vision::weights::write_f32(&args.out, &out)?;
    println!(
        "{}: {n} tensors -> {} ({} tensors{})",
        args.pth.display(),
        args.out.display(),
        out.len(),
        if args.dinov3_official {
            ", HF DINOv3 layout"
        } else {
            ""
        }
    );
    Ok(ExitCode::SUCCESS)
}
