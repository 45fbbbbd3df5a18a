//! Parity with the upstream HuggingFace transformers models (PyTorch 2.15, eager
//! attention, float32) on seeded random weights: every token within 1e-3 (max abs).
//! Goldens come from `scripts/fixtures/make_vision_fixtures.py`; the weights are
//! rebuilt here from the manifest, never stored.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use seeker_data::image::Image;
use seeker_vision::npz::decode_npy;
use seeker_vision::preprocess::fit_224;
use seeker_vision::testing::Manifest;
use seeker_vision::vit::{convert_dinov3_official, dinov3_official_key, OfficialKey};
use seeker_vision::weights::{write_f32, Weights};
use seeker_vision::{Backbone, BackboneKind};

/// Max abs error allowed on every output value.
const TOL: f32 = 1e-3;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn golden(path: &Path) -> seeker_vision::npz::Array {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    decode_npy(&bytes, &path.display().to_string()).unwrap()
}

fn images() -> Vec<Image<u8>> {
    ["image_a.png", "image_b.png"]
        .iter()
        .map(|n| {
            let img = Image::from_rgb_file(fixtures().join(n)).unwrap();
            assert_eq!(img.shape(), (240, 240, 3));
            fit_224(&img, true).unwrap().0
        })
        .collect()
}

fn write_manifest_weights(model: &str, dir: &Path) -> PathBuf {
    let manifest = Manifest::read(&fixtures().join(model).join("manifest.json")).unwrap();
    assert_eq!(manifest.model, model);
    let path = dir.join(format!("{model}.safetensors"));
    write_f32(&path, &manifest.tensors()).unwrap();
    path
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "output sizes differ");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn check_backbone(kind: BackboneKind, weights: &Path) {
    let model = kind.name();
    let backbone = Backbone::load(kind, weights).unwrap();
    let cls = golden(&fixtures().join(model).join("cls.npy"));
    let patches = golden(&fixtures().join(model).join("patches.npy"));
    let (np, d) = (patches.shape[1], patches.shape[2]);
    let imgs = images();
    // batch 2
    let out = backbone.embed(&imgs).unwrap();
    assert_eq!(out.dim, d);
    assert_eq!(out.patches_per_image(), np);
    assert_eq!(out.grid, kind.grid());
    let err_p = max_abs_diff(&out.patches, &patches.data);
    let err_c = max_abs_diff(out.cls.as_ref().unwrap(), &cls.data);
    assert!(
        err_p < TOL && err_c < TOL,
        "{model} batch 2: patches err {err_p}, cls err {err_c}"
    );
    // batch 1 equals the first sample
    let one = backbone.embed(&imgs[..1]).unwrap();
    let err1 = max_abs_diff(&one.patches, &patches.data[..np * d]);
    assert!(err1 < TOL, "{model} batch 1: patches err {err1}");
    eprintln!("{model}: max abs err patches {err_p:.2e}, cls {err_c:.2e}, batch-1 {err1:.2e}");
}

#[test]
fn dinov3_vits16_matches_transformers() {
    let dir = tempfile::tempdir().unwrap();
    let w = write_manifest_weights("dinov3-vits16", dir.path());
    check_backbone(BackboneKind::Dinov3Vits16, &w);
}

#[test]
fn dinov3_vits16plus_matches_transformers_with_its_gated_mlp() {
    let dir = tempfile::tempdir().unwrap();
    let w = write_manifest_weights("dinov3-vits16plus", dir.path());
    check_backbone(BackboneKind::Dinov3Vits16Plus, &w);
}

#[test]
fn dinov3_vitb16_matches_transformers() {
    let dir = tempfile::tempdir().unwrap();
    let w = write_manifest_weights("dinov3-vitb16", dir.path());
    check_backbone(BackboneKind::Dinov3Vitb16, &w);
}

#[test]
fn dinov2_vits14_matches_transformers_with_bicubic_position_resampling() {
    let dir = tempfile::tempdir().unwrap();
    let w = write_manifest_weights("dinov2-vits14", dir.path());
    check_backbone(BackboneKind::Dinov2Vits14, &w);
}

#[test]
fn dinov2_vits14_registers_matches_transformers_with_antialiased_resampling() {
    let dir = tempfile::tempdir().unwrap();
    let w = write_manifest_weights("dinov2-vits14-reg", dir.path());
    check_backbone(BackboneKind::Dinov2Vits14Reg, &w);
}

