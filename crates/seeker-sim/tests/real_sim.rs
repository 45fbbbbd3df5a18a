//! With the real simulator (robosuite + MuJoCo, set up by scripts/setup.sh): collect a few
//! small demonstrations and check the ground truth written with them.

use seeker_data::Dataset;
use seeker_sim::camera::Camera;
use seeker_sim::collect::{collect, CollectConfig};
use seeker_sim::{ServerConfig, Stage, Task};

fn server() -> ServerConfig {
    let c = ServerConfig::default();
    assert!(
        c.python.exists(),
        "no Python with robosuite at {}: run scripts/setup.sh or set SEEKER_PYTHON",
        c.python.display()
    );
    c
}

fn rows(ds: &Dataset, demo: usize, key: &str) -> Vec<f32> {
    ds.array(demo, key).unwrap().read_all_f32().unwrap()
}

/// Collects and checks one task's demos.
fn check_task(task: Task, episodes: usize, depth: bool, dir: &std::path::Path) {
    let out = dir.join(format!("{}.hdf5", task.name()));
    let mut config = CollectConfig::new(task, episodes, out.clone());
    config.image_size = 64;
    // Depth at its own size, smaller than the colour image (as DP3's 84 beside 224).
    config.depth = depth.then_some(48);
    let report = collect(&config, &server(), &()).unwrap();
    assert_eq!(report.demos, episodes);
    assert!(
        !dir.join(format!("{}.hdf5.parts", task.name())).exists(),
        "parts merged and removed"
    );

    let ds = Dataset::open(&out).unwrap();
    assert_eq!(ds.demos().len(), episodes);
    assert_eq!(ds.env_name(), Some(task.name()));
    for demo in 0..episodes {
        let t = ds.demos()[demo].len;
        let img = ds.array(demo, "obs/agentview_image").unwrap();
        assert_eq!(img.shape(), &[t, 64, 64, 3]);
        let pixels = img.read_rows::<u8>(0, 1).unwrap();
        assert!(
            pixels.iter().any(|&p| p != pixels[0]),
            "a rendered picture, not a flat one"
        );

        // The arm's joints, and PerAct's keyframes from them: the grasp is one.
        let vel = ds.array(demo, "obs/robot0_joint_vel").unwrap();
        assert_eq!(vel.shape(), &[t, 7]);
        assert_eq!(
            ds.array(demo, "obs/robot0_joint_pos").unwrap().shape(),
            &[t, 7]
        );
        let keys = seeker_data::keyframe_rule::demo_keyframes(
            &ds,
            demo,
            &seeker_data::keyframe_rule::KeyframeRule::default(),
        )
        .unwrap();
        assert!(keys.iter().any(|k| k.reasons.gripper), "{keys:?}");
        assert!(keys.last().is_some_and(|k| k.t == t - 1), "{keys:?}");

        // Stages start at reach and change as the expert goes.
        let stage = rows(&ds, demo, "obs/stage");
        assert_eq!(stage[0], Stage::Reach as i64 as f32);
        assert!(
            stage.windows(2).filter(|w| w[0] != w[1]).count() >= 2,
            "{stage:?}"
        );
        assert!(stage.contains(&(Stage::Carry as i64 as f32)));

        let name = task.picked();
        let boxes = rows(&ds, demo, &format!("obs/agentview_bbox_{name}"));
        let visible = rows(&ds, demo, &format!("obs/agentview_bbox_{name}_visible"));
        let pos = rows(&ds, demo, &format!("obs/{name}_pos"));
        let k = rows(&ds, demo, "obs/agentview_intrinsics");
        let w = rows(&ds, demo, "obs/agentview_world_from_camera");
        let oracle = rows(&ds, demo, "obs/oracle_bbox_agentview");
        for i in 0..t {
            let b = &boxes[i * 4..i * 4 + 4];
            assert!(
                b[0] >= 0.0 && b[1] >= 0.0 && b[2] <= 64.0 && b[3] <= 64.0,
                "inside the image: {b:?}"
            );
            assert!(b[0] <= b[2] && b[1] <= b[3]);
            assert_eq!(visible[i], 1.0, "the picked object is in view of agentview");
            // The object's box holds its projected centre.
            let cam = Camera {
                k: std::array::from_fn(|j| k[i * 9 + j] as f64),
                world_from_camera: std::array::from_fn(|j| w[i * 16 + j] as f64),
                width: 64,
                height: 64,
            };
            let [u, v] = cam
                .project([
                    pos[i * 3] as f64,
                    pos[i * 3 + 1] as f64,
                    pos[i * 3 + 2] as f64,
                ])
                .unwrap();
            assert!(
                u >= b[0] as f64 && u <= b[2] as f64 && v >= b[1] as f64 && v <= b[3] as f64,
                "frame {i}: ({u}, {v}) outside {b:?}"
            );
            // The oracle holds the picked object's box at every stage.
            let o = &oracle[i * 4..i * 4 + 4];
            assert!(
                o[0] <= b[0] + 1e-3
                    && o[1] <= b[1] + 1e-3
                    && o[2] >= b[2] - 1e-3
                    && o[3] >= b[3] - 1e-3
            );
        }
        if depth {
            check_point_cloud(&ds, demo, task, &pos, &oracle);
        }
        // For a task with a target, the oracle grows to include the target once carrying.
        if let Some(target) = task.target() {
            let tb = rows(&ds, demo, &format!("obs/agentview_bbox_{target}"));
            let i = stage
                .iter()
                .rposition(|&s| s == Stage::Carry as i64 as f32)
                .unwrap();
            let o = &oracle[i * 4..i * 4 + 4];
            assert!(
                o[0] <= tb[i * 4] + 1e-3 && o[2] >= tb[i * 4 + 2] - 1e-3,
                "carry oracle holds the target"
            );
        }
    }
}

