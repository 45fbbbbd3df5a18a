//! `seeker serve`: a long-running process that holds the frozen backbone, a trained Seeker
//! and optionally a policy row, and answers per control step over HTTP/1.1:
//!
//! | request | reply (JSON) |
//! | --- | --- |
//! | `POST /roi`, one frame (safetensors, `serve_wire`) | the Seeker box, the view, the patch mask |
//! | `POST /act`, 1‥2 observations | the policy's next action chunk and the crop box it used |
//! | `GET /health` | what the server holds and its queue |
//!
//! One model thread owns the models. Handlers decode and check a request, then put it on a
//! bounded queue; a full queue is answered `503 busy` at once (back-pressure, never unbounded
//! memory), and so is a connection beyond `--max-connections`. The model thread takes every
//! request queued (up to `--max-batch`) and runs the ROI requests of a task as one backbone
//! batch and one readout batch, and the `/act` requests as one diffusion sampling.
//! A bad request gets a 4xx reply naming the key and the server stays up. Ctrl-C (or
//! SIGTERM) stops accepting, finishes the requests already taken, and exits 0.

use std::collections::BTreeMap;
use std::convert::Infallible;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use bytes::Bytes;
use clap::Args;
use http_body_util::{BodyExt, Full, Limited};
use hyper::body::Incoming;
use hyper::{Method, StatusCode};
use hyper_util::rt::TokioIo;
use seeker_model::checkpoint::Checkpoint;
use seeker_model::extract::Extractor;
use seeker_model::proprio::ProprioKind;
use seeker_vision::Backbone;
use serde_json::{json, Value};

use crate::policy::{frozen_backbone, FrozenSeeker, ServedPolicy};
use crate::serve_wire::{decode, Endpoint, PolicySchema, Request, Schema};

#[derive(Args, Debug, Clone)]
pub struct ServeArgs {
    /// The Seeker run folder (its latest checkpoint) or a checkpoint folder.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// A policy run (an image row of `seeker policy train`): enables `POST /act`. A row
    /// trained on Seeker boxes takes them from --checkpoint.
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// The address to listen on (`127.0.0.1:0` picks a free port; the address is printed).
    #[arg(long, default_value = "127.0.0.1:8765")]
    pub listen: SocketAddr,
    /// The Seeker's backbone weights.
    #[arg(long, default_value = "weights/efficientnet-lite0.safetensors")]
    pub weights: PathBuf,
    /// The policy's backbone weights when they differ from the Seeker's.
    #[arg(long)]
    pub policy_weights: Option<PathBuf>,
    /// Most requests run as one batch.
    #[arg(long, default_value_t = 16)]
    pub max_batch: usize,
    /// Requests waiting beyond those being run; one more is answered `503 busy`.
    #[arg(long, default_value_t = 32)]
    pub queue: usize,
    /// How long the model thread waits for more requests to batch after the first
    /// (0: only those already queued, so a lone request waits for nothing).
    #[arg(long, default_value_t = 0)]
    pub batch_wait_ms: u64,
    /// Largest request body, in MiB (a larger one is answered 413).
    #[arg(long, default_value_t = 16)]
    pub max_body_mib: usize,
    /// Open connections at once; one more is answered `503 busy` and closed.
    #[arg(long, default_value_t = 64)]
    pub max_connections: usize,
    /// Write the bound address to this file once listening (for scripts and tests).
    #[arg(long)]
    pub ready_file: Option<PathBuf>,
}

pub fn run(args: ServeArgs) -> Result<ExitCode> {
    let server = Server::start(&args)?;
    eprintln!(
        "listening on http://{} (POST /roi{}, GET /health); Ctrl-C stops",
        server.addr,
        if server.schema.policy.is_some() {
            ", POST /act"
        } else {
            ""
        }
    );
    if let Some(p) = &args.ready_file {
        seeker_data::atomic::write_bytes(p, server.addr.to_string().as_bytes())
            .with_context(|| format!("{}: the ready file", p.display()))?;
    }
    let served = server.wait()?;
    eprintln!("shut down after {served} requests");
    Ok(ExitCode::SUCCESS)
}