/// The official checkpoint's names, built from the HF fixture weights the way
/// `facebookresearch/dinov3` stores them (fused qkv with a masked k bias).
fn to_official(
    hf: &BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    depth: usize,
    d: usize,
) -> BTreeMap<String, (Vec<usize>, Vec<f32>)> {
    let mut out = BTreeMap::new();
    let take = |k: &str| {
        hf.get(k)
            .unwrap_or_else(|| panic!("fixture lacks {k}"))
            .clone()
    };
    out.insert("cls_token".into(), take("embeddings.cls_token"));
    let (_, mask) = take("embeddings.mask_token");
    out.insert("mask_token".into(), (vec![1, d], mask));
    out.insert("storage_tokens".into(), take("embeddings.register_tokens"));
    out.insert(
        "patch_embed.proj.weight".into(),
        take("embeddings.patch_embeddings.weight"),
    );
    out.insert(
        "patch_embed.proj.bias".into(),
        take("embeddings.patch_embeddings.bias"),
    );
    out.insert("norm.weight".into(), take("norm.weight"));
    out.insert("norm.bias".into(), take("norm.bias"));
    out.insert("rope_embed.periods".into(), (vec![16], vec![1.0; 16]));
    for i in 0..depth {
        let l = format!("layer.{i}");
        let b = format!("blocks.{i}");
        let mut qkv_w = take(&format!("{l}.attention.q_proj.weight")).1;
        qkv_w.extend(take(&format!("{l}.attention.k_proj.weight")).1);
        qkv_w.extend(take(&format!("{l}.attention.v_proj.weight")).1);
        out.insert(format!("{b}.attn.qkv.weight"), (vec![3 * d, d], qkv_w));
        let mut qkv_b = take(&format!("{l}.attention.q_proj.bias")).1;
        qkv_b.extend(vec![0.37; d]); // masked out by bias_mask in the original; must be ignored
        qkv_b.extend(take(&format!("{l}.attention.v_proj.bias")).1);
        out.insert(format!("{b}.attn.qkv.bias"), (vec![3 * d], qkv_b));
        out.insert(
            format!("{b}.attn.qkv.bias_mask"),
            (vec![3 * d], vec![1.0; 3 * d]),
        );
        for (from, to) in [
            ("attn.proj.weight", "attention.o_proj.weight"),
            ("attn.proj.bias", "attention.o_proj.bias"),
            ("norm1.weight", "norm1.weight"),
            ("norm1.bias", "norm1.bias"),
            ("norm2.weight", "norm2.weight"),
            ("norm2.bias", "norm2.bias"),
            ("ls1.gamma", "layer_scale1.lambda1"),
            ("ls2.gamma", "layer_scale2.lambda1"),
        ] {
            out.insert(format!("{b}.{from}"), take(&format!("{l}.{to}")));
        }
        // The "+" models' SwiGLUFFN is w1 (gate), w2 (up), w3 (down); the others' Mlp fc1, fc2.
        let mlp: &[(&str, &str)] = if hf.contains_key(&format!("{l}.mlp.gate_proj.weight")) {
            &[
                ("mlp.w1.weight", "mlp.gate_proj.weight"),
                ("mlp.w1.bias", "mlp.gate_proj.bias"),
                ("mlp.w2.weight", "mlp.up_proj.weight"),
                ("mlp.w2.bias", "mlp.up_proj.bias"),
                ("mlp.w3.weight", "mlp.down_proj.weight"),
                ("mlp.w3.bias", "mlp.down_proj.bias"),
            ]
        } else {
            &[
                ("mlp.fc1.weight", "mlp.up_proj.weight"),
                ("mlp.fc1.bias", "mlp.up_proj.bias"),
                ("mlp.fc2.weight", "mlp.down_proj.weight"),
                ("mlp.fc2.bias", "mlp.down_proj.bias"),
            ]
        };
        for (from, to) in mlp {
            out.insert(format!("{b}.{from}"), take(&format!("{l}.{to}")));
        }
    }
    out
}

#[test]
fn dinov3_official_checkpoint_loads_through_the_key_mapping() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = Manifest::read(&fixtures().join("dinov3-vits16/manifest.json")).unwrap();
    let official = to_official(&manifest.tensors(), 12, 384);
    let official_path = dir.path().join("official.safetensors");
    write_f32(&official_path, &official).unwrap();
    let converted = convert_dinov3_official(&Weights::open(&official_path).unwrap()).unwrap();
    let hf_path = dir.path().join("hf.safetensors");
    write_f32(&hf_path, &converted).unwrap();
    check_backbone(BackboneKind::Dinov3Vits16, &hf_path);
}

