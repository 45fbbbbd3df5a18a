//! Errors of the simulator bridge.

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The server could not be started.
    #[error("cannot start the sim server ({command}): {err}")]
    Spawn {
        command: String,
        err: std::io::Error,
    },
    /// A pipe to the server broke.
    #[error("sim server connection: {0}")]
    Io(#[from] std::io::Error),
    /// No reply within the timeout; the server was killed.
    #[error("sim server did not answer `{cmd}` within {seconds:.0} s; it was stopped")]
    Timeout { cmd: String, seconds: f64 },
    /// The server used no CPU for this long while a command was pending; it was stopped.
    #[error(
        "sim server stopped working on `{cmd}` (no CPU time for {seconds:.0} s); it was stopped"
    )]
    Stalled { cmd: String, seconds: f64 },
    /// The server exited (crashed) while we waited.
    #[error("sim server exited while answering `{cmd}`{}", stderr_tail.as_deref().map(|s| format!(": {s}")).unwrap_or_default())]
    Died {
        cmd: String,
        stderr_tail: Option<String>,
    },
    /// A malformed frame or reply.
    #[error("sim protocol: {0}")]
    Protocol(String),
    /// The server answered with an error (bad task, bad action, …).
    #[error("sim server refused `{cmd}`: {message}")]
    Server { cmd: String, message: String },
    /// Anything the task layer rejects.
    #[error("{0}")]
    Invalid(String),
    #[error(transparent)]
    Data(#[from] seeker_data::DataError),
}

impl SimError {
    /// Whether restarting the server and retrying the episode can help.
    pub fn is_server_fault(&self) -> bool {
        matches!(
            self,
            SimError::Timeout { .. }
                | SimError::Stalled { .. }
                | SimError::Died { .. }
                | SimError::Io(_)
                | SimError::Protocol(_)
        )
    }
}

pub type Result<T, E = SimError> = std::result::Result<T, E>;