/// A running server.
pub struct Server {
    pub addr: SocketAddr,
    pub schema: Arc<Schema>,
    stop: Arc<AtomicBool>,
    http: std::thread::JoinHandle<Result<()>>,
    model: std::thread::JoinHandle<()>,
    served: Arc<AtomicU64>,
}

impl Server {
    /// Loads the models (on the model thread), binds, and serves in the background.
    pub fn start(args: &ServeArgs) -> Result<Server> {
        if args.max_batch == 0 || args.queue == 0 || args.max_connections == 0 {
            bail!("--max-batch, --queue and --max-connections must be at least 1");
        }
        let (tx, rx) = mpsc::sync_channel::<Job>(args.queue);
        let (ready_tx, ready_rx) = mpsc::channel::<Result<Schema>>();
        let served = Arc::new(AtomicU64::new(0));
        let model = {
            let (args, served) = (args.clone(), served.clone());
            std::thread::Builder::new()
                .name("seeker-serve-model".into())
                .spawn(move || match Engine::load(&args) {
                    Ok((mut engine, schema)) => {
                        let _ = ready_tx.send(Ok(schema));
                        engine.serve(rx, &args, &served);
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                    }
                })?
        };
        let schema = Arc::new(
            ready_rx
                .recv()
                .map_err(|_| anyhow!("the model thread stopped while loading"))??,
        );
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .context("the HTTP runtime")?;
        let listener = runtime
            .block_on(tokio::net::TcpListener::bind(args.listen))
            .with_context(|| format!("{}: cannot listen", args.listen))?;
        let addr = listener.local_addr()?;
        let stop = Arc::new(AtomicBool::new(false));
        let state = Arc::new(State {
            queue: tx,
            schema: schema.clone(),
            max_body: args.max_body_mib.saturating_mul(1 << 20),
            connections: Arc::new(tokio::sync::Semaphore::new(args.max_connections)),
        });
        let http = {
            let stop = stop.clone();
            std::thread::Builder::new()
                .name("seeker-serve-http".into())
                .spawn(move || runtime.block_on(accept(listener, state, stop)))?
        };
        Ok(Server {
            addr,
            schema,
            stop,
            http,
            model,
            served,
        })
    }

    /// Asks the server to stop (as Ctrl-C does).
    pub fn stop(&self) {
        self.stop.store(true, Ordering::SeqCst);
    }

    /// Waits until the server has stopped; the requests served.
    pub fn wait(self) -> Result<u64> {
        self.http
            .join()
            .map_err(|_| anyhow!("the HTTP thread panicked"))??;
        self.model
            .join()
            .map_err(|_| anyhow!("the model thread panicked"))?;
        Ok(self.served.load(Ordering::SeqCst))
    }
}

/// What the model thread replies: the JSON, or a status and a one-line error.
type Reply = Result<Value, (StatusCode, String)>;

struct Job {
    request: Request,
    queued: Instant,
    reply: tokio::sync::oneshot::Sender<Reply>,
}

struct State {
    queue: SyncSender<Job>,
    schema: Arc<Schema>,
    max_body: usize,
    connections: Arc<tokio::sync::Semaphore>,
}

/// The models, owned by the model thread.
struct Engine {
    backbone: Backbone,
    /// One readout per task the Seeker was trained on.
    extractors: BTreeMap<String, Extractor>,
    normalizers: seeker_data::Normalizers,
    proprio: ProprioKind,
    rotation: bool,
    grid: [usize; 2],
    policy: Option<ServedPolicy>,
}

impl Engine {
    fn load(args: &ServeArgs) -> Result<(Engine, Schema)> {
        let ckpt = Checkpoint::open(&args.checkpoint)?;
        let t = &ckpt.meta.tokens;
        let backbone = frozen_backbone(&t.backbone, &args.weights, &t.weights_sha256, &ckpt.dir)?;
        let mut extractors = BTreeMap::new();
        for e in &ckpt.meta.tasks {
            extractors.insert(e.task.clone(), Extractor::new(&ckpt, e.embedding.clone())?);
        }
        let policy = args
            .policy
            .as_deref()
            .map(|p| {
                ServedPolicy::load(
                    p,
                    Some(&ckpt.dir),
                    args.policy_weights.as_deref().unwrap_or(&args.weights),
                    Some(&args.weights),
                )
            })
            .transpose()?;
        let m = &ckpt.config.model;
        let schema = Schema {
            camera: t.camera.clone(),
            needs_quat: m.rotation || m.proprio == ProprioKind::Authors,
            tasks: ckpt
                .meta
                .tasks
                .iter()
                .map(|e| (e.task.clone(), e.env_name.clone()))
                .collect(),
            policy: policy.as_ref().map(|p| PolicySchema {
                cameras: p.cameras.clone(),
                history: p.history,
                task: (p.task.name().to_string(), p.task.description().to_string()),
            }),
        };
        let engine = Engine {
            backbone,
            extractors,
            normalizers: ckpt.normalizers.clone(),
            proprio: m.proprio,
            rotation: m.rotation,
            grid: t.grid,
            policy,
        };
        Ok((engine, schema))
    }

