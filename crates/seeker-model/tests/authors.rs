//! The authors' released-checkpoint layout onto our readout: parity with a PyTorch stage
//! written from their public facts (`scripts/fixtures/make_authors_fixture.py`: seeded random
//! weights in their key layout, saved with torch.save, α-entmax from the `entmax` package),
//! and the refusals of a broken file.

use std::path::{Path, PathBuf};

use burn::prelude::*;
use seeker_model::authors::AuthorsCheckpoint;
use seeker_model::proprio::{ProprioKind, RawProprio};
use seeker_vision::npz::decode_npy;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/authors")
        .join(name)
}

fn npy(name: &str) -> (Vec<usize>, Vec<f32>) {
    let p = fixture(name);
    let a = decode_npy(&std::fs::read(&p).unwrap(), &p.display().to_string()).unwrap();
    (a.shape.clone(), a.data)
}

/// The head maps `[B·H·Np]` of a readout on tokens `[B, Np, 48]`, one task row `[16]` for
/// every sample and a zero state.
fn head_maps(r: &seeker_model::readout::Readout, tokens: Tensor<3>, task: &[f32]) -> Vec<f32> {
    let device = tokens.device();
    let b = tokens.dims()[0];
    r.forward(
        tokens,
        Tensor::<1>::from_floats(task.repeat(b).as_slice(), &device).reshape([b, 16]),
        Tensor::<2>::zeros([b, 6], &device),
        None,
    )
    .unwrap()
    .head_maps
    .into_data()
    .try_to_vec()
    .unwrap()
}

