//! Runs the scripted expert for a few seeds without rendering and prints what happened:
//! `cargo run --release -p seeker-sim --example expert_trial -- Stack 10 [first_seed]`
//! (set TRACE=1 to print every fifth step).
use seeker_sim::{rollout::rollout, Expert, ServerConfig, SimClient, Task};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let task = Task::parse(args.get(1).map(String::as_str).unwrap_or("Lift"))?;
    let n: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(5);
    let first: u64 = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(0);
    let mut client = SimClient::spawn(&ServerConfig::default())?;
    client.make(task.name(), Some(0), &[], 84, None, false)?;
    let mut ok = 0;
    for seed in first..first + n {
        let mut expert = Expert::new(task, seed);
        let ep = rollout(&mut client, &mut expert, task, seed, false)?;
        let stages: Vec<_> = ep.steps.iter().filter_map(|s| s.stage).collect();
        let mut changes = vec![];
        for (i, w) in stages.windows(2).enumerate() {
            if w[0] != w[1] {
                changes.push(format!("{}@{}", w[1].name(), i + 1));
            }
        }
        if std::env::var("TRACE").is_ok() {
            for (i, s) in ep.steps.iter().enumerate().step_by(5) {
                let o = &s.obs;
                let p = o
                    .objects
                    .get(task.picked())
                    .map(|x| x.pos)
                    .unwrap_or_default();
                let yaw = o
                    .objects
                    .get(task.picked())
                    .map(|x| seeker_sim::expert::yaw_of(x.quat).to_degrees())
                    .unwrap_or(0.0);
                let tgt = task
                    .target()
                    .and_then(|t| o.objects.get(t))
                    .map(|x| x.pos)
                    .unwrap_or_default();
                println!(
                    "  {i} {:?} eef {:.3?} obj {:.3?} yaw {yaw:.1} tgt {:.3?} a {:.2?}",
                    s.stage, o.eef_pos, p, tgt, s.action
                );
            }
        }
        ok += ep.success as u32;
        println!(
            "seed {seed}: success {} in {} steps, stages {:?}",
            ep.success,
            ep.steps.len(),
            changes
        );
    }
    println!("{task:?}: {ok}/{n}");
    client.close();
    Ok(())
}