    /// Runs until every sender of the queue is gone (the HTTP side has stopped).
    fn serve(&mut self, rx: Receiver<Job>, args: &ServeArgs, served: &AtomicU64) {
        let wait = Duration::from_millis(args.batch_wait_ms);
        while let Ok(first) = rx.recv() {
            let mut batch = vec![first];
            let deadline = Instant::now() + wait;
            while batch.len() < args.max_batch {
                match rx.try_recv() {
                    Ok(j) => batch.push(j),
                    Err(_) => {
                        let left = deadline.saturating_duration_since(Instant::now());
                        if left.is_zero() {
                            break;
                        }
                        match rx.recv_timeout(left) {
                            Ok(j) => batch.push(j),
                            Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => {
                                break
                            }
                        }
                    }
                }
            }
            let n = batch.len();
            let started = Instant::now();
            let (rois, acts): (Vec<Job>, Vec<Job>) = batch
                .into_iter()
                .partition(|j| j.request.endpoint == Endpoint::Roi);
            // The ROI requests of one task as one batch.
            let mut by_task: BTreeMap<String, Vec<Job>> = BTreeMap::new();
            for j in rois {
                by_task.entry(j.request.task.clone()).or_default().push(j);
            }
            for (task, jobs) in by_task {
                let replies = self.rois(&task, &jobs);
                let compute = started.elapsed();
                for (j, r) in jobs.into_iter().zip(replies) {
                    finish(j, r, n, started, compute, served);
                }
            }
            if !acts.is_empty() {
                let t0 = Instant::now();
                let replies = self.acts(&acts);
                let (m, compute) = (acts.len(), t0.elapsed());
                for (j, r) in acts.into_iter().zip(replies) {
                    finish(j, r, m, t0, compute, served);
                }
            }
        }
    }

    fn rois(&self, task: &str, jobs: &[Job]) -> Vec<Reply> {
        let run = || -> Result<Vec<Value>> {
            let extractor = self
                .extractors
                .get(task)
                .with_context(|| format!("no readout for task `{task}`"))?;
            let frozen = FrozenSeeker {
                backbone: &self.backbone,
                extractor,
                normalizers: &self.normalizers,
                proprio: self.proprio,
                rotation: self.rotation,
            };
            let mut frames = Vec::with_capacity(jobs.len());
            let mut raw = seeker_model::proprio::RawProprio::default();
            for j in jobs {
                let r = &j.request;
                let f = r.frames.last().context("a request without a frame")?;
                let (_, image) = f
                    .images
                    .iter()
                    .next()
                    .context("a frame without its image")?;
                frames.push(image);
                let p = r.proprio();
                raw.eef_pos.extend(p.eef_pos);
                raw.eef_quat.extend(p.eef_quat);
                raw.fingers.extend(p.fingers);
                raw.one_hot = p.one_hot;
            }
            // Requests of one batch may name other embodiments: run those apart.
            if jobs.iter().any(|j| j.request.one_hot != raw.one_hot) {
                bail!("requests of one batch with different embodiments");
            }
            let rois = frozen.rois(&frames, &raw)?;
            let np = rois.patches;
            Ok((0..jobs.len())
                .map(|i| {
                    let b = rois.box_at(i);
                    json!({
                        "task": task,
                        "box": [b.x_min, b.y_min, b.x_max, b.y_max],
                        "view": &rois.view[3 * i..3 * i + 3],
                        "mask": {
                            "grid": self.grid,
                            "cells": &rois.mask[i * np..(i + 1) * np],
                        },
                    })
                })
                .collect())
        };
        match run() {
            Ok(v) => v.into_iter().map(Ok).collect(),
            Err(_) if jobs.len() > 1 => {
                // One request may have failed the batch: answer each on its own.
                jobs.iter()
                    .map(|j| {
                        self.rois(task, std::slice::from_ref(j))
                            .pop()
                            .unwrap_or_else(|| {
                                Err((StatusCode::INTERNAL_SERVER_ERROR, "no reply".into()))
                            })
                    })
                    .collect()
            }
            Err(e) => vec![Err((StatusCode::UNPROCESSABLE_ENTITY, format!("{e:#}")))],
        }
    }

