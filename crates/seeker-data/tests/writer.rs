//! Writing robomimic files and adding keys: h5py must read back exactly what we wrote, an
//! existing file keeps every other byte of data, and an unfinished write leaves nothing.

mod common;

use common::*;
use seeker_data::{Dataset, DatasetWriter, KeyTarget, KeyWriter, Normalizers, WriteOptions};

#[test]
fn written_files_read_back_identically_in_h5py() {
    let src = Dataset::open(fixture("valid_lzf.hdf5")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("copy.hdf5");
    let mut w =
        DatasetWriter::create(&out, src.env_args().unwrap(), WriteOptions::default()).unwrap();
    for demo in 0..src.demos().len() {
        let mut d = w.demo().unwrap();
        d.copy_from(&src, demo).unwrap();
        d.finish().unwrap();
    }
    // The writer numbers demos 0, 1, 2; the fixture's are 0, 2, 10. Rename via the check:
    // write the filter keys with the writer's names.
    w.filter_key("train", &["demo_0".into(), "demo_2".into()])
        .unwrap();
    assert!(!out.exists(), "nothing visible before finish");
    w.finish().unwrap();
    assert!(out.exists());

    // Rust reads its own file back bit-exactly...
    let back = Dataset::open(&out).unwrap();
    assert_eq!(back.demos().len(), 3);
    assert_eq!(back.total_attr(), Some(21));
    assert_eq!(back.env_name(), Some("Lift"));
    let img = back.array(2, "obs/agentview_image").unwrap();
    assert_eq!(
        img.chunk_shape(),
        Some(&[1, 24, 32, 3][..]),
        "one frame per chunk"
    );
    assert_eq!(img.compression(), "gzip(4)");
    let (want, _, _) = expected_bytes("demo_10", "obs/agentview_image");
    assert!(img.read_rows::<u8>(0, 9).unwrap() == want);

    // ...and so does h5py: lay out the expected arrays under the writer's demo names.
    let expected = dir.path().join("expected");
    for (new, (old, _)) in ["demo_0", "demo_1", "demo_2"].iter().zip(DEMOS) {
        let from = fixtures().join("expected").join(old);
        let to = expected.join(new);
        std::fs::create_dir_all(&to).unwrap();
        for e in std::fs::read_dir(from).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
    let out_txt = run_script("scripts/fixtures/check_h5.py", &[&out, &expected]);
    assert!(out_txt.starts_with("ok 33 arrays"), "{out_txt}");
}

#[test]
fn writer_rejects_inconsistent_demos() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bad.hdf5");
    let mut w = DatasetWriter::create(
        &out,
        &serde_json::json!({"env_name": "Lift"}),
        WriteOptions::default(),
    )
    .unwrap();
    let mut d = w.demo().unwrap();
    d.write("actions", &[3, 7], &[0.0f64; 21]).unwrap();
    let err = d
        .write("obs/robot0_eef_pos", &[2, 3], &[0.0f64; 6])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(
            "data/demo_0/obs/robot0_eef_pos: has 2 frames but earlier keys of this demo have 3"
        ),
        "{err}"
    );
    let err = d
        .write("obs/agentview_image", &[3, 2, 2, 3], &[0.0f32; 36])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("expected an image uint8 [T, H, W, 3]"),
        "{err}"
    );
    let mut nan = [0.0f64; 21];
    nan[10] = f64::NAN;
    let err = d.write("states", &[3, 7], &nan).unwrap_err().to_string();
    assert!(
        err.contains("non-finite value at frame 1 (element 3)"),
        "{err}"
    );
    d.finish().unwrap();
    drop(w);
    assert!(!out.exists(), "an unfinished writer leaves no file");
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        0,
        "and no temporary file"
    );
}

/// The `[T, 4]` box we add per demo: frame index and demo length, easy to check.
fn boxes(len: usize, demo: usize) -> Vec<f32> {
    (0..len)
        .flat_map(|t| [t as f32, demo as f32, len as f32, 0.5])
        .collect()
}

fn write_boxes_npy(dir: &std::path::Path) {
    // The expected new key, as .npy for check_h5.py (float32 little-endian, C order).
    for (demo, (name, len)) in DEMOS.iter().enumerate() {
        let d = dir.join(name);
        std::fs::create_dir_all(&d).unwrap();
        let header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({len}, 4), }}");
        let mut h = header.into_bytes();
        while (10 + h.len() + 1) % 64 != 0 {
            h.push(b' ');
        }
        h.push(b'\n');
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend_from_slice(&(h.len() as u16).to_le_bytes());
        bytes.extend_from_slice(&h);
        for v in boxes(*len, demo) {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        std::fs::write(d.join("obs__seeker_box.npy"), bytes).unwrap();
    }
}

