//! Reading robomimic files as h5py writes them: bit-exact on every storage layout, the
//! attributes, windows at episode edges, and one-line errors on bad files.

mod common;

use std::path::{Path, PathBuf};

use common::*;
use seeker_data::{Dataset, Dtype, ReadPath, WindowConfig, WindowReader};

/// Reads `key` rows `[t0, t1)` as raw bytes in whatever dtype it has.
fn read_bytes(ds: &Dataset, demo: usize, key: &str, t0: usize, t1: usize) -> Vec<u8> {
    let a = ds.array(demo, key).unwrap();
    match a.dtype() {
        Dtype::U8 => a.read_rows::<u8>(t0, t1).unwrap(),
        Dtype::U16 => bytemuck_vec(a.read_rows::<u16>(t0, t1).unwrap()),
        Dtype::I64 => bytemuck_vec(a.read_rows::<i64>(t0, t1).unwrap()),
        Dtype::F32 => bytemuck_vec(a.read_rows::<f32>(t0, t1).unwrap()),
        Dtype::F64 => bytemuck_vec(a.read_rows::<f64>(t0, t1).unwrap()),
        other => panic!("{key}: unexpected dtype {other}"),
    }
}

fn bytemuck_vec<T: Copy>(v: Vec<T>) -> Vec<u8> {
    let n = std::mem::size_of_val(v.as_slice());
    // SAFETY: plain numeric types, read as their bytes.
    unsafe { std::slice::from_raw_parts(v.as_ptr().cast::<u8>(), n).to_vec() }
}

const KEYS: &[&str] = &[
    "actions",
    "states",
    "rewards",
    "dones",
    "obs/agentview_image",
    "obs/robot0_eye_in_hand_image",
    "obs/agentview_depth",
    "obs/robot0_eef_pos",
    "obs/robot0_gripper_qpos",
    "obs/object",
    "next_obs/robot0_eef_pos",
];

