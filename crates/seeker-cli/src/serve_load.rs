//! `seeker bench serve`: the bundled load generator of `seeker serve`. Loopback only, bounded
//! in requests and in time per level: each level runs `clients` concurrent keep-alive
//! connections sending recorded frames of a dataset, and reports p50 / p99 latency of the
//! answered requests, throughput, and how many were refused busy.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use bytes::Bytes;
use clap::Args;
use http_body_util::{BodyExt, Full};
use hyper_util::rt::TokioIo;
use seeker_data::image::Image;
use seeker_model::proprio::{EEF_POS, EEF_QUAT, GRIPPER};
use serde_json::{json, Value};

use crate::serve::{ServeArgs, Server};
use crate::serve_wire::{encode, Frame};

#[derive(Args, Debug)]
pub struct LoadArgs {
    /// A running server's address (loopback only). Without it, a server is started in this
    /// process from --checkpoint (and --policy) with `seeker serve`'s defaults.
    #[arg(long)]
    pub addr: Option<SocketAddr>,
    /// The Seeker for the in-process server.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// The policy for the in-process server (`--endpoint act`).
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// The Seeker's backbone weights for the in-process server.
    #[arg(long, default_value = "weights/efficientnet-lite0.safetensors")]
    pub weights: PathBuf,
    /// The dataset whose first demo's frames are sent.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Distinct frames sent, in turn.
    #[arg(long, default_value_t = 16)]
    pub frames: usize,
    /// `roi` or `act`.
    #[arg(long, default_value = "roi")]
    pub endpoint: String,
    /// Concurrent clients per level.
    #[arg(long, value_delimiter = ',', default_values_t = vec![1usize, 4, 16])]
    pub clients: Vec<usize>,
    /// Requests per level.
    #[arg(long, default_value_t = 100)]
    pub requests: usize,
    /// Longest a level runs, in seconds.
    #[arg(long, default_value_t = 60)]
    pub seconds: u64,
    /// Write the figures (JSON) to this file, atomically.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the figures as JSON.
    #[arg(long)]
    pub json: bool,
}

/// One request's outcome: latency in ms, the HTTP status, and the batch it ran in.
type Outcome = (f64, u16, usize);