/// The first frame's cloud from both cameras' 48 px depth: the workspace crop cuts the table
/// away and keeps the picked cube's surface, and the oracle box's filter keeps the cubes.
fn check_point_cloud(ds: &Dataset, demo: usize, task: Task, pos: &[f32], oracle: &[f32]) {
    use seeker_data::image::BoxPx;
    use seeker_data::pointcloud::{frame_cloud, read_demo, BoxFilter, Padding, Workspace};
    let cams = ["agentview".to_string(), "robot0_eye_in_hand".to_string()];
    for cam in &cams {
        let t = ds.demos()[demo].len;
        let shape = ds
            .array(demo, &format!("obs/{cam}_depth"))
            .unwrap()
            .shape()
            .to_vec();
        assert_eq!(shape, [t, 48, 48, 1], "{cam}");
    }
    let depth = read_demo(ds, demo, &cams, false).unwrap();
    let ws = Workspace::cube_above_table(task.table_top_m(), 0.6, 0.005);
    let cube = [pos[0], pos[1], pos[2]];
    let dist = |p: &[f32]| {
        ((p[0] - cube[0]).powi(2) + (p[1] - cube[1]).powi(2) + (p[2] - cube[2]).powi(2)).sqrt()
    };
    let all = frame_cloud(&depth.views(0), &ws, None, 256, false, Padding::Zeros).unwrap();
    let real = &all.sample.points[..all.sample.real * 3];
    assert!(all.sample.real > 50, "{all:?}");
    assert!(
        real.chunks(3)
            .all(|p| p[2] >= task.table_top_m()[2] + 0.005),
        "the table is cut away"
    );
    let nearest = real.chunks(3).map(dist).fold(f32::INFINITY, f32::min);
    assert!(
        nearest < 0.03,
        "the cube's surface is in the cloud: {nearest} m away"
    );
    // The oracle box of frame 0 (the picked cube, at the reach stage) keeps cube points.
    let b = BoxPx::new(oracle[0], oracle[1], oracle[2], oracle[3]);
    let f = BoxFilter::new(depth.camera("agentview", 0).unwrap(), b, 64, 64).unwrap();
    let kept = frame_cloud(&depth.views(0), &ws, Some(&f), 256, false, Padding::Zeros).unwrap();
    assert!(kept.filtered > 0 && kept.filtered < all.cropped, "{kept:?}");
    let near = kept.sample.points[..kept.sample.real * 3]
        .chunks(3)
        .filter(|p| dist(p) < 0.05)
        .count();
    assert!(
        near * 10 >= kept.sample.real * 8,
        "{near} of {} kept points within 5 cm of the cube",
        kept.sample.real
    );
}

