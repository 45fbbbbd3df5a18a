//! What collection and evaluation share: worker threads, each owning one sim server that is
//! restarted when it crashes or hangs.

use std::sync::atomic::{AtomicBool, Ordering};

use crate::client::SimClient;
use crate::error::{Result, SimError};

/// Runs `worker` on `n` threads and returns the first error, if any. Each worker gets a flag
/// that turns true as soon as any worker has failed; it should stop early when it does.
pub(crate) fn run_workers(
    n: usize,
    what: &str,
    worker: impl Fn(&AtomicBool) -> Result<()> + Sync,
) -> Result<()> {
    let abort = AtomicBool::new(false);
    let run = || {
        let r = worker(&abort);
        if r.is_err() {
            abort.store(true, Ordering::SeqCst);
        }
        r
    };
    let outcomes: Vec<Result<()>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..n).map(|_| s.spawn(run)).collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(SimError::Invalid(format!("a {what} worker panicked"))))
            })
            .collect()
    });
    outcomes.into_iter().collect()
}

/// One worker's server: started on first use, restarted after a fault.
pub(crate) struct Restarting<'a> {
    client: Option<SimClient>,
    start: Box<dyn Fn() -> Result<SimClient> + 'a>,
    max_retries: usize,
}

impl<'a> Restarting<'a> {
    /// `start` spawns a server and makes its environment.
    pub(crate) fn new(max_retries: usize, start: impl Fn() -> Result<SimClient> + 'a) -> Self {
        Restarting {
            client: None,
            start: Box::new(start),
            max_retries,
        }
    }

    /// Runs `job` on the server; after a crash or hang, starts a new server and runs `job`
    /// again, up to `max_retries` times. Returns the result and how many retries it took.
    pub(crate) fn run<T>(
        &mut self,
        mut job: impl FnMut(&mut SimClient) -> Result<T>,
    ) -> Result<(T, usize)> {
        let mut retries = 0;
        loop {
            seeker_data::atomic::check_interrupt()?;
            if self.client.is_none() {
                match (self.start)() {
                    Ok(c) => self.client = Some(c),
                    // A server that dies or hangs while starting is retried like any fault.
                    Err(e) if e.is_server_fault() && retries < self.max_retries => {
                        retries += 1;
                        continue;
                    }
                    Err(e) => return Err(e),
                }
            }
            let Some(client) = self.client.as_mut() else {
                continue;
            };
            match job(client) {
                Ok(v) => return Ok((v, retries)),
                Err(e) if e.is_server_fault() && retries < self.max_retries => {
                    retries += 1;
                    self.client = None;
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// Asks the server, if one runs, to exit.
    pub(crate) fn close(self) {
        if let Some(c) = self.client {
            c.close();
        }
    }
}
