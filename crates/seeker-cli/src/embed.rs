//! `seeker embed`: patch tokens (and the class token) of a few images, as `.npz`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Args;
use seeker_data::image::Image;
use seeker_vision::preprocess::{fit_224, Fit};
use seeker_vision::{Backbone, BackboneKind};

#[derive(Args, Debug)]
pub struct EmbedArgs {
    /// dinov3-vits16 | dinov3-vits16plus (the authors') | dinov3-vitb16 | dinov2-vits14 | dinov2-vits14-reg | efficientnet-lite0
    #[arg(long)]
    pub backbone: String,
    /// Weights in the HuggingFace (ViTs) or lukemelas EfficientNet (CNN) safetensors layout.
    #[arg(long)]
    pub weights: PathBuf,
    /// An image (PNG or JPEG); repeat for a batch. 224x224 is used as it is; any other
    /// size is resized (shorter side to 224) and centre-cropped.
    #[arg(long = "image", required = true)]
    pub images: Vec<PathBuf>,
    /// Output .npz: `patches` float32 [B, Np, D] and, for the ViTs, `cls` [B, D].
    #[arg(long)]
    pub out: PathBuf,
    /// Threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

pub fn run(args: EmbedArgs) -> Result<ExitCode> {
    let kind: BackboneKind = args.backbone.parse()?;
    if let Some(t) = args.threads {
        seeker_vision::kernels::init_threads(t);
    }
    let mut batch = Vec::with_capacity(args.images.len());
    for path in &args.images {
        let img = Image::from_rgb_file(path)?;
        let (fitted, fit) = fit_224(&img, false)?;
        if fit == Fit::ResizeThenCrop {
            eprintln!(
                "{}: {}x{} resized (shorter side to 224) and centre-cropped to 224x224",
                path.display(),
                img.width(),
                img.height()
            );
        }
        batch.push(fitted);
    }
    let backbone =
        Backbone::load(kind, &args.weights).with_context(|| format!("loading {kind}"))?;
    let tokens = backbone.embed(&batch)?;
    let b = tokens.batch;
    let np = tokens.patches_per_image();
    let patch_shape = [b, np, tokens.dim];
    let cls_shape = [b, tokens.dim];
    let mut arrays: Vec<(&str, &[usize], &[f32])> =
        vec![("patches", &patch_shape, &tokens.patches)];
    if let Some(cls) = &tokens.cls {
        arrays.insert(0, ("cls", &cls_shape, cls));
    }
    seeker_vision::npz::write_npz(&args.out, &arrays)?;
    eprintln!(
        "{}: {b} image(s) -> patches [{b}, {np}, {}] on a {}x{} grid{} with {kind}",
        args.out.display(),
        tokens.dim,
        tokens.grid.0,
        tokens.grid.1,
        if tokens.cls.is_some() { " + cls" } else { "" }
    );
    Ok(ExitCode::SUCCESS)
}