#[test]
fn collects_lift_and_stack_with_ground_truth() {
    let dir = tempfile::tempdir().unwrap();
    check_task(Task::Lift, 2, false, dir.path());
    check_task(Task::Stack, 1, true, dir.path());
    // Replaying the stored states gives the joints collection recorded.
    let path = dir.path().join("Lift.hdf5");
    let before = rows(&Dataset::open(&path).unwrap(), 1, "obs/robot0_joint_vel");
    let err = seeker_sim::collect::annotate_joints(&path, &server(), &(), false)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("already exists") && err.contains("--overwrite"),
        "{err}"
    );
    let report = seeker_sim::collect::annotate_joints(&path, &server(), &(), true).unwrap();
    assert_eq!(report.demos, 2);
    let after = rows(&Dataset::open(&path).unwrap(), 1, "obs/robot0_joint_vel");
    assert_eq!(before.len(), after.len());
    let worst = before
        .iter()
        .zip(&after)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-5, "{worst}");
}

#[test]
fn a_rerun_only_adds_the_missing_episodes_and_never_reorders() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("lift.hdf5");
    let mut config = CollectConfig::new(Task::Lift, 1, out.clone());
    config.image_size = 32;
    config.cameras = vec!["agentview".into()];
    config.seed = 1000;
    let first = collect(&config, &server(), &()).unwrap();
    assert_eq!((first.demos, first.already_there), (1, 0));
    let before = Dataset::open(&out)
        .unwrap()
        .array(0, "actions")
        .unwrap()
        .read_all_f32()
        .unwrap();
    // A second run from a lower seed appends; demo_0 stays the seed-1000 episode.
    config.episodes = 2;
    config.seed = 0;
    let second = collect(&config, &server(), &()).unwrap();
    assert_eq!((second.demos, second.already_there), (2, 1));
    let ds = Dataset::open(&out).unwrap();
    assert_eq!(ds.demos().len(), 2);
    assert_eq!(ds.demo_int_attr(0, "seed"), Some(1000));
    assert_eq!(ds.demo_int_attr(1, "seed"), Some(0));
    assert_eq!(
        ds.array(0, "actions").unwrap().read_all_f32().unwrap(),
        before,
        "the first demo is kept as it was"
    );
    drop(ds);
    // Asking for fewer than there are changes nothing.
    let bytes = std::fs::read(&out).unwrap();
    config.episodes = 1;
    let third = collect(&config, &server(), &()).unwrap();
    assert_eq!(third.demos, 2);
    assert!(
        std::fs::read(&out).unwrap() == bytes,
        "a complete file is not rewritten"
    );
    // Other settings are refused rather than mixed in.
    config.episodes = 3;
    config.image_size = 48;
    let err = collect(&config, &server(), &()).unwrap_err().to_string();
    assert!(
        err.contains("image_size = 32") && err.contains("48"),
        "{err}"
    );
}

/// MuJoCo's C code prints warnings on file descriptor 1; they must not reach the protocol.
#[test]
fn text_on_the_servers_stdout_does_not_break_the_protocol() {
    let mut config = server();
    config.extra_env = vec![("SEEKER_SIM_NOISE".into(), "1".into())];
    let mut client = seeker_sim::SimClient::spawn(&config).unwrap();
    for _ in 0..3 {
        let _: serde_json::Value = client.call(&seeker_sim::Request::Ping).unwrap();
    }
    client.close();
}