#[test]
fn every_layout_reads_bit_exactly_for_every_range() {
    for layout in LAYOUTS {
        let ds = Dataset::open(fixture(&format!("valid_{layout}.hdf5"))).unwrap();
        let names: Vec<_> = ds
            .demos()
            .iter()
            .map(|d| (d.name.as_str(), d.len))
            .collect();
        assert_eq!(names, DEMOS, "{layout}: numeric demo order");
        for (demo, (name, len)) in DEMOS.iter().enumerate() {
            for key in KEYS {
                let (want, shape, _) = expected_bytes(name, key);
                assert_eq!(ds.array(demo, key).unwrap().shape(), &shape[..]);
                let row = want.len() / len;
                // Every sub-range, so chunk edges and partial chunks are all crossed.
                for t0 in 0..*len {
                    for t1 in t0 + 1..=*len {
                        let got = read_bytes(&ds, demo, key, t0, t1);
                        assert!(
                            got == want[t0 * row..t1 * row],
                            "{layout} {name} {key} frames {t0}..{t1} differ"
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn layouts_take_the_expected_read_path() {
    let path_of = |layout: &str| {
        let ds = Dataset::open(fixture(&format!("valid_{layout}.hdf5"))).unwrap();
        ds.array(2, "obs/agentview_image").unwrap().read_path()
    };
    assert_eq!(path_of("gzip_auto"), ReadPath::DirectChunks);
    assert_eq!(path_of("gzip_shuffle_frame"), ReadPath::DirectChunks);
    assert_eq!(path_of("gzip_split"), ReadPath::DirectChunks);
    assert_eq!(path_of("lzf"), ReadPath::DirectChunks);
    assert_eq!(path_of("chunked_odd"), ReadPath::DirectChunks);
    assert_eq!(path_of("contiguous"), ReadPath::DirectContiguous);
    assert_eq!(path_of("fletcher32"), ReadPath::Hdf5);
    assert_eq!(path_of("userblock_gzip"), ReadPath::DirectChunks);
    assert_eq!(path_of("userblock_contiguous"), ReadPath::DirectContiguous);
}

#[test]
fn attributes_and_filter_keys() {
    let ds = Dataset::open(fixture("valid_gzip_auto.hdf5")).unwrap();
    assert_eq!(ds.env_name(), Some("Lift"));
    assert_eq!(ds.env_args().unwrap()["env_kwargs"]["control_freq"], 20);
    assert_eq!(ds.total_attr(), Some(21));
    assert_eq!(ds.total_frames(), 21);
    assert_eq!(ds.filter_keys()["train"], vec!["demo_0", "demo_10"]);
    // Indices into the numeric demo order: demo_0 is 0, demo_10 is 2.
    assert_eq!(ds.filter("train").unwrap(), vec![0, 2]);
    assert_eq!(ds.filter("valid").unwrap(), vec![1]);
    let err = ds.filter("test").unwrap_err().to_string();
    assert!(
        err.contains("mask/test") && err.contains("train, valid"),
        "{err}"
    );
}

#[test]
fn reading_with_the_wrong_type_or_range_is_an_error() {
    let ds = Dataset::open(fixture("valid_gzip_auto.hdf5")).unwrap();
    let img = ds.array(0, "obs/agentview_image").unwrap();
    let err = img.read_rows::<f32>(0, 1).unwrap_err().to_string();
    assert!(
        err.contains("obs/agentview_image") && err.contains("expected dtype float32, found uint8"),
        "{err}"
    );
    let err = img.read_rows::<u8>(3, 8).unwrap_err().to_string();
    assert!(err.contains("frames 3..8 are outside 0..7"), "{err}");
    assert!(ds
        .array(0, "obs/nope")
        .unwrap_err()
        .to_string()
        .contains("data/demo_0/obs/nope: no such dataset"));
}

#[test]
fn windows_pad_at_episode_edges_with_the_right_frames() {
    let ds = Dataset::open(fixture("valid_gzip_split.hdf5")).unwrap();
    let reader = WindowReader::new(
        &ds,
        WindowConfig::default(),
        &["agentview_image"],
        &["robot0_eef_pos"],
    )
    .unwrap();
    let (img, _, _) = expected_bytes("demo_10", "obs/agentview_image");
    let (act, _, _) = expected_bytes("demo_10", "actions");
    let frame = img.len() / 9;
    let acts: Vec<f64> = act
        .chunks_exact(8)
        .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
        .collect();
    for t in [0usize, 1, 4, 8] {
        let w = reader.read(2, t).unwrap();
        let obs = WindowConfig::default().obs_frames(t, 9);
        let mut want = Vec::new();
        for &f in &obs {
            want.extend_from_slice(&img[f * frame..(f + 1) * frame]);
        }
        assert_eq!(w.images[0], want, "t={t}");
        assert_eq!(w.image_sizes[0], (24, 32));
        assert_eq!(w.actions.len(), 16 * 7);
        for (k, &f) in WindowConfig::default()
            .action_frames(t, 9)
            .iter()
            .enumerate()
        {
            for d in 0..7 {
                assert_eq!(w.actions[k * 7 + d], acts[f * 7 + d] as f32, "t={t} k={k}");
            }
        }
    }
    // At t = 0 both observation frames are frame 0.
    let w = reader.read(2, 0).unwrap();
    assert_eq!(w.images[0][..frame], w.images[0][frame..]);
    assert!(reader.read(2, 9).is_err());
}

#[test]
fn arrays_are_readable_from_several_threads_at_once() {
    let ds = Dataset::open(fixture("valid_gzip_auto.hdf5")).unwrap();
    let (want, _, _) = expected_bytes("demo_10", "obs/agentview_image");
    let a = ds.array(2, "obs/agentview_image").unwrap();
    std::thread::scope(|s| {
        for _ in 0..4 {
            let a = a.clone();
            let want = &want;
            s.spawn(move || {
                for _ in 0..20 {
                    assert!(a.read_rows::<u8>(0, 9).unwrap() == *want);
                }
            });
        }
    });
}

/// Opens a bad fixture and returns the one-line error.
fn open_err(name: &str) -> String {
    let path = fixture(name);
    let msg = Dataset::open(&path).unwrap_err().to_string();
    assert!(!msg.contains('\n'), "one line: {msg}");
    assert!(
        msg.contains(&path.display().to_string()),
        "names the file: {msg}"
    );
    msg
}

#[test]
fn bad_files_give_one_line_errors_naming_file_and_key() {
    assert!(open_err("bad_not_hdf5.hdf5").contains("not a readable HDF5 file"));
    assert!(open_err("bad_truncated.hdf5").contains("truncated"));
    assert!(open_err("bad_no_data_group.hdf5").contains("no `data` group"));
    assert!(open_err("bad_no_demos.hdf5").contains("no `demo_<i>` groups"));
    let m = open_err("bad_no_actions.hdf5");
    assert!(m.contains("data/demo_1/actions: missing"), "{m}");
    let m = open_err("bad_length_mismatch.hdf5");
    assert!(
        m.contains("data/demo_0/obs/robot0_eef_pos: has 3 frames but `actions` has 4"),
        "{m}"
    );
    let m = open_err("bad_bad_image.hdf5");
    assert!(m.contains("obs/agentview_image: expected an image uint8 [T, H, W, 3], found float32 [4, 24, 32, 3]"), "{m}");
    let m = open_err("bad_bad_image_channels.hdf5");
    assert!(m.contains("found uint8 [4, 24, 32, 4]"), "{m}");
    let m = open_err("bad_nan_actions.hdf5");
    assert!(
        m.contains("data/demo_1/actions: NaN at frame 3 (dimension 2)"),
        "{m}"
    );
    let missing = fixtures().join("does_not_exist.hdf5");
    let m = Dataset::open(&missing).unwrap_err().to_string();
    assert!(
        m.contains("does_not_exist.hdf5") && m.contains("No such file"),
        "{m}"
    );
}

#[test]
fn a_truncated_chunk_is_an_error_not_a_panic() {
    // Cut a valid file just after its metadata so chunk reads run past the end.
    let src = fixture("valid_gzip_shuffle_frame.hdf5");
    let dst = fixtures().join("cut_chunks.hdf5");
    let bytes = std::fs::read(&src).unwrap();
    let ds = Dataset::open(&src).unwrap();
    let a = ds.array(2, "obs/agentview_image").unwrap();
    assert_eq!(a.read_path(), ReadPath::DirectChunks);
    drop((a, ds));
    // Corrupt the image chunks instead of truncating (libhdf5 refuses truncated files at
    // open): overwrite the file's second half with garbage.
    let mut bad = bytes.clone();
    let half = bad.len() / 2;
    for b in &mut bad[half..] {
        *b = 0xAB;
    }
    std::fs::write(&dst, &bad).unwrap();
    match Dataset::open(&dst) {
        Err(e) => assert!(!e.to_string().contains('\n')),
        Ok(ds) => {
            let mut failures = 0;
            for demo in 0..ds.demos().len() {
                if let Ok(a) = ds.array(demo, "obs/agentview_image") {
                    if let Err(e) = a.read_rows::<u8>(0, a.len()) {
                        assert!(e.to_string().contains("cut_chunks.hdf5"), "{e}");
                        failures += 1;
                    }
                }
            }
            assert!(failures > 0, "damaged chunks must not decode silently");
        }
    }
}

/// A copy of the LZF fixture in a temporary folder, open for writing with the hdf5 crate.
fn writable_copy(dir: &Path) -> (PathBuf, hdf5::File) {
    let path = dir.join("copy.hdf5");
    std::fs::copy(fixture("valid_lzf.hdf5"), &path).unwrap();
    let file = hdf5::File::open_rw(&path).unwrap();
    (path, file)
}

#[test]
fn a_group_linked_into_itself_is_walked_once() {
    // A damaged file's link back to an ancestor group made key discovery recurse until memory
    // ran out (found by the hostile-input run on an h5py-written file).
    let dir = tempfile::tempdir().unwrap();
    let (path, file) = writable_copy(dir.path());
    let obs = file.group("data/demo_0/obs").unwrap();
    obs.link_hard("/data/demo_0", "loop").unwrap();
    drop((obs, file));
    let ds = Dataset::open(&path).unwrap();
    let keys: Vec<String> = ds
        .arrays(0)
        .unwrap()
        .iter()
        .map(|a| a.key().to_string())
        .collect();
    assert!(
        keys.iter().any(|k| k == "data/demo_0/obs/agentview_image"),
        "{keys:?}"
    );
    assert!(
        !keys.iter().any(|k| k.contains("/loop")),
        "the link back is not followed: {keys:?}"
    );
}

#[test]
fn chunks_larger_than_the_file_could_hold_are_refused_before_allocating() {
    // 1 x 8192 x 8192 x 3 bytes per chunk (201 MB), none stored, for a 7-frame array.
    let dir = tempfile::tempdir().unwrap();
    let (path, file) = writable_copy(dir.path());
    let obs = file.group("data/demo_0/obs").unwrap();
    obs.new_dataset::<u8>()
        .shape((7.., 24.., 32.., 3..))
        .chunk((1, 8192, 8192, 3))
        .create("frontview_image")
        .unwrap();
    drop((obs, file));
    let ds = Dataset::open(&path).unwrap();
    let e = ds.array(0, "obs/frontview_image").unwrap_err().to_string();
    assert!(
        e.contains("obs/frontview_image")
            && e.contains(
                "declares chunks of [1, 8192, 8192, 3] (201326592 bytes each) but stores 0 bytes"
            ),
        "{e}"
    );
    assert!(!e.contains('\n'));
    // Its honest neighbours still read.
    assert!(ds.array(0, "obs/agentview_image").is_ok());
}