#[test]
fn dinov3_vits16plus_official_checkpoint_loads_through_the_key_mapping() {
    // The layout of the authors' `.weights/dinov3_vits16plus.pth` (after convert_pth.py).
    let dir = tempfile::tempdir().unwrap();
    let manifest = Manifest::read(&fixtures().join("dinov3-vits16plus/manifest.json")).unwrap();
    let official = to_official(&manifest.tensors(), 12, 384);
    assert!(official.contains_key("blocks.0.mlp.w1.weight"));
    let official_path = dir.path().join("official.safetensors");
    write_f32(&official_path, &official).unwrap();
    let converted = convert_dinov3_official(&Weights::open(&official_path).unwrap()).unwrap();
    let hf_path = dir.path().join("hf.safetensors");
    write_f32(&hf_path, &converted).unwrap();
    check_backbone(BackboneKind::Dinov3Vits16Plus, &hf_path);
}

#[test]
fn dinov3_official_key_mapping_lists_every_key() {
    use OfficialKey::*;
    let r = |s: &str| Some(Rename(s.to_string()));
    let fixed = [
        ("cls_token", r("embeddings.cls_token")),
        ("mask_token", Some(Reshape("embeddings.mask_token".into()))),
        ("storage_tokens", r("embeddings.register_tokens")),
        (
            "patch_embed.proj.weight",
            r("embeddings.patch_embeddings.weight"),
        ),
        (
            "patch_embed.proj.bias",
            r("embeddings.patch_embeddings.bias"),
        ),
        ("norm.weight", r("norm.weight")),
        ("norm.bias", r("norm.bias")),
        ("rope_embed.periods", Some(Drop)),
    ];
    for (k, want) in &fixed {
        assert_eq!(&dinov3_official_key(k), want, "{k}");
    }
    let mut mapped = 0;
    for i in 0..12 {
        let b = format!("blocks.{i}");
        let l = format!("layer.{i}");
        let per_block = [
            ("norm1.weight", r(&format!("{l}.norm1.weight"))),
            ("norm1.bias", r(&format!("{l}.norm1.bias"))),
            (
                "attn.qkv.weight",
                Some(SplitQkv {
                    q: format!("{l}.attention.q_proj.weight"),
                    k: Some(format!("{l}.attention.k_proj.weight")),
                    v: format!("{l}.attention.v_proj.weight"),
                }),
            ),
            (
                "attn.qkv.bias",
                Some(SplitQkv {
                    q: format!("{l}.attention.q_proj.bias"),
                    k: None,
                    v: format!("{l}.attention.v_proj.bias"),
                }),
            ),
            ("attn.qkv.bias_mask", Some(Drop)),
            (
                "attn.proj.weight",
                r(&format!("{l}.attention.o_proj.weight")),
            ),
            ("attn.proj.bias", r(&format!("{l}.attention.o_proj.bias"))),
            ("ls1.gamma", r(&format!("{l}.layer_scale1.lambda1"))),
            ("norm2.weight", r(&format!("{l}.norm2.weight"))),
            ("norm2.bias", r(&format!("{l}.norm2.bias"))),
            ("mlp.fc1.weight", r(&format!("{l}.mlp.up_proj.weight"))),
            ("mlp.fc1.bias", r(&format!("{l}.mlp.up_proj.bias"))),
            ("mlp.fc2.weight", r(&format!("{l}.mlp.down_proj.weight"))),
            ("mlp.fc2.bias", r(&format!("{l}.mlp.down_proj.bias"))),
            ("ls2.gamma", r(&format!("{l}.layer_scale2.lambda1"))),
        ];
        for (tail, want) in per_block {
            assert_eq!(
                dinov3_official_key(&format!("{b}.{tail}")),
                want,
                "{b}.{tail}"
            );
            mapped += 1;
        }
    }
    assert_eq!(fixed.len() + mapped, 8 + 12 * 15);
    for unknown in [
        "head.weight",
        "blocks.0.attn.qkv.lora",
        "blocks.x.norm1.weight",
        "local_cls_norm.weight",
    ] {
        assert_eq!(dinov3_official_key(unknown), None, "{unknown}");
    }
}