pub fn bench(args: LoadArgs) -> Result<ExitCode> {
    if args.frames == 0 || args.requests == 0 || args.clients.contains(&0) {
        bail!("--frames, --requests and --clients must be at least 1");
    }
    let path = match args.endpoint.as_str() {
        "roi" => "/roi",
        "act" => "/act",
        e => bail!("--endpoint {e}: expected roi or act"),
    };
    let local = match (&args.addr, &args.checkpoint) {
        (Some(a), _) if !a.ip().is_loopback() => {
            bail!("--addr {a}: the load generator only drives loopback servers")
        }
        (Some(_), _) => None,
        (None, Some(c)) => {
            let serve = ServeArgs {
                checkpoint: c.clone(),
                policy: args.policy.clone(),
                listen: "127.0.0.1:0".parse()?,
                weights: args.weights.clone(),
                policy_weights: None,
                max_batch: 16,
                queue: 32,
                batch_wait_ms: 0,
                max_body_mib: 16,
                max_connections: 64,
                ready_file: None,
            };
            Some(Server::start(&serve)?)
        }
        (None, None) => bail!("pass --addr of a running server, or --checkpoint to start one"),
    };
    let addr = args
        .addr
        .or(local.as_ref().map(|s| s.addr))
        .context("no address")?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let result = runtime.block_on(levels(&args, addr, path));
    if let Some(s) = local {
        s.stop();
        s.wait()?;
    }
    let report = result?;
    if let Some(out) = &args.out {
        seeker_data::atomic::write_bytes(out, serde_json::to_string_pretty(&report)?.as_bytes())?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!("| clients | answered | busy | p50 ms | p99 ms | requests/s | mean batch |");
        println!("| --- | --- | --- | --- | --- | --- | --- |");
        for l in report["levels"].as_array().into_iter().flatten() {
            println!(
                "| {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.1} |",
                l["clients"],
                l["answered"],
                l["busy"],
                l["p50_ms"].as_f64().unwrap_or(f64::NAN),
                l["p99_ms"].as_f64().unwrap_or(f64::NAN),
                l["per_second"].as_f64().unwrap_or(0.0),
                l["mean_batch"].as_f64().unwrap_or(0.0)
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

async fn get(addr: SocketAddr, path: &str) -> Result<Value> {
    let stream = tokio::net::TcpStream::connect(addr).await?;
    let (mut sender, conn) = hyper::client::conn::http1::handshake(TokioIo::new(stream)).await?;
    tokio::spawn(conn);
    let req = hyper::Request::get(path)
        .header(hyper::header::HOST, "localhost")
        .body(Full::new(Bytes::new()))?;
    let resp = sender.send_request(req).await?;
    let body = resp.into_body().collect().await?.to_bytes();
    Ok(serde_json::from_slice(&body)?)
}

async fn levels(args: &LoadArgs, addr: SocketAddr, path: &'static str) -> Result<Value> {
    let health = get(addr, "/health")
        .await
        .with_context(|| format!("{addr}: GET /health"))?;
    let (cameras, history): (Vec<String>, usize) = if path == "/act" {
        let p = &health["policy"];
        if p.is_null() {
            bail!("{addr}: the server holds no policy, so --endpoint act has nothing to drive");
        }
        (
            serde_json::from_value(p["cameras"].clone())?,
            p["history"].as_u64().unwrap_or(1) as usize,
        )
    } else {
        (
            vec![health["camera"].as_str().unwrap_or("agentview").to_string()],
            1,
        )
    };
    let task = health["tasks"][0]["task"]
        .as_str()
        .unwrap_or_default()
        .to_string();
    let bodies = Arc::new(recorded_bodies(args, &cameras, history, &task)?);
    // Warm-up: the first request of a process pays for lazily built kernels.
    one_client(
        addr,
        path,
        bodies.clone(),
        Arc::new(AtomicUsize::new(0)),
        2,
        Instant::now() + Duration::from_secs(120),
    )
    .await?;
    let mut out = Vec::new();
    for &clients in &args.clients {
        let next = Arc::new(AtomicUsize::new(0));
        let deadline = Instant::now() + Duration::from_secs(args.seconds);
        let t0 = Instant::now();
        let mut tasks = tokio::task::JoinSet::new();
        for _ in 0..clients {
            tasks.spawn(one_client(
                addr,
                path,
                bodies.clone(),
                next.clone(),
                args.requests,
                deadline,
            ));
        }
        let mut all: Vec<Outcome> = Vec::new();
        while let Some(r) = tasks.join_next().await {
            all.extend(r??);
        }
        let wall = t0.elapsed().as_secs_f64();
        let mut ok: Vec<f64> = all.iter().filter(|o| o.1 == 200).map(|o| o.0).collect();
        ok.sort_by(f64::total_cmp);
        let busy = all.iter().filter(|o| o.1 == 503).count();
        let batches: usize = all.iter().filter(|o| o.1 == 200).map(|o| o.2).sum();
        let failed = all.len() - ok.len() - busy;
        if failed > 0 {
            bail!(
                "{failed} of {} requests failed (neither answered nor busy)",
                all.len()
            );
        }
        out.push(json!({
            "clients": clients,
            "sent": all.len(),
            "answered": ok.len(),
            "busy": busy,
            "p50_ms": crate::policy::percentile(&ok, 0.5),
            "p99_ms": crate::policy::percentile(&ok, 0.99),
            "per_second": ok.len() as f64 / wall,
            "mean_batch": batches as f64 / ok.len().max(1) as f64,
            "wall_s": wall,
        }));
    }
    Ok(json!({
        "endpoint": path,
        "addr": addr.to_string(),
        "backend": health["backend"],
        "frames": args.frames,
        "cores": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        "levels": out,
    }))
}

/// One keep-alive connection sending bodies in turn until `total` requests were taken by all
/// clients together or `deadline` passed.
async fn one_client(
    addr: SocketAddr,
    path: &'static str,
    bodies: Arc<Vec<Bytes>>,
    next: Arc<AtomicUsize>,
    total: usize,
    deadline: Instant,
) -> Result<Vec<Outcome>> {
    let stream = tokio::net::TcpStream::connect(addr).await?;
    stream.set_nodelay(true)?;
    let (mut sender, conn) = hyper::client::conn::http1::handshake(TokioIo::new(stream)).await?;
    tokio::spawn(conn);
    let mut out = Vec::new();
    loop {
        let i = next.fetch_add(1, Ordering::SeqCst);
        if i >= total || Instant::now() > deadline {
            break;
        }
        let req = hyper::Request::post(path)
            .header(hyper::header::HOST, "localhost")
            .header(hyper::header::CONTENT_TYPE, "application/octet-stream")
            .body(Full::new(bodies[i % bodies.len()].clone()))?;
        let t0 = Instant::now();
        let resp = sender.send_request(req).await?;
        let status = resp.status().as_u16();
        let body = resp.into_body().collect().await?.to_bytes();
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        let batch = serde_json::from_slice::<Value>(&body)
            .ok()
            .and_then(|v| v["batch"].as_u64())
            .unwrap_or(0) as usize;
        out.push((ms, status, batch));
        if status == 503 {
            // A busy server closes nothing; back off a little as a client should.
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }
    Ok(out)
}

/// Request bodies of the first demo's frames (`history` observations each).
fn recorded_bodies(
    args: &LoadArgs,
    cameras: &[String],
    history: usize,
    task: &str,
) -> Result<Vec<Bytes>> {
    let ds = seeker_data::Dataset::open(&args.dataset)?;
    let len = ds.demos().first().context("the dataset has no demos")?.len;
    let frame = |t: usize| -> Result<Frame> {
        let mut images = std::collections::BTreeMap::new();
        for cam in cameras {
            let a = ds.array(0, &format!("obs/{cam}_image"))?;
            let shape = a.shape().to_vec();
            if shape.len() != 4 || shape[3] != 3 {
                bail!("obs/{cam}_image: shape {shape:?}, expected [T, H, W, 3]");
            }
            images.insert(
                cam.clone(),
                Image::new(shape[1], shape[2], 3, a.read_rows(t, t + 1)?)?,
            );
        }
        let row = |k: &str| -> Result<Vec<f32>> { Ok(ds.array(0, k)?.read_rows_f32(t, t + 1)?) };
        let pos = row(EEF_POS)?;
        let quat = ds
            .array(0, EEF_QUAT)
            .ok()
            .map(|_| row(EEF_QUAT))
            .transpose()?;
        Ok(Frame {
            images,
            eef_pos: pos
                .try_into()
                .map_err(|_| anyhow::anyhow!("{EEF_POS}: expected 3 values"))?,
            eef_quat: quat
                .map(|q| {
                    q.try_into()
                        .map_err(|_| anyhow::anyhow!("{EEF_QUAT}: expected 4 values"))
                })
                .transpose()?,
            gripper: row(GRIPPER)?,
        })
    };
    let mut out = Vec::new();
    for k in 0..args.frames.min(len) {
        let t = k * len / args.frames.min(len);
        let frames = (0..history)
            .map(|h| frame(t.saturating_sub(history - 1 - h)))
            .collect::<Result<Vec<_>>>()?;
        out.push(Bytes::from(
            encode(&frames, task).map_err(anyhow::Error::msg)?,
        ));
    }
    Ok(out)
}