    /// The policy's chunks of `/act` requests: one diffusion sampling for all of them.
    fn acts(&mut self, jobs: &[Job]) -> Vec<Reply> {
        let Some(p) = self.policy.as_mut() else {
            let none = || {
                Err((
                    StatusCode::NOT_FOUND,
                    "the server holds no policy".to_string(),
                ))
            };
            return jobs.iter().map(|_| none()).collect();
        };
        let (task, absolute) = (p.task.name(), p.absolute);
        let observations: Vec<_> = jobs.iter().map(|j| j.request.observations()).collect();
        match p.act_many(&observations) {
            Ok(outs) => outs
                .into_iter()
                .map(|out| {
                    Ok(json!({
                        "task": task,
                        "absolute": absolute,
                        "actions": out.actions,
                        "crop_box": out.roi_box,
                    }))
                })
                .collect(),
            // One request may have failed the batch: answer each on its own.
            Err(_) if jobs.len() > 1 => jobs
                .iter()
                .map(|j| {
                    self.acts(std::slice::from_ref(j)).pop().unwrap_or_else(|| {
                        Err((StatusCode::INTERNAL_SERVER_ERROR, "no reply".into()))
                    })
                })
                .collect(),
            Err(e) => vec![Err((StatusCode::UNPROCESSABLE_ENTITY, format!("{e:#}")))],
        }
    }
}

/// Sends a job's reply with its timings.
fn finish(j: Job, r: Reply, batch: usize, started: Instant, compute: Duration, served: &AtomicU64) {
    let r = r.map(|mut v| {
        v["batch"] = json!(batch);
        v["queue_ms"] = json!(started.duration_since(j.queued).as_secs_f64() * 1e3);
        v["compute_ms"] = json!(compute.as_secs_f64() * 1e3);
        v
    });
    served.fetch_add(1, Ordering::SeqCst);
    let _ = j.reply.send(r);
}

/// Accepts connections until `stop` (or Ctrl-C), then lets open connections finish.
async fn accept(
    listener: tokio::net::TcpListener,
    state: Arc<State>,
    stop: Arc<AtomicBool>,
) -> Result<()> {
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let mut connections = tokio::task::JoinSet::new();
    let mut tick = tokio::time::interval(Duration::from_millis(50));
    loop {
        tokio::select! {
            accepted = listener.accept() => {
                let Ok((stream, _)) = accepted else { continue };
                let Ok(permit) = state.connections.clone().try_acquire_owned() else {
                    connections.spawn(refuse_busy(stream));
                    continue;
                };
                let (state, mut stop_rx) = (state.clone(), stop_rx.clone());
                connections.spawn(async move {
                    let service = hyper::service::service_fn(move |req| {
                        let state = state.clone();
                        async move { Ok::<_, Infallible>(handle(req, &state).await) }
                    });
                    let conn = hyper::server::conn::http1::Builder::new()
                        .serve_connection(TokioIo::new(stream), service);
                    tokio::pin!(conn);
                    tokio::select! {
                        _ = conn.as_mut() => {}
                        _ = stop_rx.changed() => {
                            conn.as_mut().graceful_shutdown();
                            let _ = conn.await;
                        }
                    }
                    drop(permit);
                });
            }
            _ = tick.tick() => {
                if stop.load(Ordering::SeqCst) || seeker_data::atomic::interrupt_requested() {
                    break;
                }
                while connections.try_join_next().is_some() {}
            }
        }
    }
    drop(listener);
    let _ = stop_tx.send(true);
    // Requests already taken are answered; a connection idle past this is dropped.
    let _ = tokio::time::timeout(Duration::from_secs(10), async {
        while connections.join_next().await.is_some() {}
    })
    .await;
    Ok(())
}

