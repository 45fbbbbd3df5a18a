//! One closed-loop episode: a policy against the simulator.

use crate::client::SimClient;
use crate::error::{Result, SimError};
use crate::expert::Policy;
use crate::protocol::Observation;
use crate::task::{Stage, Task};

/// Consecutive successful steps after which an episode counts as done.
pub const SUCCESS_HOLD: usize = 5;

/// One control step: what was observed, what was done.
#[derive(Clone, Debug)]
pub struct StepRecord {
    /// The observation the action was chosen from.
    pub obs: Observation,
    pub action: [f64; 7],
    pub stage: Option<Stage>,
    pub roi_box: Option<[f32; 4]>,
    /// The controller's goal after the action (world-frame position and axis-angle), as the
    /// server reported it.
    pub goal: Option<[f64; 6]>,
}

/// A finished episode.
#[derive(Clone, Debug)]
pub struct Episode {
    pub task: Task,
    pub seed: u64,
    pub steps: Vec<StepRecord>,
    pub success: bool,
}

/// Runs `policy` from `reset(seed)` until it has succeeded for [`SUCCESS_HOLD`] steps in a
/// row or the task's horizon is reached. With `render`, every observation carries images.
pub fn rollout(
    client: &mut SimClient,
    policy: &mut dyn Policy,
    task: Task,
    seed: u64,
    render: bool,
) -> Result<Episode> {
    rollout_rendering(client, policy, task, seed, render, render)
}

/// [`rollout`], rendering every step when `render_all` (for videos), else with `render` only
/// the last [`Policy::history`] observations of each action chunk, the ones the policy reads.
pub fn rollout_rendering(
    client: &mut SimClient,
    policy: &mut dyn Policy,
    task: Task,
    seed: u64,
    render: bool,
    render_all: bool,
) -> Result<Episode> {
    let history = policy.history().max(1);
    policy.reset(seed);
    let mut obs = client.reset(Some(seed), render)?;
    let mut steps = Vec::new();
    let mut held = 0usize;
    'episode: while steps.len() < task.horizon() {
        seeker_data::atomic::check_interrupt()?;
        let out = policy.act(&obs)?;
        if out.actions.is_empty() {
            return Err(SimError::Invalid(format!(
                "the policy returned no action at step {} of seed {seed}",
                steps.len()
            )));
        }
        let n = out.actions.len();
        for (k, action) in out.actions.into_iter().enumerate() {
            let needed = render_all || (render && k + history >= n);
            let next = client.step(&action, needed)?;
            let goal = next
                .goal
                .as_deref()
                .and_then(|g| <[f64; 6]>::try_from(g).ok());
            steps.push(StepRecord {
                obs,
                action,
                stage: out.stage,
                roi_box: out.roi_box,
                goal,
            });
            obs = next;
            held = if obs.success { held + 1 } else { 0 };
            if held >= SUCCESS_HOLD || steps.len() >= task.horizon() {
                break 'episode;
            }
            if k + 1 < n {
                policy.observe(&obs)?;
            }
        }
    }
    Ok(Episode {
        task,
        seed,
        steps,
        success: held >= SUCCESS_HOLD,
    })
}