/// A server that crashes, and one that hangs, mid-episode: restarted, the episode retried and
/// counted, and the dataset still complete.
#[test]
fn server_faults_are_survived_and_counted() {
    for kind in ["crash", "hang"] {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("lift.hdf5");
        let flag = dir.path().join("fault-done");
        let mut server = server();
        server.extra_env = vec![(
            "SEEKER_SIM_FAULT".into(),
            format!("{kind}:10:{}", flag.display()),
        )];
        // The injected hang sleeps: no CPU time for 3 s ends it, while an honest command on a
        // loaded machine keeps its CPU clock running and keeps the default 60 s ceiling.
        server.stall = std::time::Duration::from_secs(3);
        let mut config = CollectConfig::new(Task::Lift, 1, out.clone());
        config.image_size = 32;
        config.cameras = vec!["agentview".into()];
        let report = collect(&config, &server, &()).unwrap();
        assert!(flag.exists(), "{kind}: the fault happened");
        assert_eq!(report.retries, 1, "{kind}");
        assert_eq!(report.demos, 1, "{kind}");
        assert_eq!(Dataset::open(&out).unwrap().demos().len(), 1);
    }
}

#[test]
fn evaluating_the_expert_reports_its_successes() {
    use seeker_sim::eval::{evaluate, EvalConfig};
    use seeker_sim::{Expert, Policy};
    let dir = tempfile::tempdir().unwrap();
    let mut config = EvalConfig::new(Task::Lift, 2);
    config.image_size = 32;
    config.video_dir = Some(dir.path().to_path_buf());
    let make = || -> Box<dyn Policy> { Box::new(Expert::new(Task::Lift, 0)) };
    let report = evaluate(&config, &server(), "expert", &make, &|_| {}).unwrap();
    assert_eq!(report.groups[0].successes, 2);
    assert_eq!((report.mean, report.std), (1.0, 0.0));
    assert_eq!(report.episodes.len(), 2);
    // One GIF per episode, each a real GIF.
    for e in &report.episodes {
        let gif = std::fs::read(dir.path().join(format!("Lift_seed{}.gif", e.seed))).unwrap();
        assert_eq!(&gif[..6], b"GIF89a");
    }
}

#[test]
fn an_existing_dataset_that_is_not_ours_is_never_replaced() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("theirs.hdf5");
    let mut w = seeker_data::DatasetWriter::create(
        &out,
        &serde_json::json!({"env_name": "Lift"}),
        Default::default(),
    )
    .unwrap();
    let mut d = w.demo().unwrap();
    d.write("actions", &[2, 7], &[0.0f64; 14]).unwrap();
    d.write("obs/robot0_eef_pos", &[2, 3], &[0.0f64; 6])
        .unwrap();
    d.finish().unwrap();
    w.finish().unwrap();
    let before = std::fs::read(&out).unwrap();
    let config = CollectConfig::new(Task::Lift, 1, out.clone());
    let err = collect(&config, &server(), &()).unwrap_err().to_string();
    assert!(
        err.contains("was not written by `seeker sim collect`"),
        "{err}"
    );
    assert!(std::fs::read(&out).unwrap() == before, "untouched");
}