/// A connection beyond `--max-connections`: one `503 busy` reply, then closed.
async fn refuse_busy(mut stream: tokio::net::TcpStream) {
    use tokio::io::AsyncWriteExt;
    let body = r#"{"error":"busy: too many open connections; retry"}"#;
    let msg = format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\nretry-after: 1\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}",
        body.len()
    );
    let _ = stream.write_all(msg.as_bytes()).await;
    let _ = stream.shutdown().await;
}

fn respond(status: StatusCode, body: &Value) -> hyper::Response<Full<Bytes>> {
    let mut r = hyper::Response::new(Full::new(Bytes::from(body.to_string())));
    *r.status_mut() = status;
    r.headers_mut().insert(
        hyper::header::CONTENT_TYPE,
        hyper::header::HeaderValue::from_static("application/json"),
    );
    if status == StatusCode::SERVICE_UNAVAILABLE {
        r.headers_mut().insert(
            hyper::header::RETRY_AFTER,
            hyper::header::HeaderValue::from_static("1"),
        );
    }
    r
}

fn error(status: StatusCode, msg: impl Into<String>) -> hyper::Response<Full<Bytes>> {
    respond(status, &json!({ "error": msg.into() }))
}

async fn handle(req: hyper::Request<Incoming>, st: &State) -> hyper::Response<Full<Bytes>> {
    let endpoint = match (req.method(), req.uri().path()) {
        (&Method::GET, "/health") => return respond(StatusCode::OK, &health(st)),
        (&Method::POST, "/roi") => Endpoint::Roi,
        (&Method::POST, "/act") => Endpoint::Act,
        (_, "/roi" | "/act" | "/health") => {
            return error(StatusCode::METHOD_NOT_ALLOWED, "method not allowed here")
        }
        (_, p) => return error(StatusCode::NOT_FOUND, format!("{p}: no such endpoint")),
    };
    let too_large = || {
        error(
            StatusCode::PAYLOAD_TOO_LARGE,
            format!("body: larger than {} bytes (--max-body-mib)", st.max_body),
        )
    };
    let declared = req
        .headers()
        .get(hyper::header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if declared.is_some_and(|n| n > st.max_body as u64) {
        return too_large();
    }
    let body = match Limited::new(req.into_body(), st.max_body).collect().await {
        Ok(b) => b.to_bytes(),
        Err(e)
            if e.downcast_ref::<http_body_util::LengthLimitError>()
                .is_some() =>
        {
            return too_large()
        }
        Err(e) => return error(StatusCode::BAD_REQUEST, format!("body: {e}")),
    };
    let request = match decode(&body, endpoint, &st.schema) {
        Ok(r) => r,
        Err(e) => return error(StatusCode::BAD_REQUEST, e),
    };
    drop(body);
    let (tx, rx) = tokio::sync::oneshot::channel();
    let job = Job {
        request,
        queued: Instant::now(),
        reply: tx,
    };
    match st.queue.try_send(job) {
        Ok(()) => {}
        Err(TrySendError::Full(_)) => {
            return error(
                StatusCode::SERVICE_UNAVAILABLE,
                "busy: the queue is full; retry",
            )
        }
        Err(TrySendError::Disconnected(_)) => {
            return error(StatusCode::SERVICE_UNAVAILABLE, "shutting down")
        }
    }
    match rx.await {
        Ok(Ok(v)) => respond(StatusCode::OK, &v),
        Ok(Err((status, msg))) => error(status, msg),
        Err(_) => error(
            StatusCode::INTERNAL_SERVER_ERROR,
            "the model thread stopped",
        ),
    }
}

fn health(st: &State) -> Value {
    let s = &st.schema;
    json!({
        "ok": true,
        "camera": s.camera,
        "tasks": s.tasks.iter().map(|(t, e)| json!({"task": t, "env_name": e})).collect::<Vec<_>>(),
        "needs_quat": s.needs_quat,
        "policy": s.policy.as_ref().map(|p| json!({
            "cameras": p.cameras,
            "history": p.history,
            "task": p.task.0,
        })),
        "max_body": st.max_body,
        "backend": seeker_model::device::backend_name(),
    })
}
