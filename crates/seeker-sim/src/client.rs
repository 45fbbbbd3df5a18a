//! The client side: starts `sim/server.py` as a child process and talks to it.
//!
//! Replies are read on a thread of their own, so every call is bounded twice:
//! - a server that stops working (no CPU time for [`ServerConfig::stall`] while a command is
//!   pending, read from `/proc/<pid>/stat`) is declared hung, killed and reported
//!   ([`SimError::Stalled`]): this catches a server blocked on nothing within seconds, however
//!   slowly the machine runs;
//! - one that is still working when the command's ceiling ([`ServerConfig::timeout`]) passes is
//!   killed too ([`SimError::Timeout`]): a busy loop that never answers.
//!
//! A loaded machine slows an honest command but does not stop its CPU clock, so the two never
//! have to be traded against each other. One that crashes is reported with the end of its
//! stderr ([`SimError::Died`]). In every case the caller may start a new server and retry
//! (collection does, and counts the retries).

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::error::{Result, SimError};
use crate::protocol::{decode_reply, read_frame, write_frame, EnvInfo, Observation, Request};

/// How to start a server.
#[derive(Clone, Debug)]
pub struct ServerConfig {
    /// Python with robosuite 1.4.1 and mujoco 2.3.2 (see `sim/requirements.txt`).
    pub python: PathBuf,
    /// `sim/server.py`.
    pub script: PathBuf,
    /// Ceiling on one step or reset reply, however busy the server is.
    pub timeout: Duration,
    /// How long a server may use no CPU at all while a command is pending before it is
    /// declared hung (Linux; elsewhere only the ceilings apply).
    pub stall: Duration,
    /// Longest wait for `make` (loading models and the renderer takes seconds).
    pub make_timeout: Duration,
    /// `MUJOCO_GL` for the child: `egl` or `osmesa`.
    pub mujoco_gl: String,
    /// More environment variables for the child (the fault tests use this).
    pub extra_env: Vec<(String, String)>,
}

impl Default for ServerConfig {
    fn default() -> Self {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let python = std::env::var_os("SEEKER_PYTHON")
            .map(PathBuf::from)
            .or_else(|| {
                [
                    PathBuf::from(".venv/bin/python"),
                    root.join(".venv/bin/python"),
                ]
                .into_iter()
                .find(|p| p.exists())
            })
            .unwrap_or_else(|| PathBuf::from("python3"));
        let script = [PathBuf::from("sim/server.py"), root.join("sim/server.py")]
            .into_iter()
            .find(|p| p.exists())
            .unwrap_or_else(|| PathBuf::from("sim/server.py"));
        ServerConfig {
            python,
            script,
            timeout: Duration::from_secs(60),
            stall: Duration::from_secs(20),
            make_timeout: Duration::from_secs(300),
            mujoco_gl: std::env::var("MUJOCO_GL").unwrap_or_else(|_| "egl".into()),
            extra_env: Vec::new(),
        }
    }
}

type Reply = Result<Option<Vec<u8>>>;

/// Why a wait for a reply ended without one.
enum Waited {
    Disconnected,
    Ceiling,
    Stalled,
}

/// User plus system CPU time of process `pid` in clock ticks, from `/proc/<pid>/stat`
/// (fields 14 and 15, counted after the parenthesised command name); `None` where there is
/// no such file.
fn cpu_ticks(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = &stat[stat.rfind(')')? + 1..];
    let mut fields = rest.split_whitespace().skip(11);
    let user: u64 = fields.next()?.parse().ok()?;
    let system: u64 = fields.next()?.parse().ok()?;
    Some(user + system)
}

/// A connection to one server.
pub struct SimClient {
    writer: Box<dyn Write + Send>,
    replies: Receiver<Reply>,
    child: Option<Child>,
    stderr_tail: Arc<Mutex<VecDeque<String>>>,
    timeout: Duration,
    make_timeout: Duration,
    stall: Duration,
    broken: bool,
}