/// `actions_abs` is the absolute form of the expert's deltas: replayed from the same seed by a
/// policy that says its actions are absolute (so `evaluate` makes the environment with
/// `control_delta = false`), it drives the arm along the recorded trajectory and succeeds.
#[test]
fn absolute_actions_replay_the_demo_in_an_absolute_environment() {
    use seeker_sim::eval::{evaluate, EvalConfig};
    use seeker_sim::{Observation, Policy, PolicyOutput};
    use std::sync::{Arc, Mutex};

    struct Replay {
        actions: Vec<[f64; 7]>,
        eef: Vec<[f64; 3]>,
        next: usize,
        worst: Arc<Mutex<f64>>,
    }
    impl Policy for Replay {
        fn reset(&mut self, _seed: u64) {
            self.next = 0;
        }
        fn act(&mut self, obs: &Observation) -> seeker_sim::Result<PolicyOutput> {
            let i = self.next.min(self.actions.len() - 1);
            if self.next < self.eef.len() {
                let d = (0..3)
                    .map(|k| (obs.eef_pos[k] - self.eef[i][k]).abs())
                    .fold(0.0, f64::max);
                let mut w = self.worst.lock().unwrap();
                *w = w.max(d);
            }
            self.next += 1;
            Ok(PolicyOutput {
                actions: vec![self.actions[i]],
                roi_box: None,
                stage: None,
            })
        }
        fn absolute(&self) -> bool {
            true
        }
    }

    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("lift.hdf5");
    let mut config = CollectConfig::new(Task::Lift, 1, out.clone());
    config.image_size = 32;
    config.cameras = vec!["agentview".into()];
    collect(&config, &server(), &()).unwrap();
    let ds = Dataset::open(&out).unwrap();
    let seed = ds.demo_int_attr(0, "seed").unwrap() as u64;
    let abs = rows(&ds, 0, seeker_sim::collect::ACTIONS_ABS);
    let eef = rows(&ds, 0, "obs/robot0_eef_pos");
    let t = ds.demos()[0].len;
    assert_eq!(abs.len(), t * 7);
    let actions: Vec<[f64; 7]> = abs
        .chunks(7)
        .map(|c| std::array::from_fn(|k| c[k] as f64))
        .collect();
    let eef: Vec<[f64; 3]> = eef
        .chunks(3)
        .map(|c| std::array::from_fn(|k| c[k] as f64))
        .collect();
    let worst = Arc::new(Mutex::new(0.0f64));
    let mut eval = EvalConfig::new(Task::Lift, 1);
    eval.seed = seed;
    eval.image_size = 32;
    let w = worst.clone();
    let make = move || -> Box<dyn Policy> {
        Box::new(Replay {
            actions: actions.clone(),
            eef: eef.clone(),
            next: 0,
            worst: w.clone(),
        })
    };
    let report = evaluate(&eval, &server(), "replay", &make, &|_| {}).unwrap();
    let worst = *worst.lock().unwrap();
    // f32 storage of the goals; the paths agree to well under a centimetre (0.45 mm seen).
    assert!(
        worst < 5e-3,
        "the absolute replay left the recorded path by {worst} m"
    );
    assert_eq!(
        report.groups[0].successes, 1,
        "the absolute replay did not succeed"
    );
}

