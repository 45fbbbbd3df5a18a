//! The client against fake servers in this process (pure Rust, no simulator): replies, a
//! server that hangs, one that dies, one that sends garbage, and one that refuses.

use std::collections::BTreeMap;
use std::io::Write;
use std::time::{Duration, Instant};

use seeker_sim::protocol::{read_frame, write_frame, ObjectState};
use seeker_sim::{Observation, Request, ServerConfig, SimClient, SimError};

#[derive(Clone, Copy)]
enum Behaviour {
    Answer,
    Hang,
    Die,
    Garbage,
}

fn observation(step: usize) -> Observation {
    let mut objects = BTreeMap::new();
    objects.insert(
        "cube".to_string(),
        ObjectState {
            pos: [0.1, step as f64, 0.8],
            quat: [0.0, 0.0, 0.0, 1.0],
            points: vec![[0.0; 3]; 8],
            sites: BTreeMap::new(),
        },
    );
    Observation {
        eef_pos: [0.0, 0.0, 1.0],
        eef_quat: [1.0, 0.0, 0.0, 0.0],
        gripper_qpos: vec![0.02, -0.02],
        joint_pos: Vec::new(),
        joint_vel: Vec::new(),
        state: vec![step as f64; 4],
        success: step >= 3,
        objects,
        cameras: BTreeMap::new(),
        reward: Some(0.0),
        goal: None,
    }
}

/// Starts a fake server on in-process pipes; it behaves as asked from the `after`-th request on.
fn fake(behaviour: Behaviour, after: usize, timeout: Duration) -> SimClient {
    let (mut req_r, req_w) = std::io::pipe().unwrap();
    let (rep_r, mut rep_w) = std::io::pipe().unwrap();
    std::thread::spawn(move || {
        let mut steps = 0usize;
        let mut n = 0usize;
        while let Ok(Some(body)) = read_frame(&mut req_r) {
            let req: Request = rmp_serde::from_slice(&body).unwrap();
            n += 1;
            if n > after {
                match behaviour {
                    Behaviour::Answer => {}
                    Behaviour::Hang => {
                        std::thread::sleep(Duration::from_secs(120));
                        return;
                    }
                    Behaviour::Die => return,
                    Behaviour::Garbage => {
                        let _ = rep_w.write_all(&u32::MAX.to_le_bytes());
                        let _ = rep_w.flush();
                        std::thread::sleep(Duration::from_secs(1));
                        return;
                    }
                }
            }
            let reply = match req {
                Request::Make { task, .. } if task == "Nope" => {
                    serde_json::json!({"ok": false, "error": "ValueError: unknown task 'Nope'"})
                }
                Request::Make {
                    cameras,
                    image_size,
                    ..
                } => serde_json::json!({
                    "ok": true, "action_dim": 7, "objects": ["cube"], "cameras": cameras,
                    "image_size": image_size, "env_name": "Lift", "env_kwargs": {}
                }),
                Request::Step { .. } => {
                    steps += 1;
                    let mut v = serde_json::to_value(observation(steps)).unwrap();
                    v["ok"] = true.into();
                    v
                }
                Request::Reset { .. } | Request::SetState { .. } => {
                    steps = 0;
                    let mut v = serde_json::to_value(observation(0)).unwrap();
                    v["ok"] = true.into();
                    v
                }
                Request::Ping | Request::Close | Request::SetTableTexture { .. } => {
                    serde_json::json!({"ok": true})
                }
            };
            write_frame(&mut rep_w, &reply).unwrap();
        }
    });
    SimClient::from_streams(Box::new(rep_r), Box::new(req_w), timeout)
}

#[test]
fn a_working_server_answers_every_command() {
    let mut c = fake(Behaviour::Answer, usize::MAX, Duration::from_secs(5));
    let info = c
        .make("Lift", Some(1), &["agentview".into()], 84, None, true)
        .unwrap();
    assert_eq!(info.action_dim, 7);
    assert_eq!(info.cameras, vec!["agentview"]);
    let o = c.reset(Some(1), false).unwrap();
    assert_eq!(o.state, vec![0.0; 4]);
    for k in 1..=3 {
        let o = c.step(&[0.0; 7], false).unwrap();
        assert_eq!(o.object("cube").unwrap().pos[1], k as f64);
        assert_eq!(o.success, k >= 3);
    }
    assert!(c.step(&[0.0; 7], false).unwrap().object("ball").is_err());
    c.close();
}