impl SimClient {
    /// Starts `sim/server.py` with the configured Python.
    pub fn spawn(config: &ServerConfig) -> Result<Self> {
        let command = format!("{} {}", config.python.display(), config.script.display());
        if !config.script.exists() {
            return Err(SimError::Spawn {
                command,
                err: std::io::Error::new(std::io::ErrorKind::NotFound, "sim/server.py not found"),
            });
        }
        let mut child = Command::new(&config.python)
            .arg(&config.script)
            .env("MUJOCO_GL", &config.mujoco_gl)
            .env("PYOPENGL_PLATFORM", &config.mujoco_gl)
            .env("PYTHONUNBUFFERED", "1")
            .envs(config.extra_env.iter().map(|(k, v)| (k, v)))
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|err| SimError::Spawn {
                command: command.clone(),
                err,
            })?;
        let (Some(stdin), Some(stdout), Some(stderr)) =
            (child.stdin.take(), child.stdout.take(), child.stderr.take())
        else {
            return Err(SimError::Spawn {
                command,
                err: std::io::Error::other("no pipes to the child"),
            });
        };
        let tail = Arc::new(Mutex::new(VecDeque::new()));
        let tail_w = tail.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(|l| l.ok()) {
                if let Ok(mut t) = tail_w.lock() {
                    if t.len() == 20 {
                        t.pop_front();
                    }
                    t.push_back(line);
                }
            }
        });
        let mut client = Self::from_streams(Box::new(stdout), Box::new(stdin), config.timeout);
        client.make_timeout = config.make_timeout;
        client.stall = config.stall;
        client.child = Some(child);
        client.stderr_tail = tail;
        Ok(client)
    }

    /// A client over any pair of streams (tests use an in-process fake server).
    pub fn from_streams(
        reader: Box<dyn Read + Send>,
        writer: Box<dyn Write + Send>,
        timeout: Duration,
    ) -> Self {
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            let mut reader = reader;
            loop {
                let frame = read_frame(&mut reader);
                let stop = !matches!(frame, Ok(Some(_)));
                if tx.send(frame).is_err() || stop {
                    return;
                }
            }
        });
        SimClient {
            writer,
            replies: rx,
            child: None,
            stderr_tail: Arc::new(Mutex::new(VecDeque::new())),
            timeout,
            make_timeout: timeout,
            stall: timeout,
            broken: false,
        }
    }

    /// Sends a request and waits for its reply.
    pub fn call<T: for<'de> serde::Deserialize<'de>>(&mut self, req: &Request) -> Result<T> {
        let cmd = req.name();
        if self.broken {
            return Err(SimError::Died {
                cmd: cmd.into(),
                stderr_tail: Some("(the connection broke earlier)".into()),
            });
        }
        if let Err(e) = write_frame(&mut self.writer, req) {
            self.broken = true;
            return Err(self.died_or(cmd, e));
        }
        let wait = if matches!(req, Request::Make { .. }) {
            self.make_timeout
        } else {
            self.timeout
        };
        match self.wait_reply(wait) {
            Ok(Ok(Some(body))) => decode_reply(cmd, &body),
            Ok(Ok(None)) | Err(Waited::Disconnected) => {
                self.broken = true;
                Err(self.died(cmd))
            }
            Ok(Err(e)) => {
                self.broken = true;
                Err(self.died_or(cmd, e))
            }
            Err(Waited::Ceiling) => {
                self.broken = true;
                self.kill();
                Err(SimError::Timeout {
                    cmd: cmd.into(),
                    seconds: wait.as_secs_f64(),
                })
            }
            Err(Waited::Stalled) => {
                self.broken = true;
                self.kill();
                Err(SimError::Stalled {
                    cmd: cmd.into(),
                    seconds: self.stall.as_secs_f64(),
                })
            }
        }
    }

    /// Waits for the next reply: at most `ceiling`, and at most [`ServerConfig::stall`] without
    /// the child using any CPU (only where the child's CPU clock can be read).
    fn wait_reply(&self, ceiling: Duration) -> std::result::Result<Reply, Waited> {
        let start = Instant::now();
        let pid = self.child.as_ref().map(|c| c.id());
        let mut clock = pid.and_then(cpu_ticks);
        let mut progressed = start;
        let slice = Duration::from_millis(250);
        loop {
            let left = ceiling.saturating_sub(start.elapsed());
            if left.is_zero() {
                return Err(Waited::Ceiling);
            }
            match self.replies.recv_timeout(left.min(slice)) {
                Ok(reply) => return Ok(reply),
                Err(RecvTimeoutError::Disconnected) => return Err(Waited::Disconnected),
                Err(RecvTimeoutError::Timeout) => {}
            }
            let Some(before) = clock else { continue };
            let now = pid.and_then(cpu_ticks);
            if now.is_some_and(|t| t != before) {
                clock = now;
                progressed = Instant::now();
            } else if progressed.elapsed() >= self.stall {
                return Err(Waited::Stalled);
            }
        }
    }

    /// Creates the environment; `depth` is the side of the square depth image to render with
    /// every picture (`None`: no depth).
    pub fn make(
        &mut self,
        task: &str,
        seed: Option<u64>,
        cameras: &[String],
        image_size: u32,
        depth: Option<u32>,
        render: bool,
    ) -> Result<EnvInfo> {
        self.call(&make_request(
            task, seed, cameras, image_size, depth, render, true,
        ))
    }

    /// [`SimClient::make`] whose step actions are absolute OSC goals (world-frame position,
    /// axis-angle orientation, gripper) instead of deltas.
    pub fn make_absolute(
        &mut self,
        task: &str,
        seed: Option<u64>,
        cameras: &[String],
        image_size: u32,
        depth: Option<u32>,
        render: bool,
    ) -> Result<EnvInfo> {
        self.call(&make_request(
            task, seed, cameras, image_size, depth, render, false,
        ))
    }

    pub fn reset(&mut self, seed: Option<u64>, render: bool) -> Result<Observation> {
        self.call(&Request::Reset { seed, render })
    }

    pub fn step(&mut self, action: &[f64], render: bool) -> Result<Observation> {
        self.call(&Request::Step {
            action: action.to_vec(),
            render,
        })
    }

    pub fn set_state(&mut self, state: &[f64], render: bool) -> Result<Observation> {
        self.call(&Request::SetState {
            state: state.to_vec(),
            render,
        })
    }

    /// Puts `rgb` (`[height, width, 3]` uint8, row-major) on the table from now on, across
    /// resets; `None` goes back to robosuite's own texture at the next model rebuild.
    pub fn set_table_texture(&mut self, rgb: Option<(&[u8], usize, usize)>) -> Result<()> {
        let req = match rgb {
            Some((rgb, height, width)) => Request::SetTableTexture {
                rgb: Some(rgb.to_vec()),
                height,
                width,
            },
            None => Request::SetTableTexture {
                rgb: None,
                height: 0,
                width: 0,
            },
        };
        let _: serde_json::Value = self.call(&req)?;
        Ok(())
    }

    /// Asks the server to exit; kills it if it does not within a second.
    pub fn close(mut self) {
        if !self.broken {
            let _ = write_frame(&mut self.writer, &Request::Close);
            let _ = self.replies.recv_timeout(Duration::from_secs(1));
        }
        self.kill();
    }

    fn kill(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }

    fn tail(&self) -> Option<String> {
        let t = self.stderr_tail.lock().ok()?;
        t.iter()
            .rev()
            .find(|l| !l.trim().is_empty())
            .map(|l| l.trim().to_string())
    }

    fn died(&mut self, cmd: &str) -> SimError {
        // Give the stderr reader a moment to collect the child's last words.
        std::thread::sleep(Duration::from_millis(100));
        let stderr_tail = self.tail();
        self.kill();
        SimError::Died {
            cmd: cmd.into(),
            stderr_tail,
        }
    }

    fn died_or(&mut self, cmd: &str, e: SimError) -> SimError {
        match e {
            SimError::Io(_) => self.died(cmd),
            other => {
                self.kill();
                other
            }
        }
    }
}

impl Drop for SimClient {
    fn drop(&mut self) {
        self.kill();
    }
}

/// The `make` request of [`SimClient::make`] and [`SimClient::make_absolute`].
fn make_request(
    task: &str,
    seed: Option<u64>,
    cameras: &[String],
    image_size: u32,
    depth: Option<u32>,
    render: bool,
    control_delta: bool,
) -> Request {
    Request::Make {
        task: task.into(),
        seed,
        cameras: cameras.to_vec(),
        image_size,
        depth: depth.is_some(),
        depth_size: depth.filter(|&d| d != image_size),
        render,
        control_delta,
    }
}