#[test]
fn keys_added_in_place_leave_everything_else_untouched() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("data.hdf5");
    std::fs::copy(fixture("valid_gzip_auto.hdf5"), &path).unwrap();
    let ds = Dataset::open(&path).unwrap();
    let mut kw = KeyWriter::new(&ds, KeyTarget::InPlace, false, WriteOptions::default()).unwrap();
    for (demo, info) in ds.demos().iter().enumerate() {
        kw.write(
            demo,
            "obs/seeker_box",
            &[info.len, 4],
            &boxes(info.len, demo),
        )
        .unwrap();
    }
    let err = kw
        .write(0, "obs/seeker_box", &[7, 4], &boxes(7, 0))
        .unwrap_err()
        .to_string();
    assert!(err.contains("obs/seeker_box: already exists"), "{err}");
    let err = kw
        .write(1, "obs/x", &[7, 4], &boxes(7, 0))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("expected 5 frames (the demo's length)"),
        "{err}"
    );
    kw.commit().unwrap();
    drop(ds);

    // Old keys byte-identical (checked by h5py), new key present and right.
    let extra = dir.path().join("extra");
    write_boxes_npy(&extra);
    let old = run_script(
        "scripts/fixtures/check_h5.py",
        &[
            &path,
            &fixtures().join("expected"),
            std::path::Path::new("--attrs"),
            std::path::Path::new("--only-expected"),
        ],
    );
    assert!(old.starts_with("ok 33 arrays"), "{old}");
    let new = run_script(
        "scripts/fixtures/check_h5.py",
        &[&path, &extra, std::path::Path::new("--only-expected")],
    );
    assert!(new.starts_with("ok 3 arrays"), "{new}");
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        2,
        "no temporary files left"
    );
}

#[test]
fn sidecar_has_the_demo_structure_and_an_abandoned_write_changes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("data.hdf5");
    std::fs::copy(fixture("valid_gzip_auto.hdf5"), &path).unwrap();
    let before = std::fs::read(&path).unwrap();
    let ds = Dataset::open(&path).unwrap();

    // Abandoned in place: the source stays byte-identical, no temp file remains.
    {
        let mut kw =
            KeyWriter::new(&ds, KeyTarget::InPlace, false, WriteOptions::default()).unwrap();
        kw.write(0, "obs/seeker_box", &[7, 4], &boxes(7, 0))
            .unwrap();
    }
    assert!(std::fs::read(&path).unwrap() == before);
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);

    let side = dir.path().join("rois.hdf5");
    let mut kw = KeyWriter::new(
        &ds,
        KeyTarget::Sidecar(side.clone()),
        false,
        WriteOptions::default(),
    )
    .unwrap();
    for (demo, info) in ds.demos().iter().enumerate() {
        kw.write(
            demo,
            "obs/seeker_box",
            &[info.len, 4],
            &boxes(info.len, demo),
        )
        .unwrap();
    }
    kw.commit().unwrap();
    assert!(
        std::fs::read(&path).unwrap() == before,
        "the source is never touched"
    );
    let extra = dir.path().join("extra");
    write_boxes_npy(&extra);
    // Exactly the new key per demo, nothing else.
    let out = run_script("scripts/fixtures/check_h5.py", &[&side, &extra]);
    assert!(out.starts_with("ok 3 arrays"), "{out}");
    // Given where a dataset belongs, the sidecar is refused in one line naming the attribute
    // that marks it and the dataset to give instead.
    let src = path.canonicalize().unwrap().display().to_string();
    let err = Dataset::open(&side).unwrap_err().to_string();
    assert!(
        err.contains("data.attrs[seeker_source]") && err.contains(&format!("a sidecar of {src}")),
        "{err}"
    );
    assert_eq!(err.lines().count(), 1, "{err}");
    assert_eq!(Dataset::sidecar_source(&path), None);
    // Opened without being told which it is, each is read as what it is: the sidecar with
    // its one key and no problems, the dataset with its actions.
    let (any_side, problems) = Dataset::open_any_lenient(&side).unwrap();
    assert!(problems.is_empty(), "{problems:?}");
    assert!(any_side.has(0, "obs/seeker_box") && !any_side.has(0, "actions"));
    let (any_ds, problems) = Dataset::open_any_lenient(&path).unwrap();
    assert!(problems.is_empty(), "{problems:?}");
    assert!(any_ds.has(0, "actions"));
    // `seeker inspect` reports it as the sidecar it is: valid, its one key, every demo's length.
    let report = seeker_data::inspect(&side).unwrap();
    assert!(report.is_valid(), "{:?}", report.problems);
    assert_eq!(report.sidecar_of.as_deref(), Some(src.as_str()));
    assert_eq!(report.format, "seeker sidecar");
    let keys: Vec<&str> = report.keys.iter().map(|k| k.key.as_str()).collect();
    assert_eq!(keys, ["obs/seeker_box"]);
    assert_eq!(report.frames_total, ds.total_frames());
}

#[test]
fn normalizers_fit_over_all_demos() {
    let ds = Dataset::open(fixture("valid_gzip_auto.hdf5")).unwrap();
    let n = Normalizers::fit(std::slice::from_ref(&ds), &["actions", "obs/object"]).unwrap();
    let a = n.get("actions").unwrap();
    // Expected min/max from the .npy files.
    let mut lo = [f32::INFINITY; 7];
    let mut hi = [f32::NEG_INFINITY; 7];
    for (name, _) in DEMOS {
        let (bytes, _, descr) = expected_bytes(name, "actions");
        assert_eq!(descr, "<f8");
        for (i, b) in bytes.chunks_exact(8).enumerate() {
            let v = f64::from_le_bytes(b.try_into().unwrap()) as f32;
            lo[i % 7] = lo[i % 7].min(v);
            hi[i % 7] = hi[i % 7].max(v);
        }
    }
    assert_eq!(a.min, lo);
    assert_eq!(a.max, hi);
    let mut x = hi.to_vec();
    a.normalize(&mut x);
    assert!(x.iter().all(|v| (v - 1.0).abs() < 1e-6));
    assert!(n.get("obs/nope").is_err());
}