#[test]
fn a_refusal_is_reported_with_the_servers_message() {
    let mut c = fake(Behaviour::Answer, usize::MAX, Duration::from_secs(5));
    let e = c.make("Nope", None, &[], 84, None, false).unwrap_err();
    assert!(matches!(e, SimError::Server { .. }), "{e}");
    assert!(e.to_string().contains("unknown task 'Nope'"), "{e}");
    assert!(!e.is_server_fault(), "a refusal is not worth a restart");
    // The connection is still good.
    assert!(c.make("Lift", None, &[], 84, None, false).is_ok());
}

#[test]
fn a_hung_server_times_out_and_the_client_stays_failed() {
    let mut c = fake(Behaviour::Hang, 1, Duration::from_millis(300));
    c.make("Lift", None, &[], 84, None, false).unwrap();
    let t = Instant::now();
    let e = c.step(&[0.0; 7], false).unwrap_err();
    assert!(matches!(e, SimError::Timeout { .. }), "{e}");
    // The fake sleeps 120 s: an answer well before that came from the timeout, however
    // loaded the machine is.
    assert!(
        t.elapsed() < Duration::from_secs(60),
        "no hang: {:?}",
        t.elapsed()
    );
    assert!(e.is_server_fault());
    assert!(
        c.step(&[0.0; 7], false).is_err(),
        "a broken connection stays broken"
    );
}

#[test]
fn a_dead_server_is_detected() {
    let mut c = fake(Behaviour::Die, 2, Duration::from_secs(120));
    c.make("Lift", None, &[], 84, None, false).unwrap();
    c.reset(None, false).unwrap();
    let t = Instant::now();
    let e = c.step(&[0.0; 7], false).unwrap_err();
    assert!(matches!(e, SimError::Died { .. }), "{e}");
    // Seen at once, not by the 120 s timeout.
    assert!(t.elapsed() < Duration::from_secs(60));
    assert!(e.is_server_fault());
}

#[test]
fn garbage_is_an_error_not_a_hang() {
    let mut c = fake(Behaviour::Garbage, 0, Duration::from_secs(120));
    let t = Instant::now();
    let e = c.make("Lift", None, &[], 84, None, false).unwrap_err();
    assert!(matches!(e, SimError::Protocol(_)), "{e}");
    assert!(e.to_string().contains("over the"), "{e}");
    assert!(t.elapsed() < Duration::from_secs(60));
}

#[test]
fn a_missing_server_script_is_a_clear_error() {
    let config = ServerConfig {
        script: "/nonexistent/server.py".into(),
        ..ServerConfig::default()
    };
    let e = SimClient::spawn(&config).err().expect("must fail");
    assert!(e.to_string().contains("/nonexistent/server.py"), "{e}");
}

/// A server child that runs `script` under `/bin/sh`.
fn shell_server(
    dir: &std::path::Path,
    script: &str,
    stall: Duration,
    ceiling: Duration,
) -> SimClient {
    let path = dir.join("server.sh");
    std::fs::write(&path, script).unwrap();
    let config = ServerConfig {
        python: "/bin/sh".into(),
        script: path,
        stall,
        make_timeout: ceiling,
        timeout: ceiling,
        ..ServerConfig::default()
    };
    SimClient::spawn(&config).unwrap()
}

#[test]
fn a_server_that_uses_no_cpu_is_stalled_long_before_its_ceiling() {
    let dir = tempfile::tempdir().unwrap();
    let mut c = shell_server(
        dir.path(),
        "exec sleep 300\n",
        Duration::from_secs(1),
        Duration::from_secs(240),
    );
    let t = Instant::now();
    let e = c.make("Lift", None, &[], 84, None, false).unwrap_err();
    assert!(matches!(e, SimError::Stalled { .. }), "{e}");
    assert!(e.is_server_fault());
    assert!(e.to_string().contains("no CPU time"), "{e}");
    // The ceiling is 240 s; the stall (1 s without CPU) ended it.
    assert!(t.elapsed() < Duration::from_secs(120), "{:?}", t.elapsed());
}

#[test]
fn a_busy_server_is_not_stalled_but_meets_its_ceiling() {
    let dir = tempfile::tempdir().unwrap();
    // Spins in the shell itself: CPU time goes up the whole time, so only the ceiling ends it.
    let mut c = shell_server(
        dir.path(),
        "while :; do :; done\n",
        Duration::from_secs(1),
        Duration::from_secs(4),
    );
    let e = c.make("Lift", None, &[], 84, None, false).unwrap_err();
    assert!(matches!(e, SimError::Timeout { .. }), "{e}");
}