/// The table textures: a re-render from the saved states on two training textures changes the
/// table's pixels and nothing else (every other key copied, depth equal to the collected depth
/// to the millimetre, since the states are the same), and records the texture per demo; an
/// evaluation with shuffled backgrounds draws from the evaluation split, never a training
/// texture, and says which.
#[test]
fn table_textures_rerender_the_demos_and_shuffle_the_evaluation() {
    use seeker_sim::background::{rerender, RerenderConfig, Split, TableTextures};
    use seeker_sim::eval::{evaluate, EvalConfig};
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("Lift.hdf5");
    let mut config = CollectConfig::new(Task::Lift, 2, out.clone());
    config.image_size = 64;
    config.depth = Some(32);
    config.cameras = vec!["agentview".into()];
    collect(&config, &server(), &()).unwrap();

    let train = TableTextures::load(Split::Train, None, 3).unwrap();
    let eval = TableTextures::load(Split::Eval, None, 3).unwrap();
    for i in 0..3 {
        for j in 0..3 {
            assert_ne!(
                train.image(i),
                eval.image(j),
                "train {i} and eval {j} coincide"
            );
        }
    }
    let tex = dir.path().join("Lift_tex.hdf5");
    let report = rerender(
        &RerenderConfig {
            dataset: out.clone(),
            out: tex.clone(),
            every: 1,
            textures: Some(train),
            depth: None,
            // Two servers, a demo each: every demo still gets its own texture.
            workers: 2,
        },
        &server(),
        &(),
    )
    .unwrap();
    assert_eq!(
        report.textures_used,
        ["procedural-train-00", "procedural-train-01"]
    );
    let (a, b) = (Dataset::open(&out).unwrap(), Dataset::open(&tex).unwrap());
    assert_eq!(a.demos().len(), b.demos().len());
    for d in 0..2 {
        assert_eq!(
            b.demo_string_attr(d, "table_texture").as_deref(),
            Some(format!("procedural-train-0{d}").as_str())
        );
        for key in [
            "actions",
            "states",
            "obs/agentview_depth",
            "obs/oracle_bbox_agentview",
        ] {
            let (x, y) = (rows(&a, d, key), rows(&b, d, key));
            let diff = x.iter().zip(&y).filter(|(p, q)| p != q).count();
            assert!(
                x.len() == y.len() && diff == 0,
                "demo {d} {key}: {diff} values differ"
            );
        }
        let (ia, ib) = (
            rows(&a, d, "obs/agentview_image"),
            rows(&b, d, "obs/agentview_image"),
        );
        assert_eq!(ia.len(), ib.len());
        let changed = ia
            .iter()
            .zip(&ib)
            .filter(|(x, y)| (*x - *y).abs() > 20.0)
            .count();
        assert!(
            changed * 4 > ia.len(),
            "the table covers much of agentview: {changed} of {} values changed",
            ia.len()
        );
    }
    let env = b.env_args().unwrap();
    assert_eq!(env["seeker"]["table_textures"]["demos_per_texture"], 1);

    // Keeping the table and adding depth of another size: the stored images stay as they
    // were, the depth is the new size, the source's filter keys carry over, and a re-render
    // that changes nothing is refused.
    let masked = dir.path().join("Lift_masked.hdf5");
    {
        use seeker_data::{DatasetWriter, WriteOptions};
        let mut w =
            DatasetWriter::create(&masked, a.env_args().unwrap(), WriteOptions::default()).unwrap();
        for d in 0..2 {
            let mut demo = w.demo().unwrap();
            demo.copy_from(&a, d).unwrap();
            demo.int_attr("seed", a.demo_int_attr(d, "seed").unwrap())
                .unwrap();
            demo.finish().unwrap();
        }
        w.filter_key("valid", &["demo_1".to_string()]).unwrap();
        w.finish().unwrap();
    }
    let deep = dir.path().join("Lift_depth16.hdf5");
    let keep = |depth| RerenderConfig {
        dataset: masked.clone(),
        out: deep.clone(),
        every: 4,
        textures: None,
        depth,
        workers: 1,
    };
    let err = rerender(&keep(None), &server(), &())
        .unwrap_err()
        .to_string();
    assert!(err.contains("--depth"), "{err}");
    rerender(&keep(Some(16)), &server(), &()).unwrap();
    let c = Dataset::open(&deep).unwrap();
    for d in 0..2 {
        assert_eq!(
            rows(&a, d, "obs/agentview_image"),
            rows(&c, d, "obs/agentview_image")
        );
        let depth = c.array(d, "obs/agentview_depth").unwrap();
        assert_eq!(&depth.shape()[1..], &[16, 16, 1]);
        assert!(c.demo_string_attr(d, "table_texture").is_none());
    }
    assert_eq!(c.filter("valid").unwrap(), [1]);

    let mut ec = EvalConfig::new(Task::Lift, 2);
    ec.seed = 100_000;
    ec.background = Some(std::sync::Arc::new(eval));
    let make =
        || -> Box<dyn seeker_sim::Policy> { Box::new(seeker_sim::Expert::new(Task::Lift, 0)) };
    let r = evaluate(&ec, &server(), "expert", &make, &|_| {}).unwrap();
    let labels: Vec<String> = r
        .episodes
        .iter()
        .filter_map(|e| e.table_texture.clone())
        .collect();
    assert_eq!(labels.len(), 2);
    assert!(
        labels.iter().all(|l| l.starts_with("procedural-eval-")),
        "{labels:?}"
    );
    assert!(r.table_textures.is_some());
}
