//! `seeker inspect FILE [--json]`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::Args;
use seeker_data::inspect::Inspection;

#[derive(Args, Debug)]
pub struct InspectArgs {
    /// The robomimic .hdf5 file or LeRobot folder (or a sidecar a seeker verb wrote: ROIs,
    /// point clouds).
    pub file: PathBuf,
    /// Print the report as JSON (for scripts) instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Exit status 0 for a valid dataset, 1 when problems were found (they are listed).
pub fn run(args: InspectArgs) -> Result<ExitCode> {
    let report = seeker_data::inspect(&args.file)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", render(&report));
    }
    Ok(if report.is_valid() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

fn render(r: &Inspection) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(s, "{}", r.path);
    match &r.sidecar_of {
        Some(src) => {
            let _ = writeln!(
                s,
                "  sidecar of: {src} (only the keys a seeker verb wrote; the dataset is that file)"
            );
        }
        None => {
            let _ = writeln!(
                s,
                "  env: {}",
                r.env_name.as_deref().unwrap_or("(no env_args attribute)")
            );
        }
    }
    let _ = writeln!(
        s,
        "  demos: {}   frames: {} total, {}..{} per demo (mean {:.1})",
        r.demos, r.frames_total, r.frames_min, r.frames_max, r.frames_mean
    );
    if let Some(total) = r.total_attr {
        if total as usize != r.frames_total {
            let _ = writeln!(
                s,
                "  note: data.attrs[total] = {total} but the demos hold {}",
                r.frames_total
            );
        }
    }
    if r.filter_keys.is_empty() {
        let _ = writeln!(s, "  filter keys: none");
    } else {
        let list: Vec<String> = r
            .filter_keys
            .iter()
            .map(|(k, n)| format!("{k} ({n} demos)"))
            .collect();
        let _ = writeln!(s, "  filter keys: {}", list.join(", "));
    }
    let _ = writeln!(s, "  keys (per frame):");
    let width = r.keys.iter().map(|k| k.key.len()).max().unwrap_or(0);
    for k in &r.keys {
        let chunks = if k.read_path == seeker_data::ReadPath::Memory {
            "read from the folder".to_string()
        } else if k.chunks.is_empty() {
            "contiguous".to_string()
        } else {
            format!("chunks {:?}", k.chunks)
        };
        let _ = writeln!(
            s,
            "    {:width$}  {:7}  {:16}  {}, {}",
            k.key,
            k.dtype.name(),
            format!("{:?}", k.frame_shape),
            k.compression,
            chunks,
        );
    }
    if r.problems.is_empty() {
        match r.sidecar_of {
            Some(_) => s.push_str("  valid sidecar\n"),
            None => {
                let _ = writeln!(s, "  valid {} dataset", r.format);
            }
        }
    } else {
        let _ = writeln!(s, "  {} problem(s):", r.problems.len());
        for p in &r.problems {
            let _ = writeln!(s, "    {p}");
        }
    }
    s
}