fn worst(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn the_released_layout_loads_and_matches_the_pytorch_stage() {
    let ckpt = AuthorsCheckpoint::open(&fixture("seeker_tiny.pth")).unwrap();
    assert_eq!(ckpt.views(), ["agentview"]);
    let dims = ckpt.dims("agentview").unwrap();
    assert_eq!(
        (dims.dim, dims.heads, dims.task_dim, dims.state_dim),
        (48, 6, 16, 6)
    );
    let device = Device::flex();
    let readout = ckpt.readout("agentview", (4, 4), &device).unwrap();
    let normalizers = ckpt.normalizers(0).unwrap();

    let (ts, tokens) = npy("tokens.npy");
    let (b, n, d) = (ts[0], ts[1], ts[2]);
    let (_, task) = npy("task.npy");
    let (_, eef) = npy("eef_pos.npy");
    let (_, fingers) = npy("fingers.npy");
    let raw = RawProprio {
        eef_pos: eef,
        eef_quat: [0.0, 0.0, 0.0, 1.0].repeat(b),
        fingers,
        one_hot: [1.0, 0.0],
    };
    let (state, _) = raw
        .states(&normalizers, ProprioKind::Authors, false)
        .unwrap();
    let task = ckpt.task_embedding("agentview", 0, &task).unwrap();
    let out = readout
        .forward(
            Tensor::<1>::from_floats(tokens.as_slice(), &device).reshape([b, n, d]),
            Tensor::<1>::from_floats(task.repeat(b).as_slice(), &device).reshape([b, 16]),
            Tensor::<1>::from_floats(state.as_slice(), &device).reshape([b, 6]),
            None,
        )
        .unwrap();
    let get = |t: Tensor<2>| t.into_data().try_to_vec::<f32>().unwrap();
    let maps: Vec<f32> = out.head_maps.into_data().try_to_vec().unwrap();
    let (_, want_maps) = npy("attn.npy");
    let (_, want_w) = npy("head_weights.npy");
    let (_, want_c) = npy("context.npy");
    let our_w = get(out.head_weights);
    let (em, ew, ec) = (
        worst(&maps, &want_maps),
        worst(&our_w, &want_w),
        worst(&get(out.context), &want_c),
    );
    eprintln!("authors' stage parity: maps {em:.2e}, head weights {ew:.2e}, context {ec:.2e}");
    // f32 on both sides; their entmax bisects 50 times, ours takes Newton steps to 1e-6
    // (seen: maps 4.8e-7, head weights 8.9e-8, context 6.3e-7).
    assert!(
        em < 1e-5 && ew < 1e-5 && ec < 1e-5,
        "maps {em}, weights {ew}, context {ec}"
    );
    // Their ROI (top-4 heads, nucleus, square box) from the same maps, at their top-p 0.8
    // and at 0.3 (on a 4 × 4 grid 0.8 takes the whole grid).
    let weights = our_w;
    for (file, top_p) in [("roi_cells.npy", 0.8f32), ("roi_cells_p03.npy", 0.3)] {
        let (_, want) = npy(file);
        let cfg = seeker_model::roi::RoiConfig {
            top_p,
            drop_heads: 2,
            shape: seeker_model::roi::BoxShape::Square,
        };
        for i in 0..b {
            let cells = seeker_model::roi::roi_cells(
                &maps[i * 6 * n..(i + 1) * 6 * n],
                &weights[i * 6..(i + 1) * 6],
                (4, 4),
                &cfg,
            )
            .unwrap();
            let w = &want[i * 4..i * 4 + 4];
            let theirs: Vec<bool> = (0..n)
                .map(|c| {
                    let (r, col) = ((c / 4) as f32, (c % 4) as f32);
                    r >= w[0] && r <= w[1] && col >= w[2] && col <= w[3]
                })
                .collect();
            assert_eq!(cells, theirs, "top-p {top_p}, row {i}: their box {w:?}");
        }
    }
    // The same exact zeros: α-entmax's support, not merely small values.
    let zeros_theirs = want_maps.iter().filter(|v| **v == 0.0).count();
    let agree = maps
        .iter()
        .zip(&want_maps)
        .filter(|(a, b)| (**a == 0.0) == (**b == 0.0))
        .count();
    assert!(zeros_theirs > 50, "the fixture has {zeros_theirs} zeros");
    assert!(
        agree + 2 >= maps.len(),
        "support differs on {} of {} entries",
        maps.len() - agree,
        maps.len()
    );
}

#[test]
fn a_wrapped_and_prefixed_checkpoint_loads_the_same_stage() {
    // {"state_dict": {"seeker.view_branches…": …}}, as a trainer's checkpoint holds it.
    let device = Device::flex();
    let plain = AuthorsCheckpoint::open(&fixture("seeker_tiny.pth")).unwrap();
    let wrapped = AuthorsCheckpoint::open(&fixture("wrapped.pth")).unwrap();
    assert_eq!(wrapped.views(), ["agentview"]);
    let run = |c: &AuthorsCheckpoint| -> Vec<f32> {
        let r = c.readout("agentview", (4, 4), &device).unwrap();
        head_maps(&r, Tensor::<3>::ones([1, 16, 48], &device), &[1.0; 16])
    };
    assert_eq!(run(&plain), run(&wrapped));
}

#[test]
fn a_broken_checkpoint_is_refused_naming_the_key() {
    let err = |name: &str| {
        let c = AuthorsCheckpoint::open(&fixture(name)).unwrap();
        c.readout("agentview", (4, 4), &Device::flex())
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default()
    };
    let e = err("bad_missing.pth");
    assert!(
        e.contains("missing key `view_branches.agentview.coarse.refiner.intent_proj.bias`"),
        "{e}"
    );
    let e = err("bad_shape.pth");
    assert!(
        e.contains("view_branches.agentview.coarse.to_v.weight") && e.contains("[48, 49]"),
        "{e}"
    );
    let e = err("bad_extra.pth");
    assert!(
        e.contains("unexpected key") && e.contains("extra_gate"),
        "{e}"
    );
    for e in [
        err("bad_missing.pth"),
        err("bad_shape.pth"),
        err("bad_extra.pth"),
    ] {
        assert!(!e.contains('\n'), "one line: {e}");
    }
    // Another view than the file has, and task embeddings of the wrong width.
    let c = AuthorsCheckpoint::open(&fixture("seeker_tiny.pth")).unwrap();
    let e = c.dims("eye_in_hand").unwrap_err().to_string();
    assert!(e.contains("views here: agentview"), "{e}");
    let e = c
        .task_embedding("agentview", 0, &[0.0; 512])
        .unwrap_err()
        .to_string();
    assert!(e.contains("512") && e.contains("16"), "{e}");
    // Not a PyTorch file at all.
    let e = AuthorsCheckpoint::open(&fixture("meta.json"))
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(
        e.contains("meta.json") && e.contains("not a readable PyTorch checkpoint"),
        "{e}"
    );
}

#[test]
fn an_imported_checkpoint_extracts_what_the_stage_computes() {
    use seeker_model::authors::{import, ImportSpec};
    use seeker_model::checkpoint::{Checkpoint, TokenInfo};
    let ckpt = AuthorsCheckpoint::open(&fixture("seeker_tiny.pth")).unwrap();
    let (_, task) = npy("task.npy");
    let dir = tempfile::tempdir().unwrap();
    let spec = ImportSpec {
        view: "agentview",
        robot: 0,
        tokens: TokenInfo {
            backbone: "dinov3-vits16plus".into(),
            weights_sha256: "0".repeat(64),
            camera: "agentview".into(),
            grid: [4, 4],
            dim: 48,
            stride_px: 56,
            frame_px: [240, 240],
        },
        tasks: vec![(
            "stack three".into(),
            Some("StackThree_D0".into()),
            task.clone(),
        )],
    };
    import(&ckpt, &spec, dir.path()).unwrap();
    let ours = Checkpoint::open(dir.path()).unwrap();
    assert_eq!(
        ours.config.model.attention,
        seeker_model::readout::AttentionKind::Entmax
    );
    let entry = ours.task(None, Some("StackThree_D0")).unwrap();
    assert_eq!(
        entry.embedding,
        ckpt.task_embedding("agentview", 0, &task).unwrap()
    );
    let device = Device::flex();
    let saved = ours.readout(&device).unwrap();
    let direct = ckpt.readout("agentview", (4, 4), &device).unwrap();
    let (ts, tokens) = npy("tokens.npy");
    let run = |r: &seeker_model::readout::Readout| -> Vec<f32> {
        let t = Tensor::<1>::from_floats(tokens.as_slice(), &device).reshape([ts[0], ts[1], ts[2]]);
        head_maps(r, t, &entry.embedding)
    };
    assert_eq!(
        run(&saved),
        run(&direct),
        "the saved readout is the imported one"
    );
    // Embeddings of the wrong width are refused before anything is written.
    let bad = ImportSpec {
        tasks: vec![("t".into(), None, vec![0.0; 512])],
        ..spec
    };
    let e = import(&ckpt, &bad, &dir.path().join("other"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("task `t`") && e.contains("512"), "{e}");
}
